"""A heavy-tailed (Cauchy) pixel likelihood: perception's extension for views a model cannot draw.

The paper's likelihood is Gaussian, F_g = sum_k e_k^2 / (2 Sigma_v) with e = x - g(mu): a pixel
the model gets badly wrong (a finger a decoder blurs away, a highlight a silhouette lacks) pulls
the belief as hard as its squared error, and the belief moves to cover it with the wrong pose.
The Cauchy (Student-t, one degree of freedom) likelihood of scale c,

    F_g = sum_k (c^2 / 2) log(1 + e_k^2 / c^2)      (up to Sigma_v and constants),

is quadratic for |e_k| << c, where it equals the paper's, and grows only logarithmically beyond
it: a pixel's pull, dF/de_k = w_k e_k with w_k = 1 / (1 + e_k^2 / c^2), fades for residuals
well above c. Perception's Newton update minimises it by iteratively reweighted least squares
(Holland & Welsch, 1977): each step is the Gauss-Newton step of the squared error with the pixels
weighed by w at the current belief. That minimises a quadratic bound on the linearised Cauchy
cost, so it is a descent step (J^T W e is the cost's gradient), and its fixed points are the
cost's stationary points. In predictive-coding terms w_k is a per-pixel precision, re-estimated
from the pixel's own prediction error.

For a fused model (pixelai.FusedModel) the error is that of the likelihood's channels, sqrt(p_k)
B_k (x - g_k): member k's pixels meet the scale c / sqrt(p_k) in its own intensity units.
"""

from __future__ import annotations

import math

import torch

from .number_checks import is_real

MIN_SCALE = 1e-4
"""The smallest scale accepted: far below any image's noise, and well above where (e / c)^2
overflows in float32."""


def check_robust_scale(scale) -> float | None:
    """`scale` as a float >= MIN_SCALE, or None (off); raises ValueError for anything else."""
    if scale is None:
        return None
    if not is_real(scale) or not (math.isfinite(scale) and scale >= MIN_SCALE):
        raise ValueError(f"Expected robust_scale >= {MIN_SCALE} (image intensity units, e.g. 0.3) or None (off); "
                         f"got {scale!r}")
    return float(scale)


def cauchy_weights(e: torch.Tensor, scale: float) -> torch.Tensor:
    """w = 1 / (1 + e^2 / c^2), the shape of the error e: each pixel's weight in the IRLS step."""
    return 1.0 / (1.0 + (e / scale).pow(2))


def cauchy_cost(e: torch.Tensor, scale: float) -> torch.Tensor:
    """(B,): mean over pixels of (c^2 / 2) log(1 + e^2 / c^2) for an error e (B, ...), the
    Cauchy free energy up to Sigma_v and constants (per pixel, as mean_squared is)."""
    return (0.5 * scale ** 2) * torch.log1p((e / scale).pow(2)).flatten(1).mean(dim=1)
