"""Speed of a decoder's training step: channels-last convolutions (what `pixelai train` uses) against
the default layout.

    python benchmarks/train_speed.py [--widths 1 2] [--batch 200] [--steps 5] [--repeats 5]
        [--threads 2] [--out benchmarks/results/train_speed.json]

For each width, starts from the shipped checkpoint of that width in training mode (so the ReLUs'
patterns are a trained network's) and times `--steps` Adam steps of the MSE on seeded poses near the
authors' Gaussian, their targets the network's own views of other poses, in each memory layout,
the layouts interleaved `--repeats` times after a warm-up; prints the median time per step, the
ratio, and the largest difference between the two layouts' gradients of the same loss from the
same state, relative to the largest gradient (float rounding only), and saves JSON.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai.atomic_io import atomic_text  # noqa: E402
from pixelai.constants import NAO_GAUSSIAN_MEAN  # noqa: E402
from pixelai.conv_decoder import SHIPPED_CHECKPOINTS, ConvDecoder  # noqa: E402
from pixelai.training import TRAIN_MEMORY_FORMAT  # noqa: E402

LAYOUTS = {"channels last": TRAIN_MEMORY_FORMAT, "default": torch.contiguous_format}


def gradients(model: ConvDecoder, mu: torch.Tensor, target: torch.Tensor) -> list[torch.Tensor]:
    model.zero_grad(set_to_none=True)
    torch.nn.functional.mse_loss(model(mu), target).backward()
    return [p.grad.detach().clone() for p in model.parameters()]


def adam_steps(model: ConvDecoder, opt: torch.optim.Optimizer, mu: torch.Tensor, target: torch.Tensor,
               steps: int) -> None:
    for _ in range(steps):
        loss = torch.nn.functional.mse_loss(model(mu), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--widths", type=int, nargs="+", default=[1, 2], choices=sorted(SHIPPED_CHECKPOINTS),
                    help="decoder widths, each from its shipped checkpoint (default: 1 2)")
    ap.add_argument("--batch", type=int, default=200, help="mini-batch size (default: the paper's 200)")
    ap.add_argument("--steps", type=int, default=5, help="optimiser steps per timed run (default: 5)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each layout, after one warm-up (default: 5)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (default: 2)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/train_speed.json"))
    args = ap.parse_args(argv)
    if min(args.batch, args.steps, args.repeats, args.threads) < 1:
        ap.error(f"Expected batch, steps, repeats and threads >= 1; got {args.batch}, {args.steps}, "
                 f"{args.repeats}, {args.threads}")
    torch.set_num_threads(args.threads)
    report = {"batch": args.batch, "steps": args.steps, "repeats": args.repeats, "threads": args.threads,
              "machine": platform.platform(), "torch": torch.__version__, "widths": {}}
    for width in args.widths:
        gen = torch.Generator().manual_seed(width)
        base = ConvDecoder.from_checkpoint(SHIPPED_CHECKPOINTS[width]).train()
        mu, other = (torch.tensor(NAO_GAUSSIAN_MEAN) + 0.2 * torch.randn(args.batch, 4, generator=gen) for _ in range(2))
        with torch.no_grad():
            target = base.eval()(other)
        base.conv_layers[8].p = 0.0  # no dropout: the two layouts then take the same steps
        runs = {}
        for name, layout in LAYOUTS.items():
            model = copy.deepcopy(base).train().to(memory_format=layout)
            runs[name] = (model, torch.optim.Adam(model.parameters(), lr=1e-5))
        grads = {name: gradients(model, mu, target) for name, (model, _) in runs.items()}
        scale = max(float(g.abs().max()) for g in grads["default"])
        gap = max(float((a - b).abs().max()) for a, b in zip(grads["channels last"], grads["default"])) / scale
        for model, opt in runs.values():  # warm-up
            adam_steps(model, opt, mu, target, args.steps)
        times = {name: [] for name in runs}
        for _ in range(args.repeats):
            for name, (model, opt) in runs.items():
                start = time.perf_counter()
                adam_steps(model, opt, mu, target, args.steps)
                times[name].append((time.perf_counter() - start) / args.steps)
        med = {name: 1e3 * statistics.median(t) for name, t in times.items()}
        ratio = med["default"] / med["channels last"]
        report["widths"][str(width)] = {"median_ms_per_step": med, "default_over_channels_last": ratio,
                                        "max_gradient_difference_relative": gap}
        print(f"width {width}: channels last {med['channels last']:7.1f} ms/step, default {med['default']:7.1f} "
              f"ms/step ({ratio:.2f}x); gradients differ by at most {gap:.1e} of the largest")
    atomic_text(args.out, json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
