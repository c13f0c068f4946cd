"""Where perception would settle: the fixed-point shift of a forward model, and a loss on it.

Perception descends (x - g(mu))^T B^2 (x - g(mu)); linearised at the true pose q, its fixed point
lies at q + delta with

    delta = (H + damping diag(H))^-1 J^T B^2 (x - g(q)),     H = J^T B^2 J,  J = dg/dmu at q,

the Laplace-Newton step (free_energy.metric_solve, Levenberg-Marquardt damping 1e-3 as perceive's)
from the truth. It closely predicts a decoder's per-core perception error on the benchmark
(experiments/fixed_point_shift.py measures how closely), and where the arm is barely seen H is
small, so a small image residual moves the minimum far while adding little to the per-pixel MSE.
`fixed_point_penalty` lets training weigh that residual by what it does to perception.
"""

from __future__ import annotations

import math

import torch

from .free_energy import metric_solve
from .image_blur import GaussianBlur


def fixed_point_shift(jac: torch.Tensor, residual: torch.Tensor, *, blur: float = 0.0,
                      damping: float = 1e-3) -> torch.Tensor:
    """delta (B, n) rad: the linearised shift of perception's fixed point from the true pose.

    jac: (B, P, n) dg/dmu at the true poses (image units per rad), P = C * H * W; residual:
    (B, C, H, W), x - g(q) in image units (intensities in [0, 1]), the same dtype. blur: the std
    (pixels) of the low-pass B that perception sees its error through (perceive's error_blur;
    0: none). damping: metric_solve's. Differentiable in residual (and in jac).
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
    return metric_solve(jac, residual, damping=damping)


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
