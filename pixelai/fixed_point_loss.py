"""Where perception would settle: the fixed-point shift of a forward model, and a loss on it.

Perception descends (x - g(mu))^T B^2 (x - g(mu)); linearised at the true pose q, its fixed point
lies at q + delta with

    delta = (H + damping diag(H))^-1 J^T B^2 (x - g(q)),     H = J^T B^2 J,  J = dg/dmu at q,

the Laplace-Newton step (free_energy.metric_solve, Levenberg-Marquardt damping 1e-3 as perceive's)
from the truth. It closely predicts a decoder's per-core perception error on the benchmark
(experiments/fixed_point_shift.py measures how closely), and where the arm is barely seen H is
small, so a small image residual moves the minimum far while adding little to the per-pixel MSE.
`fixed_point_penalty` lets training weigh that residual by what it does to perception.

Linearised at the truth, a network can lower delta without moving the minimum itself (the image
error past the first Newton step is not seen), so `settle` finds the minimum first: a few
Levenberg-Marquardt steps from the truth to mu*, and `settled_shift` is delta = mu* - q in value,
with the gradient of the step above taken at mu*, J held fixed there: the implicit-function
gradient of mu* under the Gauss-Newton metric, d mu*/d theta = -H^-1 J^T B^2 d g(mu*)/d theta.
"""

from __future__ import annotations

import math

import torch

from .free_energy import metric_solve
from .ensemble_model import variance_precision
from .image_blur import GaussianBlur
from .number_checks import is_int


def fixed_point_shift(jac: torch.Tensor, residual: torch.Tensor, *, blur: float = 0.0,
                      damping: float = 1e-3, pixel_weights: torch.Tensor | None = None) -> torch.Tensor:
    """delta (B, n) rad: the linearised shift of perception's fixed point from the true pose.

    jac: (B, P, n) dg/dmu at the true poses (image units per rad), P = C * H * W; residual:
    (B, C, H, W), x - g(q) in image units (intensities in [0, 1]), the same dtype. blur: the std
    (pixels) of the low-pass B that perception sees its error through (perceive's error_blur;
    0: none). damping: metric_solve's. pixel_weights: (B, C, H, W) precisions W > 0 on the
    blurred error (J^T B W B J and J^T B W B r; None: 1). Differentiable in residual (and in jac).
    """
    if not (math.isfinite(blur) and blur >= 0):
        raise ValueError(f"Expected blur >= 0 (pixels); got {blur!r}")
    if jac.dtype != residual.dtype:
        raise ValueError(f"Expected jac and residual of one dtype; got {jac.dtype} and {residual.dtype}")
    if jac.ndim != 3 or residual.ndim != 4 or jac.shape[0] != residual.shape[0] \
            or jac.shape[1] != math.prod(residual.shape[1:]):
        raise ValueError(f"Expected jac (B, P, n) and residual (B, C, H, W) with P = C * H * W; got "
                         f"{tuple(jac.shape)} and {tuple(residual.shape)}")
    if blur:
        smooth = GaussianBlur(blur)
        jac, residual = smooth.jacobian(jac, residual.shape[1:]), smooth(residual)
    if pixel_weights is not None:
        if pixel_weights.shape != residual.shape:
            raise ValueError(f"Expected pixel_weights shaped like the residual {tuple(residual.shape)}; got "
                             f"{tuple(pixel_weights.shape)}")
        root = pixel_weights.sqrt()
        jac, residual = jac * root.reshape(len(jac), -1, 1), residual * root
    return metric_solve(jac, residual, damping=damping)


def settle(jacobian, angles: torch.Tensor, images: torch.Tensor, *, steps: int, blur: float = 0.0,
           damping: float = 1e-3, variance_weight: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(mu* (B, n) rad, dg/dmu there (B, P, n)): where perception settles from the true poses.

    `steps` Levenberg-Marquardt steps on (x - g(mu))^T B^2 (x - g(mu)) from angles (B, n) rad,
    each sample's damping (from `damping`) divided by 3 after a step that lowers its error and
    multiplied by 4, the step undone, after one that does not. jacobian: mu (B, n) -> (g(mu)
    (B, P), dg/dmu (B, P, n)), e.g. ConvDecoder.jacobian in eval mode, called `steps` + 1 times
    under no_grad; images (B, C, H, W) the views x there, P = C * H * W; blur as fixed_point_shift's.
    variance_weight lambda (an ensemble's, pixelai.EnsembleModel): jacobian also returns the
    predictive variance V (B, P), and each step weighs the blurred error by 1 / (1 + lambda B V) at
    the current mu, as perceive does.
    """
    if not is_int(steps) or steps < 0:
        raise ValueError(f"Expected steps an int >= 0; got {steps!r}")
    smooth = GaussianBlur(blur) if blur else None

    def blurred(t):
        return t if smooth is None else smooth(t)

    def evaluate(mu):  # g, J and the pixel weights at mu (None without variance_weight)
        out = jacobian(mu)
        if variance_weight is None:
            return out[0], out[1], None
        return out[0], out[1], variance_precision(out[2].reshape(images.shape), variance_weight, smooth)

    def error(g, weights):  # (B,) the blurred squared image error, weighed
        squared = blurred(images - g.reshape(images.shape)) ** 2
        return (squared if weights is None else weights * squared).flatten(1).sum(dim=1)

    with torch.no_grad():
        mu = angles
        g, jac, weights = evaluate(mu)
        err = error(g, weights)
        lam = torch.full_like(err, damping)
        for _ in range(steps):
            trial = mu + fixed_point_shift(jac, images - g.reshape(images.shape), blur=blur, damping=lam,
                                           pixel_weights=weights)
            g_new, jac_new, weights_new = evaluate(trial)
            err_trial = error(g_new, weights)  # under the weights the step was taken with
            better = err_trial < err
            keep = better[:, None]
            mu, g = torch.where(keep, trial, mu), torch.where(keep, g_new, g)
            jac = torch.where(keep[:, :, None], jac_new, jac)
            if weights is not None:
                weights = torch.where(keep[:, :, None, None], weights_new, weights)
            err = torch.where(better, err_trial if weights is None else error(g_new, weights_new), err)
            lam = torch.where(better, lam / 3, lam * 4).clamp(1e-6, 1e6)
    return mu, jac


def settled_shift(jacobian, predict, angles: torch.Tensor, images: torch.Tensor, *, steps: int,
                  blur: float = 0.0, damping: float = 1e-3) -> torch.Tensor:
    """delta (B, n) rad: mu* - q, mu* where `settle` stops from the true poses q (angles), with
    the gradient of the step fixed_point_shift takes there, J held fixed: through predict(mu*)
    (B, C, H, W) or (B, P), the differentiable g, the implicit-function gradient of mu* in g's
    parameters. steps 0: the linearised shift at the truth, fixed_point_shift's. jacobian, images,
    blur and damping as settle's."""
    at, jac = settle(jacobian, angles, images, steps=steps, blur=blur, damping=damping)
    step = fixed_point_shift(jac, images - predict(at).reshape(images.shape), blur=blur, damping=damping)
    return step if steps == 0 else (at - angles) + step - step.detach()


def fixed_point_penalty(delta: torch.Tensor, scale: float) -> torch.Tensor:
    """Mean pseudo-Huber loss of ||delta|| per sample, in rad^2: ||delta||^2 / 2 below `scale`
    (rad), growing as scale * ||delta|| above it, so that a few views the model cannot yet place
    (a hand at the frame's edge) do not swamp the rest."""
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"Expected a finite scale > 0 (rad); got {scale}")
    if delta.ndim != 2:
        raise ValueError(f"Expected delta of shape (B, n); got {tuple(delta.shape)}")
    sq = (delta ** 2).sum(dim=1)
    return (scale ** 2 * (torch.sqrt(1 + sq / scale ** 2) - 1)).mean()
