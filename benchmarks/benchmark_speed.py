"""Speed of the benchmark's perception against a plain reference loop, measured in one run.

    python benchmarks/benchmark_speed.py [--model decoder] [--trials 4] [--level 1] [--out ...]

Reference: one trial at a time, every one of the paper's 5000 steps, the paper's gradient
update (as the released code ran it). Then the same trials in one batch: the gradient update
with per-trial early exit, and the Laplace-Newton update (the benchmark's default) with and
without early exit. Prints times, ratios against the reference and final MAEs (so the effect
of early exit on the MAE is read off against the run of every step); saves JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from pixelai import load_forward_model, perceive
from pixelai.atomic_io import atomic_text
from pixelai.benchmark.params import benchmark_params
from pixelai.benchmark.trials import TrialConfig, build_trial_set
from pixelai.data import git_commit


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="decoder")
    ap.add_argument("--trials", type=int, default=4, help="trials of the subset (default: %(default)s)")
    ap.add_argument("--level", type=int, default=1, choices=[1, 2, 3])
    ap.add_argument("--steps", type=int, default=5000, help="reference steps per trial (default: the paper's 5000)")
    ap.add_argument("--newton-steps", type=int, default=300, help="Newton steps without early exit (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/benchmark_speed.json"))
    args = ap.parse_args(argv)

    ts = build_trial_set(TrialConfig(n_cores=max(2, args.trials), tests_per_core=1, seed=args.seed))
    target, starts = ts.trials(args.level)
    target, starts = target[:args.trials], starts[:args.trials]
    x = torch.as_tensor(ts.core_images[target])
    mu0 = torch.as_tensor(starts, dtype=torch.float32)
    truth = ts.cores[target]
    model = load_forward_model(args.model).eval()

    def mae(mu):
        return float(np.degrees(np.abs(mu.double().numpy() - truth)).mean())

    def timed(fn):
        t0 = time.perf_counter()
        res = fn()
        return res, time.perf_counter() - t0

    grad = benchmark_params(args.model, "perception", args.level, "gradient")
    newton = benchmark_params(args.model, "perception", args.level, "newton")
    ref, t_ref = timed(lambda: torch.cat([perceive(model, x[i:i + 1], mu0[i:i + 1], grad, args.steps).mu
                                          for i in range(len(x))]))
    runs = {
        "gradient_batched_early_exit": timed(lambda: perceive(model, x, mu0, grad, args.steps, early_exit=True)),
        "newton_batched_all_steps": timed(lambda: perceive(model, x, mu0, newton, args.newton_steps, method="newton")),
        "newton_batched_early_exit": timed(lambda: perceive(model, x, mu0, newton, args.newton_steps,
                                                            early_exit=True, method="newton")),
    }
    report = {"model": args.model, "level": args.level, "trials": len(x), "reference_steps": args.steps,
              "reference": {"seconds": t_ref, "mae_deg": mae(ref)}, "commit": git_commit(),
              "machine": platform.platform(), "torch_threads": torch.get_num_threads()}
    for name, (res, seconds) in runs.items():
        report[name] = {"seconds": seconds, "speedup_vs_reference": t_ref / seconds, "mae_deg": mae(res.mu),
                        "median_steps": float(res.steps_run.double().median())}
    report["early_exit_mae_change_deg"] = {
        "gradient": abs(report["gradient_batched_early_exit"]["mae_deg"] - report["reference"]["mae_deg"]),
        "newton": abs(report["newton_batched_early_exit"]["mae_deg"] - report["newton_batched_all_steps"]["mae_deg"]),
    }
    print(json.dumps(report, indent=2))
    atomic_text(args.out, json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
