"""Replay a recorded action benchmark under other stop rules: what each would have cost and changed.

    python experiments/action_stop_rules.py --results results/s11_action_trial_noise \
        [--model decoder] [--levels 1 2 3] [--patience 30 10] [--stall-window 0 100 200]
        [--stall-tol 0.02] [--out RESULTS/action_stop_rules.json]

A run whose chunks hold each trial's q and observed error to the goal per step (`q_history`,
`goal_error`, recorded since each trial has its own noise stream) is replayed step by step
through pixelai.benchmark.stopping.ActionStop with every combination of the rules' settings.
A trial's path does not depend on when the other trials stop, so a rule that stops it earlier
than the recording gives the result the run would have had: the trial's q at that step. For each
level and rule it prints the success rate (every joint within 2 deg of the goal), the successes
it loses and gains against the recording, the median steps and the trial-steps (the benchmark's
time is in proportion to them) against the recording's. Writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai.atomic_io import atomic_text  # noqa: E402
from pixelai.benchmark.metrics import SUCCESS_DEG  # noqa: E402
from pixelai.benchmark.run import ADDED_SETTINGS, load_results  # noqa: E402
from pixelai.benchmark.stopping import replay_stops  # noqa: E402


def outcome(q_history: np.ndarray, stops: np.ndarray, truth: np.ndarray, failed: np.ndarray) -> np.ndarray:
    """(B,) bool: every joint within SUCCESS_DEG of the goal at each trial's stop step."""
    q = q_history[stops - 1, np.arange(len(stops))]
    return np.all(np.degrees(np.abs(q - truth)) < SUCCESS_DEG, axis=1) & ~failed


def rule_figures(r: dict, recorded_ok: np.ndarray, min_steps: int, **rule) -> dict:
    """One rule's figures on one level's merged chunks r (see the module docstring)."""
    stops = replay_stops(r["q_history"], r["start"], r["goal_error"], r["steps"], min_steps=min_steps, **rule)
    ok = outcome(r["q_history"], stops, r["truth"], r["failed"])
    return {**rule, "success_rate": round(float(ok.mean()), 4), "lost": int((recorded_ok & ~ok).sum()),
            "gained": int((ok & ~recorded_ok).sum()), "steps_median": float(np.median(stops)),
            "trial_steps": int(stops.sum()), "trial_steps_ratio": round(float(stops.sum() / r["steps"].sum()), 4)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, required=True, help="a benchmark results directory")
    ap.add_argument("--model", default="decoder", help="the model's name in the run (default: %(default)s)")
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3], choices=[1, 2, 3])
    ap.add_argument("--patience", type=int, nargs="+", default=[30, 20, 10],
                    help="steps with the arm still (at most the recording's; default: 30 20 10)")
    ap.add_argument("--stall-window", type=int, nargs="+", default=[0, 100, 150, 200, 300],
                    help="steps without a fall of the goal error; 0: off (default: 0 100 150 200 300)")
    ap.add_argument("--stall-tol", type=float, nargs="+", default=[0.02], help="the relative fall that counts")
    ap.add_argument("--min-steps", type=int, default=50, help="no stop before this step (default: 50)")
    ap.add_argument("--out", type=Path, default=None, help="JSON output (default: RESULTS/action_stop_rules.json)")
    args = ap.parse_args(argv)
    if not (args.results / "config.json").is_file():
        ap.error(f"Expected a benchmark results directory with config.json at {args.results}; got none")
    recorded = {**ADDED_SETTINGS, **json.loads((args.results / "config.json").read_text())["config"]}
    if recorded["early_exit"]:  # a replay can stop a trial earlier than its recording, never later
        if max(args.patience) > recorded["action_patience"]:
            ap.error(f"Expected --patience at most the recording's {recorded['action_patience']}; "
                     f"got {max(args.patience)}")
        if recorded["action_stall_window"]:
            ap.error(f"Expected a recording without the stall rule; got action_stall_window "
                     f"{recorded['action_stall_window']} in {args.results}")
    report = {"results": str(args.results), "model": args.model, "min_steps": args.min_steps, "levels": {}}
    for level in args.levels:
        r = load_results(args.results, args.model, "action", level)
        if r is None:
            continue
        if "q_history" not in r or "goal_error" not in r:
            ap.error(f"Expected chunks that record q_history and goal_error in {args.results}; got an older run")
        recorded_ok = outcome(r["q_history"], r["steps"], r["truth"], r["failed"])
        rows = [rule_figures(r, recorded_ok, args.min_steps, patience=p, stall_window=w, stall_tol=tol)
                for p, w, tol in itertools.product(args.patience, args.stall_window, args.stall_tol)]
        report["levels"][str(level)] = {"trials": int(len(recorded_ok)),
                                        "recorded_success_rate": round(float(recorded_ok.mean()), 4), "rules": rows}
        print(f"level {level}: {len(recorded_ok)} trials, recorded success {recorded_ok.mean():.1%}")
        print("| patience | stall window | stall tol | success | lost | gained | median steps | trial-steps |")
        print("|---|---|---|---|---|---|---|---|")
        for row in rows:
            print(f"| {row['patience']} | {row['stall_window']} | {row['stall_tol']:g} | {row['success_rate']:.1%} "
                  f"| {row['lost']} | {row['gained']} | {row['steps_median']:g} | {row['trial_steps_ratio']:.3f} |")
    if not report["levels"]:
        ap.error(f"Expected {args.model} action trials at levels {args.levels} in {args.results}; got none")
    atomic_text(args.out or args.results / "action_stop_rules.json", json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
