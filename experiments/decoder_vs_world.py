"""How well decoder checkpoints predict the world on fresh poses from the authors' Gaussian.

    python experiments/decoder_vs_world.py CHECKPOINT [CHECKPOINT ...] [--poses 64] [--seed 123]
        [--world-seed 5] [--coverage-split 0.2]

Draws --poses seeded poses from the authors' Gaussian (the benchmark's cores come from it),
clipped to the joint limits and kept when the arm covers > 4 % of the view, renders them in the
world (pixel noise 0.007, seeded) and prints each checkpoint's mean and median per-image squared
error against those observations, and the same for the views the arm covers at most
--coverage-split of and for the rest. tests/test_conv_decoder.py bounds the shipped decoder's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai.constants import JOINT_LIMITS, JOINT_NAMES, NAO_GAUSSIAN_COV, NAO_GAUSSIAN_MEAN  # noqa: E402
from pixelai.conv_decoder import ConvDecoder  # noqa: E402


def fresh_views(poses: int, seed: int, world_seed: int, *, coverage: list | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(angles (N, 4) rad, observations (N, 1, 56, 80)) of N in-view poses from the authors' Gaussian;
    each view's arm coverage is appended to `coverage` when it is given."""
    from renderers.nao_world import NaoWorld

    lo, hi = (np.array([JOINT_LIMITS[n][i] for n in JOINT_NAMES]) for i in (0, 1))
    rng = np.random.default_rng(seed)
    angles, views = [], []
    with NaoWorld(noise_std=0.007, seed=world_seed) as world:
        while len(angles) < poses:
            q = np.clip(rng.multivariate_normal(NAO_GAUSSIAN_MEAN, NAO_GAUSSIAN_COV), lo, hi)
            view = world.reset(q)
            covered = world.arm_coverage()
            if covered > 0.04:
                angles.append(q)
                views.append(view)
                coverage is not None and coverage.append(covered)
    return np.array(angles), np.array(views)


def per_image_mse(checkpoint, angles: np.ndarray, views: np.ndarray, batch: int = 500) -> np.ndarray:
    """(N,) mean squared error of each of the checkpoint's predictions against the views (N, 1, 56, 80)."""
    model = ConvDecoder.from_checkpoint(checkpoint).eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(angles), batch):
            pred = model(torch.tensor(angles[i:i + batch], dtype=torch.float32)).numpy()
            out.append(((pred - views[i:i + batch]) ** 2).mean(axis=(1, 2, 3)))
    return np.concatenate(out)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", type=Path, help="ConvDecoder checkpoints")
    ap.add_argument("--poses", type=int, default=64, help="fresh in-view poses (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=123, help="seed of the poses (default: %(default)s)")
    ap.add_argument("--world-seed", type=int, default=5, help="seed of the world's pixel noise (default: %(default)s)")
    ap.add_argument("--coverage-split", type=float, default=0.2,
                    help="arm coverage that splits the views in two groups (default: %(default)s)")
    args = ap.parse_args(argv)
    if args.poses < 1:
        ap.error(f"Expected --poses >= 1; got {args.poses}")
    if not 0 < args.coverage_split < 1:
        ap.error(f"Expected --coverage-split in (0, 1); got {args.coverage_split}")
    coverage = []
    angles, views = fresh_views(args.poses, args.seed, args.world_seed, coverage=coverage)
    low = np.array(coverage) <= args.coverage_split
    report = {}
    for path in args.checkpoints:
        mse = per_image_mse(path, angles, views)
        report[str(path)] = {"mean": float(mse.mean()), "median": float(np.median(mse)),
                             "mean_low_coverage": float(mse[low].mean()) if low.any() else None,
                             "mean_high_coverage": float(mse[~low].mean()) if (~low).any() else None}
        groups = ", ".join(f"{name} {mse[part].mean():.5f} ({int(part.sum())} views)" for name, part in
                           ((f"coverage <= {args.coverage_split}", low), (f"> {args.coverage_split}", ~low)) if part.any())
        print(f"{path}: MSE mean {mse.mean():.5f}, median {np.median(mse):.5f} ({args.poses} poses); {groups}")
    return report


if __name__ == "__main__":
    main()
