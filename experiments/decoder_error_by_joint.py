"""Where in a joint's range decoder checkpoints err: their per-image squared error on a dataset, by bins of one joint.

    python experiments/decoder_error_by_joint.py CHECKPOINT [CHECKPOINT ...] --dataset FILE.npz
        [--joint LElbowYaw] [--edges -2.09 -1.0 -0.8 -0.5 0 2.09] [--samples N]

For each checkpoint it prints the mean squared error per pixel against the dataset's images
(pixelai make-dataset's, with their camera noise) over all of its first --samples views and over
the views whose --joint lies in each bin [edges[i], edges[i+1]). Use a dataset the checkpoints were
not trained on. The default bins show the tail of ElbowYaw where the hand turns its fingers to the
camera, the views every decoder here fits worst (docs/decoder_training.md, "the hand's fingers").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai.constants import JOINT_NAMES  # noqa: E402
from pixelai.data import load_dataset  # noqa: E402
from decoder_vs_world import per_image_mse  # noqa: E402


def by_bins(values: np.ndarray, errors: np.ndarray, edges: list[float]) -> list[tuple[float, float, int, float]]:
    """(low, high, views, mean error) per bin [low, high) of values; NaN for an empty bin."""
    rows = []
    for low, high in zip(edges[:-1], edges[1:]):
        inside = (values >= low) & (values < high)
        rows.append((low, high, int(inside.sum()), float(errors[inside].mean()) if inside.any() else float("nan")))
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+", help="decoder checkpoints (ConvDecoder .pt)")
    ap.add_argument("--dataset", required=True, help="a pixelai make-dataset .npz the checkpoints were not trained on")
    ap.add_argument("--joint", default="LElbowYaw", choices=JOINT_NAMES, help="the joint to bin by (default: %(default)s)")
    ap.add_argument("--edges", type=float, nargs="+", default=[-2.09, -1.0, -0.8, -0.5, 0.0, 2.09],
                    help="bin edges in rad, increasing (default: %(default)s)")
    ap.add_argument("--samples", type=int, default=None, help="use the first N views (default: all)")
    args = ap.parse_args(argv)
    if len(args.edges) < 2 or any(b <= a for a, b in zip(args.edges, args.edges[1:])):
        ap.error(f"Expected at least two increasing --edges; got {args.edges}")
    if args.samples is not None and args.samples < 1:
        ap.error(f"Expected --samples >= 1; got {args.samples}")
    data = load_dataset(args.dataset)
    angles, images = data["angles"][:args.samples], data["images"][:args.samples]
    values = angles[:, JOINT_NAMES.index(args.joint)]
    report = {}
    for path in args.checkpoints:
        errors = per_image_mse(path, angles, images)
        rows = by_bins(values, errors, args.edges)
        report[str(path)] = {"mean": float(errors.mean()), "bins": rows}
        print(f"{path}: MSE {errors.mean():.5f} over {len(errors)} views of {args.dataset}")
        for low, high, n, err in rows:
            print(f"  {args.joint} in [{low:g}, {high:g}): {err:.5f} ({n} views)")
    return report


if __name__ == "__main__":
    main()
