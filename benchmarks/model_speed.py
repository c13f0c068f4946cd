"""Cost of a Newton step's model work, g(mu) and dg/dmu, for several forward models side by side.

    python benchmarks/model_speed.py [--models decoder decoder:width=2 silhouette shaded]
        [--batches 1 10 50] [--repeats 5] [--threads 1] [--out benchmarks/results/model_speed.json]

Each model is named as `load_forward_model` takes it, with string options after a colon
(`decoder:width=2`, `decoder:path=runs/mine/best.pt`, several joined by commas). What is timed is
`pixelai.free_energy.jacobian_forward(model, mu)`, the prediction and Jacobian that every
Laplace-Newton step of perception and action asks for, on seeded poses near the authors'
Gaussian mean. The models take turns (one call each per round, after a warm-up call each), so
machine drift hits them alike; the figures are the median per call, its share per trial and its
ratio to the first model's, in the same run. Saves JSON.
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
from pixelai.free_energy import jacobian_forward  # noqa: E402
from pixelai.registry import load_forward_model  # noqa: E402


def parse_model(spec: str) -> tuple[str, dict[str, str]]:
    """("decoder", {"width": "2"}) from "decoder:width=2"; options joined by commas."""
    name, _, rest = spec.partition(":")
    options = {}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        if not (eq and key):
            raise SystemExit(f"Expected a model as NAME or NAME:KEY=VALUE[,KEY=VALUE]; got {spec!r}")
        options[key] = value
    return name, options


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["decoder", "decoder:width=2", "silhouette", "shaded"],
                    help="models to time, the first the reference of the ratios (default: %(default)s)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 10, 50], help="trials per call (default: 1 10 50)")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls of each model (default: %(default)s)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1, as a benchmark worker)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/model_speed.json"))
    args = ap.parse_args(argv)
    if min(args.batches) < 1 or args.repeats < 1 or args.threads < 1:
        ap.error(f"Expected batches, repeats and threads >= 1; got {args.batches}, {args.repeats}, {args.threads}")
    torch.set_num_threads(args.threads)
    models = {}
    for spec in args.models:
        name, options = parse_model(spec)
        models[spec] = load_forward_model(name, **options).eval()
    gen = torch.Generator().manual_seed(0)
    report = {"models": args.models, "threads": args.threads, "repeats": args.repeats,
              "machine": platform.platform(), "torch": torch.__version__, "batches": {}}
    first = args.models[0]
    for b in args.batches:
        mu = torch.tensor(NAO_GAUSSIAN_MEAN) + 0.1 * torch.randn(b, 4, generator=gen)
        times = {spec: [] for spec in models}
        for model in models.values():
            jacobian_forward(model, mu)
        for _ in range(args.repeats):
            for spec, model in models.items():
                start = time.perf_counter()
                jacobian_forward(model, mu)
                times[spec].append(time.perf_counter() - start)
        med = {spec: 1e3 * statistics.median(t) for spec, t in times.items()}
        report["batches"][str(b)] = {spec: {"median_ms": med[spec], "ms_per_trial": med[spec] / b,
                                            "over_first": med[spec] / med[first]} for spec in models}
        print(f"batch {b}:")
        for spec in models:
            print(f"  {spec:24s} {med[spec]:9.1f} ms  ({med[spec] / b:6.2f} ms per trial, "
                  f"{med[spec] / med[first]:5.2f}x {first})")
    atomic_text(args.out, json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
