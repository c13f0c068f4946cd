"""Speed of the benchmark's action against a plain reference loop, measured in one run.

    python benchmarks/action_speed.py [--model decoder] [--trials 4] [--level 1] [--out ...]

Reference: one trial at a time, every one of the 1500 steps, the paper's gradient update with
its action error x - g(mu) (as the released code ran it). Then the same trials in one batch:
the same update with the benchmark's stop (a trial ends once its arm has been still for 30
steps), and the benchmark's default (the Laplace-Newton update, action error x - rho, its
trust window and blur, the same stop). Every run starts the world's pixel noise from the same
seed. Prints times, ratios against the reference, trial-steps and success rates (every joint
within 2 deg of the goal); saves JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai import load_forward_model  # noqa: E402
from pixelai.atomic_io import atomic_text  # noqa: E402
from pixelai.benchmark.params import benchmark_params  # noqa: E402
from pixelai.benchmark.run import BenchmarkConfig  # noqa: E402
from pixelai.benchmark.runner import run_action  # noqa: E402
from pixelai.benchmark.trials import TrialConfig, build_trial_set  # noqa: E402
from pixelai.data import git_commit  # noqa: E402
from renderers.nao_world import NaoWorld  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="decoder")
    ap.add_argument("--trials", type=int, default=4, help="trials of the subset (default: %(default)s)")
    ap.add_argument("--level", type=int, default=1, choices=[1, 2, 3])
    ap.add_argument("--steps", type=int, default=1500, help="steps per trial (default: the benchmark's 1500)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the trials and of the camera noise")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/action_speed.json"))
    args = ap.parse_args(argv)
    if args.trials < 1 or args.steps < 1:
        raise SystemExit(f"Expected --trials and --steps >= 1; got {args.trials}, {args.steps}")

    ts = build_trial_set(TrialConfig(n_cores=max(2, args.trials), tests_per_core=1, seed=args.seed))
    target, starts = ts.trials(args.level)
    target, starts = target[:args.trials], starts[:args.trials]
    goals, truth = ts.core_images[target], ts.cores[target]
    model = load_forward_model(args.model).eval()
    gradient = benchmark_params(args.model, "action", args.level, "gradient")
    newton = benchmark_params(args.model, "action", args.level, "newton")
    noise_seed = args.seed + 1
    default = BenchmarkConfig()

    def run(rows, params, **kw):
        return run_action(model, world, goals[rows], truth[rows], starts[rows], params, args.steps,
                          noise_seed=noise_seed, **kw)

    def timed(fn):
        t0 = time.perf_counter()
        res = fn()
        return res, time.perf_counter() - t0

    def summary(q, steps, seconds):
        success = np.all(np.degrees(np.abs(q - truth)) < 2.0, axis=1)
        return {"seconds": seconds, "trial_steps": int(np.sum(steps)), "success_rate": float(success.mean())}

    with NaoWorld(noise_std=ts.config.noise_std) as world:
        singles, t_ref = timed(lambda: [run(slice(i, i + 1), gradient, early_exit=False, method="gradient",
                                            action_error="prediction") for i in range(len(starts))])
        runs = {
            "gradient_batched_stop": timed(lambda: run(slice(None), gradient, method="gradient",
                                                       action_error="prediction")),
            "newton_goal_batched_stop": timed(lambda: run(slice(None), newton, method="newton", action_error="goal",
                                                          action_trust_window=default.action_trust_window,
                                                          action_blur=default.action_blur,
                                                          action_blur_when_still=default.action_blur_when_still,
                                                          action_limit_tol=default.action_limit_tol)),
        }
    report = {"model": args.model, "level": args.level, "trials": len(starts), "steps": args.steps,
              "seed": args.seed, "commit": git_commit(), "machine": platform.platform(),
              "torch_threads": torch.get_num_threads(),
              "reference": summary(np.concatenate([r["q"] for r in singles]),
                                   np.concatenate([r["steps"] for r in singles]), t_ref)}
    for name, (res, seconds) in runs.items():
        report[name] = {**summary(res["q"], res["steps"], seconds), "speedup_vs_reference": t_ref / seconds}
    print(json.dumps(report, indent=2))
    atomic_text(args.out, json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
