"""Hard views: the samples of a dataset at which a decoder's perception would end farthest from the truth.

At each sample (pose q, view x) the decoder's linearised fixed-point shift delta (B, n) rad
(`pixelai.fixed_point_loss.fixed_point_shift`, through perception's blur) says where perception
would settle; its score is sum_j |delta_j| in degrees. `select_hard_views` keeps the given share of
the highest-scoring samples: a training set that spends the decoder's fit where the benchmark
measures its error (the views where the arm is barely seen, or seen along a direction the image
hardly changes with, and the decoder's residual is large).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tqdm import tqdm

from .fixed_point_loss import fixed_point_shift
from .free_energy import jacobian_forward
from .number_checks import is_int


def fixed_point_scores(model, angles: np.ndarray, images: np.ndarray, *, blur: float = 2.0, batch: int = 250,
                       show_progress: bool = True) -> np.ndarray:
    """(N,) float64: sum over the joints of |delta| (deg) at each sample.

    model: a ForwardModel (a ConvDecoder's own `jacobian` is used); angles: (N, n) rad; images:
    (N, 1, H, W) float in [0, 1], the views at those poses, of the model's image shape; blur:
    perception's error blur (pixels, 0: none)."""
    if angles.ndim != 2 or images.ndim != 4 or len(angles) != len(images):
        raise ValueError(f"Expected angles (N, n) and images (N, 1, H, W) of one N; got {angles.shape} and {images.shape}")
    if not is_int(batch) or batch < 1:
        raise ValueError(f"Expected batch an int >= 1; got {batch!r}")
    scores = np.empty(len(angles))
    with torch.no_grad():
        for start in tqdm(range(0, len(angles), batch), desc="fixed-point shifts", disable=not show_progress):
            q = torch.as_tensor(angles[start:start + batch], dtype=torch.float32, device=model.device)
            g, jac = jacobian_forward(model, q)
            x = torch.as_tensor(images[start:start + batch], dtype=torch.float64, device=model.device)
            if g.shape[1:].numel() != x.shape[1:].numel():
                raise ValueError(f"Expected images of the model's {g.shape[1:].numel()} pixels; got shape {tuple(x.shape[1:])}")
            delta = fixed_point_shift(jac.double(), x - g.double().reshape(x.shape), blur=blur)
            scores[start:start + len(q)] = np.degrees(delta.abs().sum(dim=1).cpu().numpy())
    return scores


def select_hard_views(data: dict, scores: np.ndarray, *, fraction: float, selection: dict) -> dict:
    """The `fraction` of `data`'s samples (a load_dataset dict) with the highest `scores`, in their
    original order, as a dataset dict for save_dataset (images back to uint8). Its provenance is
    the source's, its counts the kept samples', with a "selection" entry: `selection` (what scored
    them) plus the share, the threshold score and the pool's size and counts."""
    if not (math.isfinite(fraction) and 0 < fraction <= 1):
        raise ValueError(f"Expected 0 < fraction <= 1; got {fraction!r}")
    n = len(data["angles"])
    if scores.shape != (n,) or not np.all(np.isfinite(scores)):
        raise ValueError(f"Expected finite scores of shape ({n},); got shape {scores.shape}")
    keep = max(1, int(round(fraction * n)))
    chosen = np.sort(np.argsort(-scores, kind="stable")[:keep])
    source = data["provenance"]
    methods = source.get("methods", [])
    counts = {m: int(np.sum(data["method"][chosen] == i)) for i, m in enumerate(methods)}
    provenance = {**source, "counts": counts, "selection": {
        **selection, "fraction": fraction, "pool": n, "pool_counts": source.get("counts"), "kept": keep,
        "threshold_score_deg": float(scores[chosen].min()),
        "mean_score_deg": {"kept": float(scores[chosen].mean()), "pool": float(scores.mean())}}}
    return {"angles": data["angles"][chosen],
            "images": np.round(data["images"][chosen, 0] * 255.0).astype(np.uint8),
            "method": data["method"][chosen], "provenance": provenance}
