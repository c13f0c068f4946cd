"""How a model's perception error splits: within-1-degree rates, and bias per core against spread.

    python experiments/perception_error_breakdown.py --results results/full_perception
        [--model decoder] [--levels 1 2] [--coverage-split 0.2] [--out RESULTS/perception_breakdown.json]

Reads the benchmark's per-trial results (trials.csv) and prints, per level:
- the share of trials with every joint within 1 deg of the truth, and per joint;
- the median absolute error per joint;
- the gross errors: the trials with a joint more than 5 deg off, and the cores they are at;
- per core (its 10 tests share the true pose): the mean signed error of mu - truth (the core's
  bias: what the model's minimum is off by there) and the spread of the tests around it; the
  mean over cores of |bias| against the mean within-core std says whether the error is the
  model's (bias) or the search's (spread);
- with --coverage-split C, the same figures for the cores whose view the arm covers at most C of
  (rendered in the world from the run's trials.npz) and for the rest: where little of the arm is
  seen, an image error moves the minimum further.
Writes the figures as JSON (default: beside trials.csv).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai.atomic_io import atomic_text  # noqa: E402
from pixelai.constants import JOINT_NAMES  # noqa: E402


def load_trials(path: Path, model: str, level: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(core (N,), mu (N, n), truth (N, n)) in rad of one model's perception trials at a level."""
    core, mu, truth = [], [], []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if row["model"] == model and row["task"] == "perception" and int(row["level"]) == level:
                core.append(int(row["core"]))
                mu.append([float(row[f"mu_{j}"]) for j in JOINT_NAMES])
                truth.append([float(row[f"true_{j}"]) for j in JOINT_NAMES])
    return np.array(core, dtype=np.int64), np.array(mu).reshape(-1, len(JOINT_NAMES)), \
        np.array(truth).reshape(-1, len(JOINT_NAMES))


GROSS_DEG = 5.0
"""deg: a trial with a joint further off than this counts as a gross error (a wrong minimum)."""


def breakdown(core: np.ndarray, mu: np.ndarray, truth: np.ndarray) -> dict:
    """The figures above for one level; errors in degrees."""
    signed = np.degrees(mu - truth)
    err = np.abs(signed)
    finite = np.isfinite(err).all(axis=1)
    signed, err, core = signed[finite], err[finite], core[finite]
    cores = np.unique(core)
    bias = np.array([signed[core == c].mean(axis=0) for c in cores])
    spread = np.array([signed[core == c].std(axis=0) for c in cores])

    def per_joint(values) -> dict:
        return {j: round(float(v), 3) for j, v in zip(JOINT_NAMES, values)}

    gross = (err > GROSS_DEG).any(axis=1)
    return {"trials": int(len(err)), "failed": int((~finite).sum()), "cores": int(len(cores)),
            "all_joints_within_1deg": round(float((err < 1).all(axis=1).mean()), 3),
            "gross_errors": {"threshold_deg": GROSS_DEG, "trials": int(gross.sum()),
                             "cores": sorted(int(c) for c in np.unique(core[gross]))},
            "within_1deg": per_joint((err < 1).mean(axis=0)),
            "mae_deg": per_joint(err.mean(axis=0)), "median_abs_error_deg": per_joint(np.median(err, axis=0)),
            "mean_abs_core_bias_deg": per_joint(np.abs(bias).mean(axis=0)),
            "mean_within_core_std_deg": per_joint(spread.mean(axis=0))}


def core_coverage(results: Path) -> np.ndarray:
    """(cores,) fraction of each core's view the arm covers, rendered from RESULTS/trials.npz."""
    from renderers.nao_world import NaoWorld

    with np.load(results / "trials.npz") as f:
        cores = f["cores"]
    coverage = []
    with NaoWorld() as world:
        for q in cores:
            world.reset(q.astype(np.float64))
            coverage.append(world.arm_coverage())
    return np.array(coverage)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, required=True, help="a benchmark results directory (with trials.csv)")
    ap.add_argument("--model", default="decoder", help="the model's name in the results (default: %(default)s)")
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3], choices=[1, 2, 3],
                    help="levels to analyse, those present in the results (default: 1 2 3)")
    ap.add_argument("--coverage-split", type=float, default=None, metavar="C",
                    help="also split the cores at this arm coverage of their view, e.g. 0.2 (needs pybullet)")
    ap.add_argument("--out", type=Path, default=None, help="JSON output (default: RESULTS/perception_breakdown.json)")
    args = ap.parse_args(argv)
    csv_path = args.results / "trials.csv"
    if not csv_path.is_file():
        ap.error(f"Expected the benchmark's per-trial results at {csv_path}; got no file")
    if args.coverage_split is not None and not 0 < args.coverage_split < 1:
        ap.error(f"Expected --coverage-split in (0, 1); got {args.coverage_split}")
    coverage = core_coverage(args.results) if args.coverage_split is not None else None
    report = {"results": str(args.results), "model": args.model, "levels": {}}
    for level in args.levels:
        core, mu, truth = load_trials(csv_path, args.model, level)
        if len(core):
            report["levels"][str(level)] = breakdown(core, mu, truth)
            if coverage is not None:
                low = coverage[core] <= args.coverage_split
                report["levels"][str(level)]["by_coverage"] = {
                    f"coverage <= {args.coverage_split}": breakdown(core[low], mu[low], truth[low]),
                    f"coverage > {args.coverage_split}": breakdown(core[~low], mu[~low], truth[~low])}
    if not report["levels"]:
        ap.error(f"Expected {args.model} perception trials at levels {args.levels} in {csv_path}; got none")
    atomic_text(args.out or args.results / "perception_breakdown.json", json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
