"""Where perception would settle: the fixed-point shift of a forward model, and a loss on it.

Perception descends (x - g(mu))^T B^2 (x - g(mu)); linearised at the true pose q, its fixed point
lies at q + delta with

    delta = (J^T B^2 J (1 + damping))^-1 J^T B^2 (x - g(q)),     J = dg/dmu at q,

the Laplace-Newton step (free_energy.metric_solve) from the truth. A decoder's per-core perception
error on the benchmark is this shift (experiments/fixed_point_shift.py measures how closely), and
where the arm is barely seen J^T J is small, so a small image residual moves the minimum far
while adding little to the per-pixel MSE. `fixed_point_penalty` lets training weigh that residual
by what it does to perception.
"""

from __future__ import annotations

import math

import torch

from .free_energy import metric_solve
from .image_blur import GaussianBlur


def fixed_point_shift(jac: torch.Tensor, residual: torch.Tensor, *, blur: float = 0.0,
                      damping: float = 1e-3) -> torch.Tensor:
    """delta (B, n) rad: the linearised shift of perception's fixed point from the true pose.

    jac: (B, P, n) dg/dmu at the true poses (rad^-1), P = 56 * 80; residual: (B, 1, 56, 80),
    x - g(q). blur: the std (pixels) of the low-pass B that perception sees its error through
    (perceive's error_blur; 0: none). Differentiable in residual (and in jac).
    """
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
    if not scale > 0:
        raise ValueError(f"Expected scale > 0 (rad); got {scale}")
    sq = (delta ** 2).sum(dim=1)
    return (scale ** 2 * (torch.sqrt(1 + sq / scale ** 2) - 1)).mean()
