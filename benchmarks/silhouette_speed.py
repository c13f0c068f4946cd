"""Speed of the analytic silhouette model: one forward and one backward pass with respect to mu.

    python benchmarks/silhouette_speed.py [--batches 1 500] [--repeats 15] [--block 5] [--threads N]
                                          [--no-decoder] [--out benchmarks/results/silhouette_speed.json]

What is timed is the work of one perception step: image = model(mu), loss = sum((image -
target)^2), torch.autograd.grad(loss, mu), for seeded poses near the authors' Gaussian mean,
on the CPU with torch's thread count (or --threads), and on CUDA when present. Unless
--no-decoder, the convolutional decoder of the same architecture as the shipped one
(pixelai.ConvDecoder, its weights do not change the cost) is timed in the same run.

An inference loop calls one model step after step, so each model runs in blocks of --block
consecutive steps, the models' blocks taking turns --repeats times (machine drift hits both
alike) after two warm-up steps each. The figures per model: the median and minimum of the steps
after the first of each block (`median_ms`, `min_ms`), and the median of the first steps, which
follow the other model's block and pay for its cache traffic (`first_median_ms`). The machine's
load average is recorded: other processes on a small machine slow every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai.atomic_io import atomic_text  # noqa: E402
from pixelai.constants import JOINT_LIMITS, JOINT_NAMES, NAO_GAUSSIAN_MEAN  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def step_time(model, mu: torch.Tensor, target: torch.Tensor) -> float:
    """Seconds for one forward pass and the gradient of the squared image error w.r.t. mu."""
    device = mu.device
    _sync(device)
    start = time.perf_counter()
    x = mu.detach().requires_grad_(True)
    loss = ((model(x) - target) ** 2).sum()
    torch.autograd.grad(loss, x)
    _sync(device)
    return time.perf_counter() - start


def models(device: torch.device, with_decoder: bool) -> dict:
    from renderers.silhouette_model import SilhouetteModel

    out = {"silhouette": SilhouetteModel().to(device).eval()}
    if with_decoder:
        from pixelai.conv_decoder import ConvDecoder

        lo = [JOINT_LIMITS[n][0] for n in JOINT_NAMES]
        hi = [JOINT_LIMITS[n][1] for n in JOINT_NAMES]
        out["decoder"] = ConvDecoder(lo, hi).to(device).eval()
    return out


def run(device: torch.device, batches, repeats: int, block: int, with_decoder: bool) -> dict:
    g = torch.Generator().manual_seed(0)
    result = {}
    nets = models(device, with_decoder)
    for b in batches:
        mu = (torch.tensor(NAO_GAUSSIAN_MEAN) + 0.15 * torch.randn(b, 4, generator=g)).to(device)
        target = torch.rand(b, 1, 56, 80, generator=g).to(device)
        times = {name: [] for name in nets}
        first = {name: [] for name in nets}
        for name, net in nets.items():
            for _ in range(2):
                step_time(net, mu, target)
        for _ in range(repeats):
            for name, net in nets.items():
                first[name].append(step_time(net, mu, target))
                times[name].extend(step_time(net, mu, target) for _ in range(block - 1))
        result[str(b)] = {name: {"median_ms": 1e3 * statistics.median(t), "min_ms": 1e3 * min(t),
                                 "first_median_ms": 1e3 * statistics.median(first[name])}
                          for name, t in times.items()}
        line = "  ".join(f"{name} {v['median_ms']:8.2f} ms (min {v['min_ms']:.2f}, first of a block "
                         f"{v['first_median_ms']:.2f})" for name, v in result[str(b)].items())
        if with_decoder:
            ratio = result[str(b)]["decoder"]["median_ms"] / result[str(b)]["silhouette"]["median_ms"]
            result[str(b)]["decoder_over_silhouette"] = ratio
            line += f"  decoder / silhouette {ratio:.1f}x"
        print(f"{device.type:>4} batch {b:4d}: {line}")
    return result


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 500], help="batch sizes")
    ap.add_argument("--repeats", type=int, default=15, help="blocks per model (median reported)")
    ap.add_argument("--block", type=int, default=5, help="consecutive steps per block (>= 2)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--no-decoder", action="store_true", help="skip the decoder comparison")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/silhouette_speed.json"))
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.block < 2 or min(args.batches) < 1:
        ap.error(f"Expected --repeats >= 1, --block >= 2 and batches >= 1; got {args.repeats}, {args.block}, "
                 f"{args.batches}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    report = {"machine": platform.platform(), "cpu_count": os.cpu_count(), "torch": torch.__version__,
              "threads": torch.get_num_threads(), "repeats": args.repeats, "block": args.block,
              "load_average_before": os.getloadavg(), "devices": {}}
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads, load average "
          f"{report['load_average_before'][0]:.2f}")
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    for device in devices:
        report["devices"][device.type] = run(device, args.batches, args.repeats, args.block, not args.no_decoder)
        if device.type == "cuda":
            report["cuda_device"] = torch.cuda.get_device_name(device)
    report["load_average_after"] = os.getloadavg()
    atomic_text(args.out, json.dumps(report, indent=2))
    print(f"load average after {report['load_average_after'][0]:.2f}; wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
