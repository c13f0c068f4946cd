"""Multi-start perception (an extension): screen poses of a prior, perceive from the best, keep the lowest error.

Perception descends the free energy from one start, so when the start is far from the truth (the
paper's level 3: the belief starts at another pose) it can settle in a local minimum. This adds a
global step before the local one:

1. `prior_candidates`: C poses drawn once from a prior over the arm's configurations (by default
   the authors' Gaussian, the distribution the benchmark's poses come from), within the limits;
2. `screen_starts`: one forward pass of the candidates scores each against every observation by
   the mean squared prediction error through perception's low-pass; the best ones, each at least
   `separation` (rad, max over the joints) from the start and from every one chosen before it, so
   that they do not all lie in one basin, join the start;
3. perception runs from every start, batched; `best_start` keeps, for each observation, the start
   whose final belief has the lowest `visual_error` (the free energy up to constants: the same
   image and the same Sigma_v). The start itself is always among them, so the kept belief's error
   is never above that of the single-start perception.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .constants import JOINT_LIMITS, JOINT_NAMES, NAO_GAUSSIAN_COV, NAO_GAUSSIAN_MEAN
from .ensemble_model import variance_precision
from .image_blur import GaussianBlur
from .number_checks import is_int, nonnegative, positive
from .perception import check_beliefs, check_images, error_blur_filter, eval_mode, sensory_form
from .robust_likelihood import cauchy_cost, check_robust_scale

MAX_DRAWS_PER_CANDIDATE = 100


def prior_candidates(count: int, *, seed: int, mean=NAO_GAUSSIAN_MEAN, cov=NAO_GAUSSIAN_COV,
                     joint_names=JOINT_NAMES) -> torch.Tensor:
    """(count, n) float32 poses (rad) drawn from the Gaussian (mean (n,), cov (n, n)) with the
    generator seeded by `seed`, redrawn until within JOINT_LIMITS of joint_names."""
    if not is_int(count) or count < 1:
        raise ValueError(f"Expected count an int >= 1; got {count!r}")
    mean, cov = np.asarray(mean, dtype=np.float64), np.asarray(cov, dtype=np.float64)
    n = len(joint_names)
    if mean.shape != (n,) or cov.shape != (n, n):
        raise ValueError(f"Expected mean ({n},) and cov ({n}, {n}) for joints {tuple(joint_names)}; "
                         f"got {mean.shape} and {cov.shape}")
    limits = np.array([JOINT_LIMITS.get(name, (-math.inf, math.inf)) for name in joint_names])
    rng = np.random.default_rng(seed)
    kept: list[np.ndarray] = []
    for _ in range(MAX_DRAWS_PER_CANDIDATE):
        q = rng.multivariate_normal(mean, cov, size=count)
        kept += list(q[np.all((q >= limits[:, 0]) & (q <= limits[:, 1]), axis=1)])
        if len(kept) >= count:
            return torch.tensor(np.array(kept[:count]), dtype=torch.float32)
    raise ValueError(f"Expected a prior with mass inside the joint limits; {len(kept)} of "
                     f"{MAX_DRAWS_PER_CANDIDATE * count} draws fell inside")


def local_candidates(mu0: torch.Tensor, count: int, *, spread: float, seeds, joint_names=JOINT_NAMES) -> torch.Tensor:
    """(B, count, n) poses (rad, mu0's dtype) near each start mu0 (B, n): mu0 + N(0, spread^2 I),
    spread in rad, each trial's drawn by a generator seeded by its own entry of seeds (B ints, so a
    trial's candidates do not depend on the others in its batch), clipped to JOINT_LIMITS. For a
    start that is already near the truth (levels 1 and 2), where the prior's poses far off would find
    the model's far minima."""
    if not is_int(count) or count < 1:
        raise ValueError(f"Expected count an int >= 1; got {count!r}")
    spread = positive(spread, "spread", "rad")
    if mu0.ndim != 2 or mu0.shape[1] != len(joint_names):
        raise ValueError(f"Expected mu0 of shape (B, {len(joint_names)}); got {tuple(mu0.shape)}")
    seeds = [int(seed) for seed in seeds]
    if len(seeds) != len(mu0):
        raise ValueError(f"Expected one seed per start ({len(mu0)}); got {len(seeds)}")
    offsets = np.stack([np.random.default_rng(seed).normal(0.0, spread, size=(count, len(joint_names)))
                        for seed in seeds])
    limits = np.array([JOINT_LIMITS.get(name, (-math.inf, math.inf)) for name in joint_names])
    poses = np.clip(mu0.detach().cpu().double().numpy()[:, None] + offsets, limits[:, 0], limits[:, 1])
    return torch.as_tensor(poses, dtype=mu0.dtype, device=mu0.device)


def _observed(model, images: torch.Tensor, blur: GaussianBlur | None) -> torch.Tensor:
    """Observations (B, 1, H, W) in the model's sensory form, through the blur, flattened to (B, P)."""
    observe = sensory_form(model)[1]
    out = images if observe is None else observe(images)
    out = out if blur is None else blur(out)
    return out.reshape(len(out), -1)


def _predicted(model, mu: torch.Tensor, blur: GaussianBlur | None, batch_size: int) -> torch.Tensor:
    """The predictions at mu (B, n) in the model's sensory form, through the blur, flattened to (B, P)."""
    module = sensory_form(model)[0]
    parts = []
    with eval_mode(model), torch.no_grad():
        for start in range(0, len(mu), batch_size):
            g = module(mu[start:start + batch_size])
            g = g if blur is None else blur(g)
            parts.append(g.reshape(len(g), -1))
    return torch.cat(parts)


def _variance_precision(model, mu: torch.Tensor, variance_weight: float, blur: GaussianBlur | None,
                        batch_size: int) -> torch.Tensor:
    """(B, P) the pixel precisions 1 / (1 + lambda B V) of an ensemble with a variance weight at mu (B, n)."""
    parts = []
    with eval_mode(model), torch.no_grad():
        for start in range(0, len(mu), batch_size):
            variance = model.predict_with_variance(mu[start:start + batch_size])[1]
            parts.append(variance_precision(variance, variance_weight, blur).reshape(len(variance), -1))
    return torch.cat(parts)


def visual_error(model, images, mu: torch.Tensor, *, error_blur: float = 0.0, robust_scale: float | None = None,
                 batch_size: int = 256) -> torch.Tensor:
    """(B,) mean squared prediction error of beliefs mu (B, n) rad on images (B, 1, H, W) in [0, 1],
    through a Gaussian low-pass of std error_blur pixels (0: none), in the model's sensory form
    (FusedModel: its likelihood's channels at the fixed precisions). NaN beliefs give NaN. With
    robust_scale c: the Cauchy free energy per pixel instead (robust_likelihood.cauchy_cost), what
    perceive with that robust_scale lowers. A model with a `variance_weight` lambda (EnsembleModel's)
    has each pixel of the blurred error weighed by its precision 1 / (1 + lambda B V) at that belief,
    as perceive weighs it (the log-determinant of the variance left out, as perceive's steps leave it)."""
    mu = torch.as_tensor(mu)
    bad = ~torch.isfinite(mu).all(dim=1)
    safe = check_beliefs(model, torch.where(bad[:, None], torch.zeros_like(mu), mu), name="mu", clamp_to_limits=False)
    x = check_images(model, images, safe)
    blur = error_blur_filter(error_blur)
    robust = check_robust_scale(robust_scale)
    e = _observed(model, x, blur) - _predicted(model, safe, blur, batch_size)
    variance_weight = getattr(model, "variance_weight", None)
    if variance_weight is not None:
        e = e * _variance_precision(model, safe, variance_weight, blur, batch_size).sqrt()
    cost = e.pow(2).mean(dim=1) if robust is None else cauchy_cost(e, robust)
    return torch.where(bad, torch.full_like(e[:, 0], math.nan), cost)


def screen_starts(model, images, mu0: torch.Tensor, candidates: torch.Tensor, count: int, *,
                  error_blur: float = 0.0, separation: float = 0.2, batch_size: int = 256) -> torch.Tensor:
    """(B, count, n) starting beliefs (rad): mu0 (B, n) first, then the count - 1 candidates (C, n),
    or each trial's own (B, C, n) (local_candidates), whose predicted images are nearest each
    observation (images (B, 1, H, W) in [0, 1]; mean squared error through a low-pass of std
    error_blur pixels), best first, each at least `separation` rad (max over the joints) from mu0
    and from the ones before it. Where fewer candidates are that far apart, the rest repeat the
    nearest of all."""
    if not is_int(count) or count < 1:
        raise ValueError(f"Expected count an int >= 1; got {count!r}")
    separation = nonnegative(separation, "separation", "rad")
    mu0 = check_beliefs(model, mu0)
    candidates = torch.as_tensor(candidates).to(mu0)
    per_trial = candidates.ndim == 3
    if per_trial and candidates.shape[0] != len(mu0):
        raise ValueError(f"Expected per-trial candidates (B, C, n) with B = {len(mu0)}; got {tuple(candidates.shape)}")
    flat = check_beliefs(model, candidates.reshape(-1, candidates.shape[-1]) if per_trial else candidates,
                         name="candidates")
    candidates = flat.reshape(candidates.shape) if per_trial else flat
    available = candidates.shape[-2]
    if count > 1 and available < count - 1:
        raise ValueError(f"Expected at least count - 1 = {count - 1} candidates; got {available}")
    x = check_images(model, images, mu0)
    starts = [mu0]
    if count > 1:
        blur = error_blur_filter(error_blur)
        obs = _observed(model, x, blur).double()
        if per_trial:
            pred = _predicted(model, flat, blur, batch_size).double().reshape(len(mu0), available, -1)
            scores = (pred - obs[:, None]).pow(2).sum(dim=2)  # (B, C)
            pool = candidates
        else:
            pred = _predicted(model, candidates, blur, batch_size).double()
            scores = (obs.pow(2).sum(1, keepdim=True) + pred.pow(2).sum(1)[None] - 2 * obs @ pred.T)  # (B, C)
            pool = candidates[None].expand(len(mu0), -1, -1)
        rows = torch.arange(len(mu0), device=mu0.device)
        fallback = pool[rows, scores.argmin(dim=1)]

        def near(pose: torch.Tensor) -> torch.Tensor:  # (B, n) -> (B, C): candidates within the separation
            return (pool - pose[:, None]).abs().amax(dim=2) < separation

        blocked = near(mu0)
        for _ in range(count - 1):
            masked = scores.masked_fill(blocked, math.inf)
            best = masked.argmin(dim=1)
            pick = torch.where(torch.isinf(masked.gather(1, best[:, None])), fallback, pool[rows, best])
            starts.append(pick)
            blocked = blocked | near(pick)
    return torch.stack(starts, dim=1)


def best_start(errors: torch.Tensor) -> torch.Tensor:
    """errors (B, K), each trial's final visual error from each of its K starts (NaN: the start
    failed) -> (B,) int64 index of the lowest; a trial whose every start failed gets 0."""
    if errors.ndim != 2 or errors.shape[1] < 1:
        raise ValueError(f"Expected errors of shape (B, K) with K >= 1; got {tuple(errors.shape)}")
    return torch.nan_to_num(errors, nan=math.inf).argmin(dim=1)
