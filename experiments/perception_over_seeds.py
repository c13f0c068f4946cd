"""A model's perception MAE over benchmark runs that differ only in their trial seed.

    python experiments/perception_over_seeds.py --results results/RUN_SEED0 results/RUN_SEED1 ...
        [--model decoder] [--levels 1 2] [--out FILE.json]

Each run's summary.json gives the per-joint mean absolute error at each level; this prints them
per seed, their mean over the seeds (the pooled MAE, every run having the same number of trials)
with the min and max, and that mean as a multiple of the paper's Table 2. The runs must share
the configuration perception reads apart from the trial seed (they may differ in the action's
settings and the number of workers), or the spread would mix settings with draws of the 50 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai.atomic_io import atomic_text  # noqa: E402
from pixelai.benchmark.metrics import PAPER_TABLE2  # noqa: E402
from pixelai.benchmark.run import ADDED_SETTINGS  # noqa: E402
from pixelai.benchmark.trials import ADDED_TRIAL_SETTINGS  # noqa: E402
from pixelai.constants import JOINT_NAMES  # noqa: E402


ACTION_ONLY = ("action_steps", "jacobian_tol", "efference_copy", "noise_streams")
"""Settings perception does not read (with every action_* one): runs may differ in them."""


def _setting(config: dict) -> dict:
    """The configuration a comparison over seeds must hold fixed: all that perception reads."""
    config = {**ADDED_SETTINGS, **config}  # a run recorded before a setting existed had its original value
    setting = {k: v for k, v in config.items()
               if k not in ("models", "tasks", "levels", *ACTION_ONLY) and not k.startswith("action_")}
    trials = {**ADDED_TRIAL_SETTINGS, **config["trials"]}
    setting["trials"] = {k: v for k, v in trials.items() if k != "seed"}
    return setting


def load_runs(dirs: list[Path], model: str, levels: list[int]) -> dict:
    """{seed: {level: (n,) MAE per joint (deg)}} from the runs' summary.json, checked alike."""
    runs, reference = {}, None
    for d in dirs:
        path = d / "summary.json"
        if not path.is_file():
            raise ValueError(f"Expected a benchmark results directory with summary.json; got {d}")
        summary = json.loads(path.read_text())
        config = summary["provenance"]["config"]
        seed = config["trials"]["seed"]
        if seed in runs:
            raise ValueError(f"Expected one run per trial seed; got seed {seed} twice ({d})")
        setting = _setting(config)
        if reference is None:
            reference = (d, setting)
        elif setting != reference[1]:
            diff = sorted(k for k in setting.keys() | reference[1].keys() if setting.get(k) != reference[1].get(k))
            raise ValueError(f"Expected runs that differ only in their trial seed; got {d} differing from "
                             f"{reference[0]} in {diff}")
        perception = summary["results"].get(model, {}).get("perception", {})
        missing = [lvl for lvl in levels if str(lvl) not in perception]
        if missing:
            raise ValueError(f"Expected {model} perception at levels {levels} in {path}; got none at {missing}")
        runs[seed] = {lvl: np.array([perception[str(lvl)]["mae_deg"][j]["mean"] for j in JOINT_NAMES])
                      for lvl in levels}
    return runs


def over_seeds(seeds: list, rows: np.ndarray) -> dict:
    """Per-joint figures (S, n) of S seeds: each seed's, rounded, and their mean, min and max."""
    entry = {"per_seed": {str(s): [round(float(v), 3) for v in row] for s, row in zip(seeds, rows)}}
    for name, stat in (("mean", rows.mean(axis=0)), ("min", rows.min(axis=0)), ("max", rows.max(axis=0))):
        entry[name] = {j: round(float(v), 3) for j, v in zip(JOINT_NAMES, stat)}
    return entry


def print_over_seeds(entry: dict, rows: np.ndarray) -> None:
    """Print over_seeds' figures, a seed to a line, then the mean, min and max."""
    for s, row in zip(entry["per_seed"], rows):
        print(f"  seed {s}: " + " / ".join(f"{v:.3f}" for v in row))
    for name in ("mean", "min", "max"):
        print(f"  {name} over {len(rows)} seeds: " + " / ".join(f"{v:.3f}" for v in entry[name].values()))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, nargs="+", required=True, help="benchmark results directories")
    ap.add_argument("--model", default="decoder", help="model name in the runs (default: %(default)s)")
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2], choices=(1, 2, 3),
                    help="levels (default: %(default)s)")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = ap.parse_args(argv)
    try:
        runs = load_runs(args.results, args.model, args.levels)
    except ValueError as err:
        ap.error(str(err))
    seeds = sorted(runs)
    report = {"model": args.model, "seeds": seeds, "results": [str(d) for d in args.results], "levels": {}}
    print(f"{args.model} perception MAE (deg; {', '.join(JOINT_NAMES)}) over trial seeds {seeds}")
    for lvl in args.levels:
        rows = np.array([runs[s][lvl] for s in seeds])
        paper = np.array([m for m, _ in PAPER_TABLE2[lvl]])
        entry = over_seeds(seeds, rows)
        entry["mean_over_paper"] = {j: round(float(v), 3) for j, v in zip(JOINT_NAMES, rows.mean(axis=0) / paper)}
        report["levels"][str(lvl)] = entry
        print(f"level {lvl}")
        print_over_seeds(entry, rows)
        print("  paper: " + " / ".join(f"{v:.3f}" for v in paper) + "; mean / paper: " +
              " / ".join(f"{v:.2f}x" for v in entry["mean_over_paper"].values()))
    if args.out is not None:
        atomic_text(args.out, json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
