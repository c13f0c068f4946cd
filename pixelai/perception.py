"""Perceptual inference: `perceive` runs the belief update of Algorithm 1 on a batch of images.

Joint limits: by default the belief is clamped to JOINT_LIMITS of the model's joint names after
every Euler step (projected gradient descent on the box of feasible angles). The true angles can
never leave it, and a learned decoder is meaningless far outside its training range, so an
unclamped belief that runs off along a flat or misleading gradient could not come back. Joints
without an entry in JOINT_LIMITS are unbounded. `clamp_to_limits=False` gives the plain update.

Early exit (`early_exit=True`): a trial stops once, for `patience` consecutive steps, the
geometric estimate of its remaining travel d_t r_t / (1 - r_t) is below `tol` (rad), where
d_t = max_j |mu_j(t+1) - mu_j(t)| and r_t = d_t / d_(t-1) < 1 (a trial that stopped moving,
d_t = 0, counts as converged). For linear convergence this bounds the distance between the
early-exit belief and the one after all steps; tol = 1e-4 rad (0.006 deg) keeps the benchmark
MAE within 0.02 deg. With method="newton" a trial also counts as settled when its step is
below `tol`: the Newton step is the remaining travel itself, up to the noise of the image.
Finished trials leave the batch, so later steps cost less.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch

from .constants import JOINT_LIMITS
from .free_energy import (adapt_sigma_v, belief_derivative, euler_step, jacobian_forward, laplace_newton_step,
                          mean_squared, perception_term, predict_with_graph, prediction_error, to_normalized)
from .ensemble_model import variance_precision
from .forward_model import ForwardModel
from .image_blur import GaussianBlur
from .inference_params import GRADIENT_SPACES, InferenceParams
from .number_checks import is_int, is_real, nonnegative
from .robust_likelihood import cauchy_cost, cauchy_weights, check_robust_scale

LIMIT_SLACK = 1e-6
"""rad: a start this far outside the joint limits is accepted (and clamped), not rejected."""


class DivergenceError(FloatingPointError):
    """The belief or the action became NaN or inf; the message names the trial and step."""


@dataclass
class PerceptionResult:
    """What `perceive` returns; tensors on the device of mu0.

    mu: (B, n) final belief (rad); NaN rows for failed trials.
    steps_run: (B,) int64, Euler steps applied to each trial.
    converged: (B,) bool, the early-exit criterion held when the trial stopped.
    failed: (B,) bool, the belief became NaN or inf; `messages` says where.
    error: (B,) mean squared visual error at the last step evaluated.
    sigma_v: (B,) final Sigma_v; adapted_at: (B,) int64, the step whose error first reached
        params.error_threshold (that step already uses gamma * Sigma_v; -1: never).
    mu_history: (T, B, n) belief after each step (after an early exit: the final belief).
    error_history: (T, B) mean squared visual error before each step's update (NaN: not run).
    """

    mu: torch.Tensor
    steps_run: torch.Tensor
    converged: torch.Tensor
    failed: torch.Tensor
    messages: list[str]
    error: torch.Tensor
    sigma_v: torch.Tensor
    adapted_at: torch.Tensor
    mu_history: torch.Tensor | None = None
    error_history: torch.Tensor | None = None


# -- validation shared with the agent ----------------------------------------------------------
def check_model(model) -> None:
    """ValueError unless `model` is a pixelai.ForwardModel (a name is not one: load it first)."""
    if not isinstance(model, ForwardModel):
        hint = f" (load it with pixelai.load_forward_model({model!r}))" if isinstance(model, str) else ""
        raise ValueError(f"Expected a pixelai.ForwardModel{hint}; got {type(model).__name__}")


def check_beliefs(model, mu, *, name: str = "mu0", clamp_to_limits: bool = True) -> torch.Tensor:
    """Validate a (B, n) belief for `model` (finite float tensor, within limits when clamping)."""
    check_model(model)
    n = len(model.joint_names)
    if not isinstance(mu, torch.Tensor):
        raise ValueError(f"Expected {name} as a torch.Tensor (B, {n}) in rad; got {type(mu).__name__}")
    if mu.ndim != 2 or mu.shape[1] != n or mu.shape[0] == 0:
        raise ValueError(f"Expected {name} of shape (B, {n}) for joints {tuple(model.joint_names)}; "
                         f"got shape {tuple(mu.shape)}")
    if mu.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"Expected {name} of dtype float32 or float64; got {mu.dtype}")
    if not torch.isfinite(mu).all():
        rows = (~torch.isfinite(mu)).any(dim=1).nonzero().flatten().tolist()
        raise ValueError(f"Expected finite {name}; got NaN or inf in rows {rows}")
    model_device = getattr(model, "device", None)
    if isinstance(model_device, torch.device) and model_device != mu.device:
        raise ValueError(f"Expected {name} on the model's device {model_device}; got {mu.device}")
    if clamp_to_limits:
        lower, upper = joint_bounds(model, mu)
        outside = ((mu < lower - LIMIT_SLACK) | (mu > upper + LIMIT_SLACK)).any(dim=1)
        if outside.any():
            limits = {a: JOINT_LIMITS.get(a) for a in model.joint_names}
            raise ValueError(f"Expected {name} within the joint limits {limits}; got rows "
                             f"{outside.nonzero().flatten().tolist()} outside (or pass clamp_to_limits=False)")
        mu = torch.maximum(torch.minimum(mu, upper), lower)
    return mu


def check_images(model, images, like: torch.Tensor, *, name: str = "images") -> torch.Tensor:
    """Validate (B, C, H, W) images in [0, 1] for `model`; returned on like's device and dtype.

    B must match `like` (B, n); (C, H, W) must be (1, *model.image_shape) when the model has one.
    """
    if not isinstance(images, torch.Tensor):
        try:
            images = torch.as_tensor(images)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"Expected {name} as a torch.Tensor (B, 1, H, W); got {type(images).__name__}") from None
    shape = getattr(model, "image_shape", None)
    expected = f"(B={like.shape[0]}, 1, {shape[0]}, {shape[1]})" if shape else f"(B={like.shape[0]}, C, H, W)"
    if (images.ndim != 4 or images.shape[0] != like.shape[0]
            or (shape and tuple(images.shape[1:]) != (1, *shape))):
        raise ValueError(f"Expected {name} of shape {expected}; got shape {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"Expected {name} as floats in [0, 1]; got dtype {images.dtype}")
    if not torch.isfinite(images).all():
        rows = (~torch.isfinite(images)).flatten(1).any(dim=1).nonzero().flatten().tolist()
        raise ValueError(f"Expected finite {name}; got NaN or inf in rows {rows}")
    lo, hi = float(images.min()), float(images.max())
    if lo < 0.0 or hi > 1.0:
        raise ValueError(f"Expected {name} in [0, 1]; got values in [{lo:.4g}, {hi:.4g}]")
    return images.to(device=like.device, dtype=like.dtype)


def check_prediction(g: torch.Tensor, x: torch.Tensor, *, name: str = "images") -> None:
    """The model's output must have the images' shape (models without image_shape)."""
    if g.shape != x.shape:
        raise ValueError(f"Expected {name} shaped like the model's prediction {tuple(g.shape)}; got {tuple(x.shape)}")


def sensory_form(model):
    """(module, observe): what the engine differentiates and what maps an observation (B, 1, H, W)
    into its output's space. A model with a `likelihood` (FusedModel) is compared with the camera
    through it; any other model is its own, and observe is None (observations as they are)."""
    likelihood = getattr(model, "likelihood", None)
    if likelihood is None:
        return model, None
    return likelihood, likelihood.observe


def weigh_channels(t: torch.Tensor, weights: torch.Tensor, channels: int | None = None) -> torch.Tensor:
    """Channel k of t scaled by sqrt(weights[:, k]): an error (B, K, H, W), or with `channels` = K a
    Jacobian (B, K*H*W, n), so that the Newton step weighs channel k's squared error by weights (B, K)."""
    scale = weights.sqrt()
    if channels is None:
        return t * scale[:, :, None, None]
    b, p, n = t.shape
    return (t.view(b, channels, p // channels, n) * scale[:, :, None, None]).view(b, p, n)


def joint_bounds(model, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(lower, upper), each (n,), from JOINT_LIMITS for model.joint_names (unknown names: +-inf)."""
    limits = [JOINT_LIMITS.get(name, (-math.inf, math.inf)) for name in model.joint_names]
    bounds = torch.tensor(limits, dtype=like.dtype, device=like.device)
    return bounds[:, 0], bounds[:, 1]


def gradient_scale(model, gradient_space: str, like: torch.Tensor) -> torch.Tensor | None:
    """model.input_scale (n,) for "normalized", None for "radians"; ValueError if it is missing."""
    if gradient_space not in GRADIENT_SPACES:
        raise ValueError(f"Expected gradient_space in {GRADIENT_SPACES}; got {gradient_space!r}")
    if gradient_space == "radians":
        return None
    scale = getattr(model, "input_scale", None)
    n = len(model.joint_names)
    if not isinstance(scale, torch.Tensor) or tuple(scale.shape) != (n,):
        raise ValueError(
            f"Expected a model with an input_scale tensor ({n},) for gradient_space='normalized' (the paper "
            f"presets); got {type(model).__name__} without one. Use gradient_space='radians' "
            "(InferenceParams.tuned) for models that take plain radians")
    return scale.detach().to(device=like.device, dtype=like.dtype)


@contextlib.contextmanager
def eval_mode(model):
    """Run the model in eval mode (no dropout: deterministic gradients), restoring its mode after."""
    was_training = getattr(model, "training", False)
    if was_training:
        model.eval()
    try:
        yield
    finally:
        if was_training:
            model.train()


def divergence_message(trial: int, step: int, what: str) -> str:
    return (f"trial {trial} diverged at step {step}: the {what} has NaN or inf "
            "(lower dt or K, or raise Sigma_v)")


# -- perception ----------------------------------------------------------------------------------
METHODS = ("gradient", "newton")


def error_blur_filter(error_blur: float) -> GaussianBlur | None:
    """The low-pass of the prediction error: std error_blur pixels (>= 0; 0: none)."""
    error_blur = nonnegative(error_blur, "error_blur", "pixels")
    return GaussianBlur(error_blur) if error_blur > 0 else None


def perceive(model, images, mu0: torch.Tensor, params: InferenceParams, steps: int, *,
             history: bool = False, early_exit: bool = False, tol: float = 1e-4, patience: int = 20,
             gradient_space: str | None = None, clamp_to_limits: bool = True,
             method: str = "gradient", error_blur: float = 0.0,
             robust_scale: float | None = None) -> PerceptionResult:
    """Batched perceptual inference: `steps` Euler steps of mu_dot = K dg/dmu^T e_v / Sigma_v.

    model: a ForwardModel (any module with joint_names mapping (B, n) rad to (B, C, H, W)); one
        with a `likelihood` (FusedModel) is compared with the images through it (sensory_form), and
        one whose likelihood adapts its precisions (FusedModel's adapt_precisions) has its channels
        reweighed once a trial has settled (`patience` steps, as for the early exit), then settles again.
    images: (B, 1, H, W) observations in [0, 1]; mu0: (B, n) initial belief (rad). Runs on
    mu0's device; images are moved there. Sigma_v adapts once per trial (params.gamma).
    history: also return mu_history (T, B, n) and error_history (T, B).
    early_exit, tol (rad), patience (steps): the per-trial stop of the module docstring.
    gradient_space: overrides params.gradient_space ("radians" | "normalized").
    method: "gradient" (the paper: mu += dt K dg^T e_v / Sigma_v) or "newton" (an extension:
        the Laplace-Newton step of free_energy.laplace_newton_step, J from forward-mode AD; the
        same fixed points, in tens of steps instead of thousands; dt, K and Sigma_v unused).
    error_blur: the std (pixels) of a Gaussian low-pass B (image_blur.GaussianBlur) through which
        the belief sees its prediction error (an extension; 0, the paper: off): the update descends
        (x - g)^T B^2 (x - g) / (2 Sigma_v), a likelihood whose precision B^2 / Sigma_v trusts the
        coarse image more than its finest detail, where a learned decoder errs most (its edges);
        the term is dg/dmu^T B (B e_v) / Sigma_v, the Newton step uses B J and B e_v. A model
        that matches the image at some mu has the same fixed point there. The logged error and
        the Sigma_v threshold stay those of e_v itself.
    robust_scale: c > 0 (image intensity units) for the Cauchy pixel likelihood of
        pixelai.robust_likelihood instead of the paper's Gaussian (an extension; None: off;
        newton only): each Newton step weighs the pixels of the (blurred) error by
        1 / (1 + e^2 / c^2) at the current belief and accepts a step only if it lowers the Cauchy
        free energy, so pixels the model cannot fit (|e| >> c) stop pulling the belief (for a
        model with a likelihood, e is its channels' error).
    A model with a `variance_weight` lambda > 0 (EnsembleModel's, an extension; newton only) gives its
    predictive variance V (B, P) with `jacobian_with_variance`, and each Newton step weighs the
    pixels of the (blurred) error by the precision 1 / (1 + lambda B V) at the current belief,
    held fixed within the step (its acceptance compares the errors so weighed; with robust_scale
    the Cauchy weights apply on top). The logged error stays that of e_v itself.
    A single trial (B = 1) that diverges raises DivergenceError; in a batch the trial is marked
    failed (mu NaN) and the others go on.
    """
    if not isinstance(params, InferenceParams):
        raise ValueError(f"Expected params as an InferenceParams; got {type(params).__name__}")
    if not is_int(steps) or steps < 1:
        raise ValueError(f"Expected steps as an int >= 1; got {steps!r}")
    bad_patience = not is_int(patience) or patience < 1
    if not (is_real(tol) and math.isfinite(tol) and tol > 0) or bad_patience:
        raise ValueError(f"Expected tol > 0 (rad) and patience an int >= 1; got {tol!r}, {patience!r}")
    steps, patience, tol = int(steps), int(patience), float(tol)
    for name, flag in (("history", history), ("early_exit", early_exit), ("clamp_to_limits", clamp_to_limits)):
        if not isinstance(flag, bool):
            raise ValueError(f"Expected {name} a bool; got {flag!r}")
    if method not in METHODS:
        raise ValueError(f"Expected method in {METHODS}; got {method!r}")
    blur = error_blur_filter(error_blur)
    robust = check_robust_scale(robust_scale)
    if robust is not None and method != "newton":
        raise ValueError(f"Expected method='newton' with robust_scale; got method={method!r}")
    mu0 = check_beliefs(model, mu0, clamp_to_limits=clamp_to_limits)
    x_all = check_images(model, images, mu0)
    scale = gradient_scale(model, params.gradient_space if gradient_space is None else gradient_space, mu0)
    bounds = joint_bounds(model, mu0) if clamp_to_limits else None
    batch, n = mu0.shape
    dev = mu0.device
    model, observe = sensory_form(model)
    if observe is not None:
        x_all = observe(x_all)
    variance_weight = getattr(model, "variance_weight", None)
    if variance_weight and method != "newton":  # 0 weighs every pixel 1: the plain mean, either method
        raise ValueError(f"Expected method='newton' for a model with a variance_weight above 0; got "
                         f"method={method!r} with variance_weight={variance_weight!r}")
    reweigh = model.channel_weights if getattr(model, "adapt_precisions", False) else None
    if reweigh is not None and method != "newton":
        raise ValueError(f"Expected method='newton' for a model that adapts its precisions; got method={method!r}")
    weights = None if reweigh is None else torch.ones(batch, x_all.shape[1], dtype=mu0.dtype, device=dev)
    reweighed = torch.zeros(batch, dtype=torch.bool, device=dev)

    out_mu = mu0.clone()
    out_steps = torch.full((batch,), steps, dtype=torch.long, device=dev)
    out_converged = torch.zeros(batch, dtype=torch.bool, device=dev)
    out_failed = torch.zeros(batch, dtype=torch.bool, device=dev)
    out_error = torch.full((batch,), math.nan, dtype=mu0.dtype, device=dev)
    out_sigma = torch.full((batch,), params.sigma_v, dtype=mu0.dtype, device=dev)
    adapted_at = torch.full((batch,), -1, dtype=torch.long, device=dev)
    mu_hist = torch.empty((steps, batch, n), dtype=mu0.dtype, device=dev) if history else None
    err_hist = torch.full((steps, batch), math.nan, dtype=mu0.dtype, device=dev) if history else None
    messages: list[str] = []

    # The active trials, compacted: ids into the batch and their state.
    ids = torch.arange(batch, device=dev)
    mu, x, sigma = mu0.clone(), x_all, out_sigma.clone()
    adapted = torch.zeros(batch, dtype=torch.bool, device=dev)
    streak = torch.zeros(batch, dtype=torch.long, device=dev)
    prev_step = torch.full((batch,), math.nan, dtype=mu0.dtype, device=dev)
    lm = torch.full((batch,), 1e-3, dtype=mu0.dtype, device=dev)  # Levenberg-Marquardt damping (newton)

    with eval_mode(model):
        for t in range(steps):
            if method == "newton":
                if variance_weight is None:
                    g, jac = jacobian_forward(model, mu)
                else:
                    g, jac, variance = model.jacobian_with_variance(mu)
                    variance = variance.reshape(x.shape)
                    root_p = variance_precision(variance, variance_weight, blur).sqrt()
                g = g.reshape(x.shape)
            else:
                leaf, g = predict_with_graph(model, mu)
            if t == 0:
                check_prediction(g, x)
            e_v = prediction_error(x, g)
            error = mean_squared(e_v)
            if params.error_threshold is not None:
                sigma, now_adapted = adapt_sigma_v(sigma, adapted, error, params.gamma, params.error_threshold)
                adapted_at[ids[now_adapted & ~adapted]] = t
                adapted = now_adapted
            if method == "newton":
                e_fit, j_fit = (e_v, jac) if blur is None else (blur(e_v), blur.jacobian(jac, x.shape[1:]))
                e_plain = e_fit
                if weights is not None:
                    e_fit, j_fit = weigh_channels(e_fit, weights), weigh_channels(j_fit, weights, x.shape[1])
                if variance_weight is not None:
                    e_fit, j_fit = e_fit * root_p, j_fit * root_p.reshape(len(mu), -1, 1)
                e_step, j_step = e_fit, j_fit
                if robust is not None:  # IRLS: the pixels weighed by the Cauchy weights at this belief
                    root_w = cauchy_weights(e_fit, robust).sqrt()
                    e_step, j_step = e_fit * root_w, j_fit * root_w.reshape(len(mu), -1, 1)
                candidate = mu + laplace_newton_step(j_step, e_step, damping=lm)
                if bounds is not None:
                    candidate = torch.maximum(torch.minimum(candidate, bounds[1]), bounds[0])
                with torch.no_grad():
                    e_new = prediction_error(x, model(candidate))
                    e_new = e_new if blur is None else blur(e_new)
                    e_new = e_new if weights is None else weigh_channels(e_new, weights)
                    e_new = e_new if variance_weight is None else e_new * root_p
                    if robust is None:
                        better = mean_squared(e_new) < mean_squared(e_fit)
                    else:
                        better = cauchy_cost(e_new, robust) < cauchy_cost(e_fit, robust)
                new_mu = torch.where(better[:, None], candidate, mu)
                lm = torch.where(better, lm / 3, lm * 10).clamp(1e-6, 1e6)
            else:
                term = perception_term(g, leaf, e_v if blur is None else blur(blur(e_v)), sigma)
                if scale is not None:
                    term = to_normalized(term, scale)
                new_mu = euler_step(mu, belief_derivative(term, None, params.k), params.dt)
            bad = ~torch.isfinite(new_mu).all(dim=1)
            if bounds is not None:
                new_mu = torch.maximum(torch.minimum(new_mu, bounds[1]), bounds[0])
            step_size = (new_mu - mu).abs().amax(dim=1)
            ratio = step_size / prev_step
            settled = (step_size == 0) | ((ratio < 1) & (step_size * ratio < tol * (1 - ratio)))
            if method == "newton":  # near-isotropic steps: a step below tol leaves less than tol to go
                settled = settled | (step_size < tol)
            streak = torch.where(settled, streak + 1, torch.zeros_like(streak))
            if weights is not None:  # settled under the fixed precisions: re-estimate them there, settle again
                due = (streak >= patience) & ~reweighed
                if bool(due.any()):
                    weights[due] = reweigh(e_plain[due])
                    reweighed, streak = reweighed | due, torch.where(due, 0, streak)
                    lm = torch.where(due, torch.full_like(lm, 1e-3), lm)
            prev_step = step_size
            mu = torch.where(bad[:, None], torch.full_like(new_mu, math.nan), new_mu)
            if history:
                mu_hist[t, ids] = mu
                err_hist[t, ids] = error
            done = bad | (streak >= patience) if early_exit else bad
            if bool(done.any()):
                if bool(bad.any()):
                    failed_ids = ids[bad].tolist()
                    if batch == 1:
                        raise DivergenceError(divergence_message(0, t, "belief"))
                    messages += [divergence_message(i, t, "belief") for i in failed_ids]
                    out_failed[ids[bad]] = True
                finished = ids[done]
                out_mu[finished], out_steps[finished] = mu[done], t + 1
                out_converged[finished] = streak[done] >= patience
                out_error[finished], out_sigma[finished] = error[done], sigma[done]
                keep = ~done
                ids, mu, x, sigma = ids[keep], mu[keep], x[keep], sigma[keep]
                adapted, streak, prev_step, error = adapted[keep], streak[keep], prev_step[keep], error[keep]
                lm = lm[keep]
                if weights is not None:
                    weights, reweighed = weights[keep], reweighed[keep]
                if ids.numel() == 0:
                    break

    out_mu[ids], out_converged[ids] = mu, streak >= patience
    out_error[ids], out_sigma[ids] = error, sigma
    if history:
        after = torch.arange(steps, device=dev)[:, None] >= out_steps[None, :]
        mu_hist = torch.where(after[:, :, None], out_mu[None], mu_hist)
    return PerceptionResult(mu=out_mu, steps_run=out_steps, converged=out_converged, failed=out_failed,
                            messages=messages, error=out_error, sigma_v=out_sigma, adapted_at=adapted_at,
                            mu_history=mu_hist, error_history=err_hist)
