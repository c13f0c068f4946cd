"""Speed of the benchmark's perception against a plain reference loop, measured in one run.

    python benchmarks/benchmark_speed.py [--model decoder] [--trials 4] [--level 1] [--out ...]

Reference: one trial at a time, every one of the paper's 5000 steps, the paper's gradient
update (as the released code ran it). Project: the same trials in one batch, the Laplace-Newton
update with per-trial early exit (the benchmark's default). Prints both times, the ratio and
the final MAE of each; saves JSON.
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
from pixelai.benchmark.params import benchmark_params
from pixelai.benchmark.trials import TrialConfig, build_trial_set
from pixelai.data import git_commit


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="decoder")
    ap.add_argument("--trials", type=int, default=4, help="trials of the subset (default: %(default)s)")
    ap.add_argument("--level", type=int, default=1, choices=[1, 2, 3])
    ap.add_argument("--steps", type=int, default=5000, help="reference steps per trial (default: the paper's 5000)")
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

    grad_params = benchmark_params(args.model, "perception", args.level, "gradient")
    t0 = time.perf_counter()
    ref_mu = [perceive(model, x[i:i + 1], mu0[i:i + 1], grad_params, args.steps).mu for i in range(len(x))]
    t_ref = time.perf_counter() - t0
    t0 = time.perf_counter()
    ours = perceive(model, x, mu0, benchmark_params(args.model, "perception", args.level, "newton"), args.steps,
                    early_exit=True, method="newton")
    t_ours = time.perf_counter() - t0

    def mae(mu):
        return float(np.degrees(np.abs(mu.double().numpy() - truth)).mean())

    report = {"model": args.model, "level": args.level, "trials": len(x), "reference_steps": args.steps,
              "reference_seconds": t_ref, "project_seconds": t_ours, "ratio": t_ref / t_ours,
              "reference_mae_deg": mae(torch.cat(ref_mu)), "project_mae_deg": mae(ours.mu),
              "project_median_steps": float(ours.steps_run.double().median()), "commit": git_commit(),
              "machine": platform.platform(), "torch_threads": torch.get_num_threads()}
    print(json.dumps(report, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
