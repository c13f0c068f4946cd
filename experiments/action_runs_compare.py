"""Two action benchmark runs on the same trials, side by side: which trials succeed, how failures end.

    python experiments/action_runs_compare.py --baseline results/s8_full_action \
        --results results/s9_full_action_trust [--model decoder] [--levels 1 2 3] [--far 45]
        [--out RESULTS/action_runs_compare.json]

Reads both runs' per-trial results (trials.csv, matched by level and trial) and prints, per level
and run: the success rate (every joint within 2 deg of the goal), the number of failures, of
failures that end with a joint more than --far deg from the goal, of trials that ran every step,
and the steps run in all, and its failures per goal core (the cores with failures, most first);
for the pair, the trials that succeed in both and in one only. Where a
run's chunks hold each trial's action ridge per step (`action_ridge`), also the trials whose
ridge rose above its start. Writes the figures as JSON (default: beside the second trials.csv).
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
from pixelai.benchmark.run import load_results  # noqa: E402
from pixelai.constants import JOINT_NAMES  # noqa: E402


def load_action(path: Path, model: str, level: int) -> dict[int, tuple[float, bool, int, int]]:
    """trial -> (largest joint error to the goal (deg), success, steps, goal core) of one model's
    action level."""
    out = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if row["model"] == model and row["task"] == "action" and int(row["level"]) == level:
                err = max(abs(float(row[f"q_{j}"]) - float(row[f"true_{j}"])) for j in JOINT_NAMES)
                out[int(row["trial"])] = (float(np.degrees(err)), row["success"] == "1", int(row["steps"]),
                                          int(row["core"]))
    return out


def run_figures(trials: dict, far: float, max_steps: int) -> dict:
    """The per-run figures of one level (see the module docstring)."""
    err = np.array([t[0] for t in trials.values()])
    ok = np.array([t[1] for t in trials.values()])
    steps = np.array([t[2] for t in trials.values()])
    cores, counts = np.unique([t[3] for t in trials.values() if not t[1]], return_counts=True)
    order = np.lexsort((cores, -counts))  # most failures first, then by core
    return {"trials": int(len(ok)), "success_rate": round(float(ok.mean()), 4), "failures": int((~ok).sum()),
            f"failures_beyond_{far:g}deg": int((~ok & (err > far)).sum()),
            "ran_every_step": int((steps >= max_steps).sum()), "steps": int(steps.sum()),
            "failures_per_core": {str(int(cores[i])): int(counts[i]) for i in order}}


def ridge_rose(results: Path, model: str, level: int) -> int | None:
    """Trials whose action ridge rose above its first value, if the run's chunks recorded it."""
    merged = load_results(results, model, "action", level)
    if merged is None or "action_ridge" not in merged:
        return None
    ridge = merged["action_ridge"]
    return int((ridge.max(axis=0) > ridge[0]).sum())


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", type=Path, required=True, help="the first results directory")
    ap.add_argument("--results", type=Path, required=True, help="the second results directory")
    ap.add_argument("--model", default="decoder", help="the model's name in both runs (default: %(default)s)")
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3], choices=[1, 2, 3])
    ap.add_argument("--far", type=float, default=45.0, help="a failure this far off (deg) counts as far (default: 45)")
    ap.add_argument("--out", type=Path, default=None, help="JSON output (default: RESULTS/action_runs_compare.json)")
    args = ap.parse_args(argv)
    runs = {"baseline": args.baseline, "results": args.results}
    for path in runs.values():
        if not (path / "trials.csv").is_file() or not (path / "config.json").is_file():
            ap.error(f"Expected a benchmark results directory with trials.csv and config.json at {path}; got none")
    report = {"baseline": str(args.baseline), "results": str(args.results), "model": args.model, "levels": {}}
    for level in args.levels:
        trials = {name: load_action(path / "trials.csv", args.model, level) for name, path in runs.items()}
        if not all(trials.values()):
            continue
        if set(trials["baseline"]) != set(trials["results"]):
            ap.error(f"Expected both runs to hold the same level-{level} trials; got {len(trials['baseline'])} "
                     f"and {len(trials['results'])} that differ")
        entry = {}
        for name, path in runs.items():
            max_steps = json.loads((path / "config.json").read_text())["config"]["action_steps"]
            entry[name] = run_figures(trials[name], args.far, max_steps)
            entry[name]["ridge_rose"] = ridge_rose(path, args.model, level)
        a, b = ({t: v[1] for t, v in trials[name].items()} for name in runs)
        entry["succeed_in_both"] = sum(a[t] and b[t] for t in a)
        entry["succeed_in_baseline_only"] = sum(a[t] and not b[t] for t in a)
        entry["succeed_in_results_only"] = sum(b[t] and not a[t] for t in a)
        report["levels"][str(level)] = entry
    if not report["levels"]:
        ap.error(f"Expected {args.model} action trials at levels {args.levels} in both runs; got none")
    atomic_text(args.out or args.results / "action_runs_compare.json", json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
