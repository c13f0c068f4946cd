"""Speed of the free-energy engine: steps per second, and its overhead over the bare model.

For a forward model given by name (pixelai.load_forward_model), at each batch size and on the
CPU (and CUDA when present), times
  perception: `perceive` (no history, no early exit) against the bare model work of a step,
      one forward pass and one backward pass (autograd.grad of the summed weighted error);
  action: `ActiveInferenceAgent.step` with a goal image against its bare model work, one
      forward pass and two vector-Jacobian products (perception and attractor terms).
overhead = engine time / bare time - 1 (the issue's target: under 10 % at batch 500). Each
figure is the fastest of --repeats runs of --steps steps, bare and engine interleaved (the
minimum rejects interference from other processes best).

    python benchmarks/engine_speed.py --model decoder --out benchmarks/results/engine_speed.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from pixelai import ActiveInferenceAgent, InferenceParams, load_forward_model, perceive
from pixelai.atomic_io import atomic_text
from pixelai.constants import JOINT_NAMES, NAO_GAUSSIAN_MEAN
from pixelai.perception import joint_bounds


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device: torch.device) -> float:
    _sync(device)
    start = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - start


def trial_batch(model, batch: int, device: torch.device, seed: int = 0):
    """Beliefs (batch, n) near the NAO's mean pose and images of poses 5 deg away (batch, 1, H, W)."""
    gen = torch.Generator().manual_seed(seed)
    n = len(model.joint_names)
    mean = torch.tensor([NAO_GAUSSIAN_MEAN[JOINT_NAMES.index(j)] if j in JOINT_NAMES else 0.0
                         for j in model.joint_names], dtype=torch.float32)
    lower, upper = joint_bounds(model, mean)
    q = torch.minimum(torch.maximum(mean + 0.2 * torch.randn(batch, n, generator=gen), lower), upper)
    mu0 = torch.minimum(torch.maximum(q + torch.deg2rad(torch.tensor(5.0)), lower), upper)
    with torch.no_grad():
        images = model(q.to(device)).clamp(0, 1)
    return mu0.to(device), images


def measure(model, *, batch: int, steps: int, repeats: int, device: torch.device) -> dict:
    """Steps per second of the engine and of the bare model work, for perception and action."""
    model = model.to(device).eval()
    mu0, images = trial_batch(model, batch, device)
    p_params, a_params = InferenceParams.tuned("perception", 1), InferenceParams.tuned("action", 1)

    def bare(n_vjp: int, sigma_v: float):
        def run():
            for _ in range(steps):
                leaf = mu0.detach().requires_grad_(True)
                g = model(leaf)
                weight = (images - g.detach()) / sigma_v
                for i in range(n_vjp):
                    torch.autograd.grad((g * weight).sum(), leaf, retain_graph=i < n_vjp - 1)
        return run

    def perception():
        perceive(model, images, mu0, p_params, steps)

    agent = ActiveInferenceAgent(model, a_params)

    def action():
        agent.reset(mu0, goal=images)
        for _ in range(steps):
            agent.step(images)

    cases = {"perception": (perception, bare(1, p_params.sigma_v)), "action": (action, bare(2, a_params.sigma_v))}
    out = {}
    for name, (engine, base) in cases.items():
        engine(), base()  # warm-up
        engine_t, bare_t = [], []
        for _ in range(repeats):
            bare_t.append(_timed(base, device))
            engine_t.append(_timed(engine, device))
        e, b = min(engine_t), min(bare_t)
        out[name] = {"engine_steps_per_s": steps / e, "bare_steps_per_s": steps / b, "overhead": e / b - 1}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="decoder", help="a name of pixelai.available_forward_models()")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="keyword option for load_forward_model (string value); repeatable")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 500])
    ap.add_argument("--steps", type=int, default=5, help="steps per timed run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--devices", nargs="+", default=None, help="default: cpu, and cuda when available")
    ap.add_argument("--out", type=Path, required=True, help="JSON file to write")
    args = ap.parse_args(argv)
    options = dict(o.split("=", 1) for o in args.option)
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])

    results = {"model": args.model, "options": options, "steps": args.steps, "repeats": args.repeats,
               "torch": torch.__version__, "threads": torch.get_num_threads(), "machine": platform.platform(),
               "runs": []}
    for dev in devices:
        device = torch.device(dev)
        name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
        for batch in args.batches:
            model = load_forward_model(args.model, **options)
            row = {"device": dev, "device_name": name, "batch": batch,
                   **measure(model, batch=batch, steps=args.steps, repeats=args.repeats, device=device)}
            results["runs"].append(row)
            for task in ("perception", "action"):
                r = row[task]
                print(f"{dev:5s} batch {batch:4d} {task:10s}: engine {r['engine_steps_per_s']:9.2f} steps/s, "
                      f"bare model {r['bare_steps_per_s']:9.2f} steps/s, overhead {100 * r['overhead']:+.1f} %")
    atomic_text(args.out, json.dumps(results, indent=2))
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
