"""Run one chunk of benchmark trials with one forward model: perception or action.

Perception: the arm is at the core (the observation is the core's image), the belief starts at
the test pose; up to `steps` Euler steps, with the engine's per-trial early exit.
Action: the goal image is the view at the core; arm and belief start at the test pose; the
world executes the agent's commands (clip, minimum command and limits); a trial stops early by
the rules of `stopping.ActionStop` (its arm still for `patience` steps, or with `stall_window`
its observed error to the goal no longer falling), after `min_steps`.
"""

from __future__ import annotations

import numpy as np
import torch

from ..agent import ActiveInferenceAgent
from ..inference_params import InferenceParams
from ..multi_start import best_start, screen_starts, visual_error
from ..number_checks import is_int
from ..perception import perceive
from .stopping import ActionStop


def _forward_fill(history: np.ndarray) -> np.ndarray:
    """(T, B, ...) with NaN after a trial stopped -> its last value carried forward."""
    out = history.copy()
    for t in range(1, len(out)):
        gap = np.isnan(out[t])
        out[t, gap] = out[t - 1, gap]
    return out


def run_perception(model, images: np.ndarray, mu0: np.ndarray, q_true: np.ndarray, params: InferenceParams,
                   steps: int, *, early_exit: bool = True, method: str = "gradient", error_blur: float = 0.0,
                   coarse_blur: float = 0.0, robust_scale: float | None = None, starts: int = 1,
                   candidates: torch.Tensor | None = None, separation: float = 0.2, device="cpu") -> dict:
    """images (B, 1, 56, 80), mu0 and q_true (B, 4) rad -> per-trial results and curves.

    method: the perception update, "gradient" (the paper) or "newton"; error_blur: the std
    (pixels) of the low-pass on the prediction error (see pixelai.perceive; 0: off).
    coarse_blur > 0: coarse to fine, each trial first settles with that blur, then from there
    with error_blur (each stage up to `steps`; steps counts both, the curves follow the joined
    path for their first `steps` steps).
    robust_scale: perceive's Cauchy pixel likelihood (both stages; None: the paper's Gaussian).
    starts > 1: multi-start (pixelai.multi_start): mu0 and the starts - 1 poses of `candidates`
    (C, 4) rad that screen_starts picks (through the first stage's blur, `separation` rad apart)
    are each perceived; every trial keeps the one whose final belief has the lowest visual error
    through error_blur.

    Returns mu (B, 4), steps (B,), converged, failed (B,), visual_error (T, B) and
    joint_error (T, B) = ||mu_t - q_true||_2 in degrees (both carried forward after an exit); with
    starts > 1 these are the kept start's, and also start_index (B,) (0: mu0) and steps_all (B,),
    the steps of all its starts together.
    """
    x = torch.as_tensor(images, dtype=torch.float32, device=device)
    m0 = torch.as_tensor(mu0, dtype=torch.float32, device=device)
    if not is_int(starts) or starts < 1:
        raise ValueError(f"Expected starts an int >= 1; got {starts!r}")
    if starts == 1:
        return _perceive_once(model, x, m0, q_true, params, steps, early_exit=early_exit, method=method,
                              error_blur=error_blur, coarse_blur=coarse_blur, robust_scale=robust_scale)
    if candidates is None:
        raise ValueError(f"Expected candidates (C, 4) rad with starts={starts}; got None")
    batch = len(m0)
    first = screen_starts(model, x, m0, candidates.to(m0), starts, separation=separation,
                          error_blur=coarse_blur if coarse_blur > 0 else error_blur)
    x_all = x.repeat_interleave(starts, dim=0)
    res = _perceive_once(model, x_all, first.reshape(batch * starts, -1), np.repeat(q_true, starts, axis=0), params,
                         steps, early_exit=early_exit, method=method, error_blur=error_blur, coarse_blur=coarse_blur,
                         robust_scale=robust_scale)
    final = torch.as_tensor(res["mu"], dtype=torch.float32, device=device)
    errors = visual_error(model, x_all, final, error_blur=error_blur, robust_scale=robust_scale).reshape(batch, starts)
    pick = best_start(errors).cpu().numpy()
    kept = np.arange(batch) * starts + pick
    out = {key: res[key][kept] for key in ("mu", "steps", "converged", "failed")}
    out.update(visual_error=res["visual_error"][:, kept], joint_error=res["joint_error"][:, kept],
               start_index=pick, steps_all=res["steps"].reshape(batch, starts).sum(axis=1),
               messages=[f"multi-start (trial x {starts} + start): {m}" for m in res["messages"]])
    return out


def _perceive_once(model, x: torch.Tensor, m0: torch.Tensor, q_true: np.ndarray, params: InferenceParams,
                   steps: int, *, early_exit: bool, method: str, error_blur: float, coarse_blur: float,
                   robust_scale: float | None) -> dict:
    """run_perception from one start per trial."""
    res = perceive(model, x, m0, params, steps, history=True, early_exit=early_exit, method=method,
                   error_blur=coarse_blur if coarse_blur > 0 else error_blur, robust_scale=robust_scale)
    mu_hist = res.mu_history.double().cpu().numpy()
    err_hist = res.error_history.double().cpu().numpy()
    out = {"mu": res.mu.double().cpu().numpy(), "steps": res.steps_run.cpu().numpy(),
           "converged": res.converged.cpu().numpy(), "failed": res.failed.cpu().numpy(), "messages": list(res.messages)}
    if coarse_blur > 0:
        start = torch.where(res.failed[:, None], m0, res.mu)  # a failed trial stays failed
        fine = perceive(model, x, start, params, steps, history=True, early_exit=early_exit, method=method,
                        error_blur=error_blur, robust_scale=robust_scale)
        first = out["steps"]
        for b, s in enumerate(first.tolist()):  # the fine stage's path after the coarse one's steps
            mu_hist[s:, b] = fine.mu_history[:steps - s, b].double().cpu().numpy()
            err_hist[s:, b] = fine.error_history[:steps - s, b].double().cpu().numpy()
        failed = out["failed"] | fine.failed.cpu().numpy()
        mu = fine.mu.double().cpu().numpy()
        mu[failed] = np.nan
        out.update(mu=mu, steps=first + fine.steps_run.cpu().numpy(), converged=fine.converged.cpu().numpy() & ~failed,
                   failed=failed, messages=out["messages"] + [f"fine stage: {m}" for m in fine.messages])
    joint_err = np.degrees(np.linalg.norm(mu_hist - q_true[None], axis=2))
    out.update(visual_error=_forward_fill(err_hist).astype(np.float32), joint_error=joint_err.astype(np.float32))
    return out


def run_action(model, world, goal_images: np.ndarray, q_goal: np.ndarray, q0: np.ndarray, params: InferenceParams,
               steps: int, *, early_exit: bool = True, patience: int = 30, stall_window: int = 0,
               stall_tol: float = 0.02, min_steps: int = 50, device="cpu",
               method: str = "gradient", jacobian_tol: float = 0.0, noise_seed=None,
               action_error: str = "prediction", action_ridge: float = 0.0, action_trust_window: int = 0,
               action_blur: float = 0.0, action_blur_when_still: int = 0, action_blur_above: float = 0.0,
               action_limit_tol: float = 0.0, efference_copy: bool = False, reperceive_when_still: int = 0,
               reperceive_blur: float = 0.0, goal_mu: np.ndarray | None = None, goal_mu_tol: float = 0.05,
               progress=None) -> dict:
    """Closed loop for B trials in one world (each trial's arm is set, rendered, moved in turn).

    goal_images (B, 1, 56, 80); q_goal, q0 (B, 4) rad; jacobian_tol, action_error, action_ridge,
    action_trust_window, action_blur, action_blur_when_still, action_blur_above, action_limit_tol,
    efference_copy, reperceive_when_still, reperceive_blur, goal_mu_tol: see ActiveInferenceAgent;
    goal_mu (B, 4) rad: the agent's estimate of the goal's angles (ActiveInferenceAgent.reset; NaN
    rows: none for that trial, which starts at the goal image's error); patience,
    stall_window, stall_tol, min_steps: see stopping.ActionStop (with early_exit).
    noise_seed: an int restarts the world's pixel noise from it first, one stream for the
    chunk (the result then depends only on the trials and the seed, not on what the world
    rendered before); a sequence of B seeds gives each trial its own stream, so a trial's frames,
    and so its path, do not depend on the other trials of the chunk or on when they stop.
    Returns q and mu (B, 4) at the end, steps (B,), failed (B,), visual_error (T, B) (x - g(mu)),
    goal_error (T, B) = mean((x - goal)^2) of the observation, joint_error (T, B) =
    ||q_t - q_goal|| and belief_error (T, B) = ||mu_t - q_goal|| in degrees, q_history (T, B, 4)
    rad (q after each step) and action_ridge (T, B) each trial's action ridge after the step
    (all carried forward after a stop).
    """
    from renderers.nao_world import apply_velocity

    batch = len(q0)
    rngs = [None] * batch
    if np.ndim(noise_seed) == 1:
        if len(noise_seed) != batch:
            raise ValueError(f"Expected {batch} noise seeds, one per trial; got {len(noise_seed)}")
        rngs = [np.random.default_rng(seed) for seed in noise_seed]
    elif noise_seed is not None and batch:
        world.reset(q0[0], seed=noise_seed)
    agent = ActiveInferenceAgent(model, params, method=method, jacobian_tol=jacobian_tol, action_error=action_error,
                                 action_ridge=action_ridge, action_trust_window=action_trust_window,
                                 action_blur=action_blur, action_blur_when_still=action_blur_when_still,
                                 action_blur_above=action_blur_above, action_limit_tol=action_limit_tol,
                                 efference_copy=efference_copy, reperceive_when_still=reperceive_when_still,
                                 reperceive_blur=reperceive_blur, goal_mu_tol=goal_mu_tol)
    m0 = torch.as_tensor(q0, dtype=torch.float32, device=device)
    if goal_mu is not None:
        goal_mu = torch.as_tensor(goal_mu, dtype=torch.float32, device=device)
        goal_mu = torch.where(torch.isfinite(goal_mu).all(dim=1, keepdim=True), goal_mu, m0)
    agent.reset(m0, goal=torch.as_tensor(goal_images, dtype=torch.float32, device=device), goal_mu=goal_mu)
    q = np.asarray(q0, dtype=np.float64).copy()
    mu = q.copy()
    ids = np.arange(batch)
    stop = ActionStop(batch, patience=patience, stall_window=stall_window, stall_tol=stall_tol, min_steps=min_steps)
    out_steps = np.full(batch, steps)
    vis = np.full((steps, batch), np.nan)
    goal_err = np.full((steps, batch), np.nan)
    q_hist = np.full((steps, batch, q.shape[1]), np.nan)
    goal_flat = np.asarray(goal_images, dtype=np.float32).reshape(batch, -1)
    jerr = np.full((steps, batch), np.nan)
    berr = np.full((steps, batch), np.nan)
    ridge = np.full((steps, batch), np.nan)
    for t in range(steps):
        obs = np.stack([world.reset(q[i], rng=rngs[i]) for i in ids])
        goal_err[t, ids] = np.mean((obs.reshape(len(ids), -1) - goal_flat[ids]) ** 2, axis=1)
        out = agent.step(torch.as_tensor(obs, device=device))
        act = out.action.double().cpu().numpy()
        q_new = apply_velocity(q[ids], act, params.dt)
        moved = np.any(q_new != q[ids], axis=1)
        q[ids] = q_new
        q_hist[t, ids] = q_new
        mu[ids] = out.mu.double().cpu().numpy()
        vis[t, ids] = out.visual_error.double().cpu().numpy()
        jerr[t, ids] = np.degrees(np.linalg.norm(q[ids] - q_goal[ids], axis=1))
        berr[t, ids] = np.degrees(np.linalg.norm(mu[ids] - q_goal[ids], axis=1))
        ridge[t, ids] = agent.action_ridges.double().cpu().numpy()
        failed = out.failed.cpu().numpy()
        done = failed | stop.update(t, ids, moved, goal_err[t, ids]) if early_exit else failed
        if progress is not None:
            progress.update(int(done.sum()) if t + 1 < steps else len(ids))
        if done.any():
            out_steps[ids[done]] = t + 1
            keep = ~done
            if failed.any():
                mu[ids[failed]] = np.nan
            ids = ids[keep]
            agent.keep(np.flatnonzero(keep))
            if len(ids) == 0:
                break
    failed_all = np.isnan(mu).any(axis=1)
    return {"q": q, "mu": mu, "steps": out_steps, "failed": failed_all, "messages": list(agent.messages),
            "visual_error": _forward_fill(vis).astype(np.float32),
            "goal_error": _forward_fill(goal_err).astype(np.float32),
            "q_history": _forward_fill(q_hist).astype(np.float32), "joint_error": _forward_fill(jerr).astype(np.float32),
            "belief_error": _forward_fill(berr).astype(np.float32), "action_ridge": _forward_fill(ridge).astype(np.float32)}
