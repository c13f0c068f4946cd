"""Speed of the Newton updates' Jacobian dg/dmu: a model's own `jacobian` against torch's forward AD.

    python benchmarks/jacobian_speed.py [--checkpoint pixelai/checkpoints/decoder_sim.pt]
        [--batches 1 50] [--repeats 5] [--threads 1] [--out benchmarks/results/jacobian_speed.json]

For the convolutional decoder, times `ConvDecoder.jacobian(mu)` (the tangents carried through
the layers by hand) and the forward-mode AD pass that `pixelai.free_energy.jacobian_forward`
takes for a model without one (`use_own=False`), interleaved, on seeded poses near the
authors' Gaussian mean; prints the median of each, their ratio, the largest difference
between the two Jacobians (float32) and how many entries differ by more than 1e-3, and saves
JSON. The own pass computes the activations with channels-last convolutions, so where a ReLU's
input lies within float32 rounding of its kink the two passes may take different one-sided
derivatives there: a few entries of one trial then differ by O(1), which float64 (where both
agree to 1e-12, tests/test_conv_decoder.py) does not show.
"""

from __future__ import annotations

import argparse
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
from pixelai.conv_decoder import SHIPPED_CHECKPOINT, ConvDecoder  # noqa: E402
from pixelai.free_energy import jacobian_forward  # noqa: E402


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=SHIPPED_CHECKPOINT, help="decoder checkpoint (default: shipped)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 50], help="batch sizes (default: 1 50)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each, after one warm-up (default: 5)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/jacobian_speed.json"))
    args = ap.parse_args(argv)
    if min(args.batches) < 1 or args.repeats < 1 or args.threads < 1:
        ap.error(f"Expected batches, repeats and threads >= 1; got {args.batches}, {args.repeats}, {args.threads}")
    torch.set_num_threads(args.threads)
    model = ConvDecoder.from_checkpoint(args.checkpoint).eval()
    gen = torch.Generator().manual_seed(0)
    report = {"checkpoint": str(args.checkpoint), "threads": args.threads, "repeats": args.repeats,
              "machine": platform.platform(), "torch": torch.__version__, "batches": {}}
    for b in args.batches:
        mu = torch.tensor(NAO_GAUSSIAN_MEAN) + 0.1 * torch.randn(b, 4, generator=gen)
        ways = {"own jacobian": lambda: jacobian_forward(model, mu)[1],
                "forward AD": lambda: jacobian_forward(model, mu, use_own=False)[1]}
        times = {name: [] for name in ways}
        results = {name: fn().detach() for name, fn in ways.items()}  # warm-up, and the Jacobians compared
        for _ in range(args.repeats):
            for name, fn in ways.items():
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)
        med = {name: 1e3 * statistics.median(t) for name, t in times.items()}
        gap = (results["own jacobian"] - results["forward AD"]).abs()
        diff, over = float(gap.max()), int((gap > 1e-3).sum())
        report["batches"][str(b)] = {"median_ms": med, "forward_ad_over_own": med["forward AD"] / med["own jacobian"],
                                     "max_abs_difference": diff, "entries_over_1e-3": over, "entries": gap.numel(),
                                     "max_abs_jacobian": float(results["forward AD"].abs().max())}
        print(f"batch {b:4d}: own jacobian {med['own jacobian']:8.1f} ms, forward AD {med['forward AD']:8.1f} ms "
              f"({med['forward AD'] / med['own jacobian']:.2f}x), max difference {diff:.2e} "
              f"({over} of {gap.numel()} entries over 1e-3)")
    atomic_text(args.out, json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
