"""Where the action's failures end: in a local minimum of the image error itself, or on a slope.

    python experiments/action_failure_landscape.py --results results/s9_full_action_trust \
        [--model decoder] [--levels 1 2] [--delta 0.5] [--out RESULTS/action_failure_landscape.json]

For every failed action trial of one model in a results directory (trials.csv, trials.npz), the
image error to the goal, f(q) = mean((x(q) - rho)^2) with x the world's view without pixel noise
and rho the trial's goal image, at the arm's final pose and at its 8 neighbours q +- delta (deg)
along each joint (within the limits). A final pose that none of its neighbours improves on is a
local minimum of f along the joints: no image-based descent, whatever its model, leaves it by
small steps. One that a neighbour improves on was left on a slope, where the model's Jacobian or
the trial's stop held it. For comparison, the same test at each trial's start pose. Prints the
counts per level; writes them and each trial's f and best neighbour as JSON (default: beside
trials.csv).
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
from pixelai.benchmark.trials import TrialSet  # noqa: E402
from pixelai.constants import JOINT_NAMES  # noqa: E402


def neighbours(q: np.ndarray, delta: float, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(m, n) the poses q +- delta (rad) along each joint that lie within [lower, upper]."""
    out = []
    for j in range(len(q)):
        for sign in (1.0, -1.0):
            p = q.copy()
            p[j] += sign * delta
            if lower[j] <= p[j] <= upper[j]:
                out.append(p)
    return np.array(out)


def is_local_minimum(f_at: float, f_neighbours: np.ndarray) -> bool:
    """No neighbour lowers the error."""
    return bool(np.all(f_neighbours >= f_at))


def failed_trials(path: Path, model: str, level: int) -> list[dict]:
    with open(path, newline="") as f:
        return [row for row in csv.DictReader(f) if row["model"] == model and row["task"] == "action"
                and int(row["level"]) == level and row["success"] != "1" and row["failed"] != "1"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, required=True, help="a benchmark results directory with action runs")
    ap.add_argument("--model", default="decoder", help="the model whose failures to examine (default: %(default)s)")
    ap.add_argument("--levels", nargs="+", type=int, default=[1, 2], choices=[1, 2, 3])
    ap.add_argument("--delta", type=float, default=0.5, help="neighbour step (deg; default: %(default)s)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if not args.delta > 0:
        raise SystemExit(f"Expected --delta > 0 (deg); got {args.delta}")
    from renderers.nao_world import NaoWorld

    trials = TrialSet.load(args.results / "trials.npz")
    delta = np.radians(args.delta)
    report = {"results": str(args.results), "model": args.model, "delta_deg": args.delta, "levels": {}}
    with NaoWorld() as world:
        def error(q, rho):
            return float(np.mean((world.reset(q) - rho) ** 2))

        def examine(q, rho):
            f_q = error(q, rho)
            f_n = np.array([error(p, rho) for p in neighbours(q, delta, world.lower, world.upper)])
            return {"f": f_q, "best_neighbour": float(f_n.min()), "local_minimum": is_local_minimum(f_q, f_n)}

        for level in args.levels:
            rows = failed_trials(args.results / "trials.csv", args.model, level)
            if not rows:
                raise SystemExit(f"Expected failed {args.model} action trials at level {level} in {args.results}; got none")
            per_trial = {}
            for row in rows:
                rho = trials.core_images[int(row["core"])]
                pose = {at: np.clip([float(row[f"{at}_{j}"]) for j in JOINT_NAMES], world.lower, world.upper)
                        for at in ("q", "start")}  # clipped: the CSV's rounding
                per_trial[int(row["trial"])] = {"final": examine(pose["q"], rho), "start": examine(pose["start"], rho)}
            at_min = {at: sum(t[at]["local_minimum"] for t in per_trial.values()) for at in ("final", "start")}
            report["levels"][str(level)] = {"failures": len(per_trial), "final_local_minima": at_min["final"],
                                            "start_local_minima": at_min["start"], "trials": per_trial}
            print(f"level {level}: {len(per_trial)} failures; the final pose is a local minimum of the image error "
                  f"(+-{args.delta:g} deg along each joint) in {at_min['final']}, the start pose in {at_min['start']}")
    out = args.out or args.results / "action_failure_landscape.json"
    atomic_text(out, json.dumps(report, indent=2))
    print(f"saved {out}")
    return report


if __name__ == "__main__":
    main()
