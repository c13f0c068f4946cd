"""The benchmark's action on the trials of chosen cores, with some settings changed: a quick A/B.

    python experiments/action_on_cores.py --trials results/s14_width1_lowcov_full --cores 3 21 36 39 46 42 \
        [--level 2] [--model decoder] [--model-option path=runs/mine/best.pt] \
        [--set action_blur=8 action_blur_when_still=20 ...] [--out F.json]

Runs one chunk of the benchmark's action (pixelai.benchmark.run's own chunk runner, so each
trial has the full benchmark's noise stream and, with the same settings, its result) on the
10 tests per level of each core given, from the trial set of a results directory (its
trials.npz). --set overrides BenchmarkConfig fields (KEY=VALUE; the value is read as the
field's type; the others keep the benchmark's defaults). Prints and writes, per core, the
successes (every joint within 2 deg of the goal), each trial's largest final joint error and
final observed error to the goal (mean squared, 1e-4 units); and the trial-steps and seconds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai.atomic_io import atomic_text  # noqa: E402
from pixelai.benchmark.metrics import SUCCESS_DEG  # noqa: E402
from pixelai.benchmark.run import BenchmarkConfig, _run_chunk  # noqa: E402
from pixelai.benchmark.trials import TrialSet  # noqa: E402
from pixelai.registry import load_forward_model  # noqa: E402


def true_or_false(value: str) -> bool:
    """"true" / "false" (any case) -> bool; ValueError otherwise."""
    if value.lower() not in ("true", "false"):
        raise ValueError(value)
    return value.lower() == "true"


SETTABLE = {"action_steps": int, "action_blur": float, "action_blur_when_still": int, "action_blur_above": float,
            "action_limit_tol": float, "efference_copy": true_or_false, "action_reperceive": int,
            "action_ridge": float, "action_trust_window": int, "action_patience": int, "action_stall_window": int,
            "action_stall_tol": float, "jacobian_tol": float, "method": str, "action_error": str}


def parse_settings(items: list[str]) -> dict:
    """["KEY=VALUE", ...] -> {KEY: value} for the BenchmarkConfig fields in SETTABLE."""
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or key not in SETTABLE:
            raise SystemExit(f"Expected --set KEY=VALUE with KEY among {sorted(SETTABLE)}; got {item!r}")
        try:
            out[key] = SETTABLE[key](value)
        except ValueError:
            kind = "bool (true or false)" if SETTABLE[key] is true_or_false else SETTABLE[key].__name__
            raise SystemExit(f"Expected {key} as {kind}; got {value!r}") from None
    return out


def run_cores(trials: TrialSet, cores: list[int], level: int, model_name: str, options: dict, settings: dict) -> dict:
    """The action chunk of the given cores' tests; returns per-core and total figures."""
    from renderers.nao_world import NaoWorld

    n_cores, tests = trials.starts[level].shape[:2]
    bad = [c for c in cores if not 0 <= c < n_cores]
    if bad:
        raise SystemExit(f"Expected cores in 0..{n_cores - 1}; got {bad}")
    cfg = BenchmarkConfig(models=(model_name,), trials=trials.config, **settings)
    model = load_forward_model(model_name, **options).eval()
    rows = np.concatenate([np.arange(c * tests, (c + 1) * tests) for c in cores])
    t0 = time.perf_counter()
    with NaoWorld(noise_std=trials.config.noise_std) as world:
        res = _run_chunk(model, model_name, "action", level, cfg, trials, 0, rows, world)
    err = np.degrees(np.abs(res["q"] - res["truth"]))
    ok = np.all(err < SUCCESS_DEG, axis=1) & ~res["failed"]
    goal_error = res["goal_error"][res["steps"] - 1, np.arange(len(rows))]
    per_core = {int(c): {"successes": int(ok[res["target"] == c].sum()),
                         "max_error_deg": np.round(err[res["target"] == c].max(axis=1), 2).tolist(),
                         "goal_error_1e4": np.round(goal_error[res["target"] == c] * 1e4, 2).tolist()}
                for c in cores}
    return {"level": level, "model": model_name, "settings": {f.name: getattr(cfg, f.name) for f in fields(cfg)
                                                             if f.name in SETTABLE},
            "successes": int(ok.sum()), "trials": len(rows), "trial_steps": int(res["steps"].sum()),
            "seconds": round(time.perf_counter() - t0, 1), "cores": per_core}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=Path, required=True, help="a results directory (its trials.npz)")
    ap.add_argument("--cores", type=int, nargs="+", required=True, help="core indices")
    ap.add_argument("--level", type=int, default=2, choices=[1, 2, 3])
    ap.add_argument("--model", default="decoder")
    ap.add_argument("--model-option", action="append", default=[], metavar="KEY=VALUE",
                    help="a string option for load_forward_model, repeatable")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help=f"among {sorted(SETTABLE)}")
    ap.add_argument("--out", type=Path, default=None, help="JSON file to write (default: none)")
    args = ap.parse_args(argv)
    path = args.trials / "trials.npz"
    if not path.is_file():
        raise SystemExit(f"Expected a results directory with trials.npz; got {args.trials}")
    if any("=" not in text for text in args.model_option):
        raise SystemExit(f"Expected --model-option KEY=VALUE (an option of --model); got {args.model_option}")
    options = dict(text.split("=", 1) for text in args.model_option)
    report = run_cores(TrialSet.load(path), args.cores, args.level, args.model, options, parse_settings(args.set))
    for core, r in report["cores"].items():
        print(f"core {core}: {r['successes']} / {len(r['max_error_deg'])}  max joint error {r['max_error_deg']}  "
              f"goal error (1e-4) {r['goal_error_1e4']}")
    print(f"{report['successes']} / {report['trials']} succeed; {report['trial_steps']} trial-steps in "
          f"{report['seconds']} s; settings {report['settings']}")
    if args.out is not None:
        atomic_text(args.out, json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
