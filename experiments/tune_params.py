"""Grid search of the benchmark's inference parameters for one model, on a tuning trial set.

    python experiments/tune_params.py --model decoder --task perception --level 1 \
        --sigma-v 500 1000 2000 4000
    python experiments/tune_params.py --model decoder --task action --level 1 \
        --sigma-v 40 80 160 --beta 2e-4 5e-4 --damping 1 3

The trial set uses --seed 1 by default, not the benchmark's seed 0, so the benchmark is never
tuned on its own trials. For action, every setting starts the camera noise from seed + 1, so all
settings see the same noise. Prints one line per setting (mean MAE or goal error in degrees,
success rate, median steps) and writes the table as JSON to --out. The chosen values go into
pixelai/benchmark/params.py with the command that found them.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch

from pixelai import load_forward_model
from pixelai.atomic_io import atomic_text
from pixelai.benchmark.metrics import summarise_action, summarise_perception
from pixelai.benchmark.params import benchmark_params
from pixelai.benchmark.runner import run_action, run_perception
from pixelai.benchmark.trials import TrialConfig, build_trial_set


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="decoder", help="registry name (default: %(default)s)")
    ap.add_argument("--model-option", action="append", default=[], metavar="KEY=VALUE",
                    help="a string option for load_forward_model, repeatable (e.g. path=runs/mine/best.pt)")
    ap.add_argument("--task", choices=["perception", "action"], default="perception")
    ap.add_argument("--level", type=int, choices=[1, 2, 3], default=1)
    ap.add_argument("--cores", type=int, default=6, help="cores of the tuning set (default: %(default)s)")
    ap.add_argument("--tests-per-core", type=int, default=3, help="(default: %(default)s)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the tuning set (default: %(default)s)")
    ap.add_argument("--steps", type=int, default=None, help="steps per trial (default: 1500 perception, 600 action)")
    ap.add_argument("--method", nargs="+", default=["gradient"], choices=["gradient", "newton"],
                    help="update(s) to try (default: gradient)")
    ap.add_argument("--sigma-v", nargs="+", type=float, required=True, help="Sigma_v values to try")
    ap.add_argument("--beta", nargs="+", type=float, default=[None], help="attractor gains to try (action)")
    ap.add_argument("--damping", nargs="+", type=float, default=[None], help="action damping values to try (1/s)")
    ap.add_argument("--k", nargs="+", type=float, default=[None], help="belief gains K to try")
    ap.add_argument("--jacobian-tol", type=float, default=0.0,
                    help="action, newton: Jacobian reuse tolerance (rad; see ActiveInferenceAgent; default: %(default)s)")
    ap.add_argument("--action-error", choices=("goal", "prediction"), default="goal",
                    help="action: what the action descends (see ActiveInferenceAgent; default: %(default)s)")
    ap.add_argument("--action-ridge", nargs="+", type=float, default=[0.0],
                    help="ridges on the action's Newton metric to try (fraction of its mean diagonal; newton only)")
    ap.add_argument("--action-trust-window", nargs="+", type=int, default=[0],
                    help="action ridge adaptation windows to try (steps; newton with --action-error goal; 0: off)")
    ap.add_argument("--action-blur", nargs="+", type=float, default=[0.0],
                    help="blur stds of the action's goal error to try (pixels; with --action-error goal; 0: off)")
    ap.add_argument("--perception-blur", nargs="+", type=float, default=[0.0],
                    help="blur stds of perception's prediction error to try (pixels; 0: off)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    ap.add_argument("--out", type=Path, default=Path("results/tuning.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    ts = build_trial_set(TrialConfig(n_cores=args.cores, tests_per_core=args.tests_per_core, seed=args.seed))
    target, starts = ts.trials(args.level)
    truth, images = ts.cores[target], ts.core_images[target]
    options = dict(text.split("=", 1) for text in args.model_option if "=" in text)
    if len(options) != len(args.model_option):
        raise SystemExit(f"Expected --model-option KEY=VALUE; got {args.model_option}")
    model = load_forward_model(args.model, **options).eval()
    base = {m: benchmark_params(args.model, args.task, args.level, m) for m in ("gradient", "newton")}
    rows = []
    world = None
    if args.task == "action":
        from renderers.nao_world import NaoWorld

        world = NaoWorld(noise_std=ts.config.noise_std, seed=args.seed + 1)
    grid = itertools.product(args.method, args.sigma_v, args.beta, args.damping, args.k, args.action_ridge,
                             args.action_trust_window, args.action_blur, args.perception_blur)
    for method, sigma_v, beta, damping, k, ridge, window, blur, perception_blur in grid:
        if (ridge or window) and (method != "newton" or args.task != "action"):
            continue
        if ((window or blur) and args.action_error != "goal") or (blur and args.task != "action"):
            continue
        if perception_blur and args.task != "perception":
            continue
        change = {"sigma_v": sigma_v}
        if k is not None:
            change["k"] = k
        if beta is not None:
            change["beta"] = beta
        if damping is not None:
            change["action_damping"] = damping
        params = replace(base[method], **change)
        t0 = time.perf_counter()
        if args.task == "perception":
            r = run_perception(model, images, starts, truth, params, args.steps or 1500, method=method,
                               error_blur=perception_blur)
            s = summarise_perception(r["mu"], truth, r["steps"], r["failed"])
            score = f"MAE {s['mean_mae_deg']:.3f} deg, within 1 deg {s['within_1deg']:.0%}"
        else:
            r = run_action(model, world, images, truth, starts, params, args.steps or 600, method=method,
                           jacobian_tol=args.jacobian_tol if method == "newton" else 0.0,
                           action_error=args.action_error, action_ridge=ridge, action_trust_window=window,
                           action_blur=blur, noise_seed=args.seed + 1)
            s = summarise_action(r["q"], r["mu"], truth, r["steps"], r["failed"])
            score = f"goal error {s['mean_goal_error_deg']:.3f} deg, success {s['success_rate']:.0%}"
        seconds = time.perf_counter() - t0
        print(f"method={method} {change} action_ridge={ridge} action_trust_window={window} action_blur={blur} "
              f"perception_blur={perception_blur}: {score}, median steps {s['steps_median']:.0f}, {seconds:.0f} s",
              flush=True)
        rows.append({"method": method, "action_ridge": ridge, "action_trust_window": window, "action_blur": blur,
                     "perception_blur": perception_blur, "params": asdict(params), "summary": s, "seconds": seconds})
    if world is not None:
        world.close()
    atomic_text(args.out, json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=2))
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
