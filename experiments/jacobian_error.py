"""How well each forward model's dg/dmu matches the world's, at the benchmark's cores.

    python experiments/jacobian_error.py [--models decoder silhouette] [--model-option MODEL:KEY=VALUE]
        [--seed 0] [--cores 50] [--step 1.0] [--blur 2] [--jitter 0.5] [--smooth-views 0.25]
        [--out FILE.json]

For each core of the trial seed's set (poses from the authors' Gaussian, in view) it renders the
world without pixel noise at q +- step e_j and takes the central difference as the world's
Jacobian J_w (P, n), and compares it with the model's J (pixelai.free_energy.jacobian_forward),
both seen through perception's blur B: per joint, the relative error |B (J - J_w)| / |B J_w|
(median and mean over the cores) and the cosine between B J and B J_w. Perception's updates and
the action's commands are made of J, so this is how well a model tells which way each joint moves
the image.

It also prints each model's mean |delta|, the linearised fixed-point shift of perception at the
noise-free views (pixelai.fixed_point_loss.fixed_point_shift), and with --jitter, the mean change
of delta when every core moves --jitter degrees in a random direction (seeded): where that change
is about as large as delta itself, the error perception ends with is not a smooth function of the
pose, and no correction in joint space (a bias table or regression on the estimate) can remove it.
With --smooth-views it replaces each view by the mean of the views at 16 poses drawn uniformly within
+- that many degrees of the core on every joint (seeded): the world without its rasterisation's
pixel steps, which no smooth model can follow (and with the arm's motion over that range smeared,
which at a quarter degree changes little). It prints those steps' mean squared size and the part of
each model's delta they make (delta at the views minus delta at the smoothed views).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai.atomic_io import atomic_text  # noqa: E402
from pixelai.benchmark.cli import parse_model_options  # noqa: E402
from pixelai.constants import IMAGE_SHAPE, JOINT_NAMES  # noqa: E402
from pixelai.fixed_point_loss import fixed_point_shift  # noqa: E402
from pixelai.free_energy import jacobian_forward  # noqa: E402
from pixelai.image_blur import GaussianBlur  # noqa: E402
from pixelai.registry import available_forward_models, load_forward_model  # noqa: E402
from renderers.nao_world import NaoWorld  # noqa: E402  (PyBullet is imported only by a world's client)

_LOWER, _UPPER = NaoWorld.lower, NaoWorld.upper


def world_jacobian(cores: np.ndarray, step: float) -> torch.Tensor:
    """(C, P, n) float64: the world's noise-free views differenced centrally, (x(q + step e_j) -
    x(q - step e_j)) / (2 step) per joint j, step in rad, each side clipped to the joint limits (the
    divisor is the step actually taken)."""
    from fixed_point_shift import clean_views

    cores = np.asarray(cores, dtype=np.float64)
    columns = []
    for j in range(cores.shape[1]):
        up, down = cores.copy(), cores.copy()
        up[:, j] = np.minimum(cores[:, j] + step, _UPPER[j])
        down[:, j] = np.maximum(cores[:, j] - step, _LOWER[j])
        diff = (clean_views(up) - clean_views(down)).reshape(len(cores), -1).astype(np.float64)
        columns.append(diff / (up[:, j] - down[:, j])[:, None])
    return torch.as_tensor(np.stack(columns, axis=2))


def smoothed_views(cores: np.ndarray, radius: float, *, seed: int, samples: int = 16) -> np.ndarray:
    """(C, 1, 56, 80) float64: the mean of the world's noise-free views at `samples` poses drawn
    uniformly within +- radius (rad) of each core on every joint (seeded), clipped to the limits."""
    from fixed_point_shift import clean_views

    rng = np.random.default_rng(seed)
    total = 0.0
    for _ in range(samples):
        moved = np.clip(cores + rng.uniform(-radius, radius, size=cores.shape), _LOWER, _UPPER)
        total = total + clean_views(moved).astype(np.float64)
    return total / samples


def jacobian_error(jac: torch.Tensor, world: torch.Tensor, *, blur: float) -> dict:
    """Per core and joint (C, n): 'relative', |B (jac - world)| / |B world|, and 'cosine' between
    B jac and B world, for jac and world (C, P, n) with P = 56 * 80 pixels and B the Gaussian blur of
    std `blur` pixels (0: none)."""
    if jac.shape != world.shape:
        raise ValueError(f"Expected the model's and the world's Jacobians of one shape; got {tuple(jac.shape)} "
                         f"and {tuple(world.shape)}")
    jac, world = jac.double(), world.double()
    if blur:
        smooth = GaussianBlur(blur)
        jac, world = smooth.jacobian(jac, (1, *IMAGE_SHAPE)), smooth.jacobian(world, (1, *IMAGE_SHAPE))
    norm = world.norm(dim=1)
    if (norm == 0).any():
        raise ValueError("Expected every joint to move the world's view at every core; got a zero column "
                         "(a joint at its limit on both sides, or a pose out of view)")
    return {"relative": ((jac - world).norm(dim=1) / norm).numpy(),
            "cosine": (torch.nn.functional.cosine_similarity(jac, world, dim=1)).numpy()}


def model_shifts(model, cores: np.ndarray, views: np.ndarray, blur: float) -> tuple[np.ndarray, torch.Tensor]:
    """(delta (C, n) in degrees at the views, J (C, P, n) float64) of a model at the cores."""
    g, jac = jacobian_forward(model, torch.as_tensor(cores, dtype=torch.float32, device=model.device))
    jac = jac.double().cpu()
    residual = torch.as_tensor(views, dtype=torch.float64) - g.double().cpu().reshape(views.shape)
    return np.degrees(fixed_point_shift(jac, residual, blur=blur).numpy()), jac


def _summary(values: np.ndarray) -> dict:
    return {"median": dict(zip(JOINT_NAMES, np.median(values, axis=0).round(4).tolist())),
            "mean": dict(zip(JOINT_NAMES, values.mean(axis=0).round(4).tolist()))}


def _fmt(values) -> str:
    return " / ".join(f"{v:.3f}" for v in values)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["decoder", "silhouette"], help="registered forward models")
    ap.add_argument("--model-option", action="append", default=[], metavar="MODEL:KEY=VALUE",
                    help="a string option for load_forward_model of one model, repeatable (e.g. decoder:width=2)")
    ap.add_argument("--seed", type=int, default=0, help="the benchmark's trial seed whose cores are used")
    ap.add_argument("--cores", type=int, default=50, help="the first N of the seed's cores")
    ap.add_argument("--step", type=float, default=1.0, help="the world's central-difference step (deg)")
    ap.add_argument("--blur", type=float, default=2.0, help="std (pixels) of the blur both Jacobians are seen through")
    ap.add_argument("--jitter", type=float, default=0.0,
                    help="also move every core this far (deg) in a random direction and report the change of delta")
    ap.add_argument("--jitter-seed", type=int, default=0, help="seed of the jitter's directions and of --smooth-views")
    ap.add_argument("--smooth-views", type=float, default=0.0, metavar="DEG",
                    help="also average each view over 16 poses within +- DEG and report the part of delta "
                         "the difference makes")
    ap.add_argument("--out", type=Path, help="write the report as JSON here")
    args = ap.parse_args(argv)
    unknown = sorted(set(args.models) - set(available_forward_models()))
    if unknown:
        raise SystemExit(f"Expected model names from {available_forward_models()}; got {unknown}")
    options = {name: {} for name in args.models}
    for name, key, value in parse_model_options(args.model_option, args.models):
        options[name][key] = value
    if not 1 <= args.cores <= 50:
        raise SystemExit(f"Expected --cores in [1, 50]; got {args.cores}")
    if not 0 < args.step <= 5:
        raise SystemExit(f"Expected --step in (0, 5] deg; got {args.step}")
    if args.jitter < 0 or args.smooth_views < 0:
        raise SystemExit(f"Expected --jitter and --smooth-views >= 0 deg; got {args.jitter}, {args.smooth_views}")

    from tqdm import tqdm

    from fixed_point_shift import clean_views
    from pixelai.benchmark.trials import TrialConfig, build_trial_set

    cores = build_trial_set(TrialConfig(seed=args.seed, tests_per_core=1)).cores[:args.cores].astype(np.float64)
    views = clean_views(cores)
    print(f"{len(cores)} cores of trial seed {args.seed}; the world's Jacobian by central differences of "
          f"{args.step:g} deg; both seen through a {args.blur:g}-px blur ({', '.join(JOINT_NAMES)})")
    world = world_jacobian(cores, np.radians(args.step))
    if args.jitter:
        directions = np.random.default_rng(args.jitter_seed).normal(size=cores.shape)
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        moved = np.clip(cores + np.radians(args.jitter) * directions, _LOWER, _UPPER)
        moved_views = clean_views(moved)
    if args.smooth_views:
        smoothed = smoothed_views(cores, np.radians(args.smooth_views), seed=args.jitter_seed)
        steps_mse = float(((views.astype(np.float64) - smoothed) ** 2).mean())
        print(f"the views' pixel steps at {args.smooth_views:g} deg: mean squared {steps_mse:.3g}")
    report = {"seed": args.seed, "cores": len(cores), "step_deg": args.step, "blur": args.blur,
              "jitter_deg": args.jitter, "jitter_seed": args.jitter_seed, "smooth_views_deg": args.smooth_views,
              "joints": list(JOINT_NAMES), "models": {}}
    if args.smooth_views:
        report["pixel_steps_mse"] = round(steps_mse, 8)
    for name in tqdm(args.models, desc="models", disable=len(args.models) < 2):
        model = load_forward_model(name, **options[name]).eval()
        delta, jac = model_shifts(model, cores, views, args.blur)
        err = jacobian_error(jac, world, blur=args.blur)
        entry = {"options": options[name], "relative_error": _summary(err["relative"]),
                 "cosine": _summary(err["cosine"]),
                 "mean_abs_shift_deg": dict(zip(JOINT_NAMES, np.abs(delta).mean(axis=0).round(4).tolist()))}
        label = name + "".join(f" {k}={v}" for k, v in options[name].items())
        print(f"{label}: relative error of B J, median {_fmt(np.median(err['relative'], axis=0))}, "
              f"mean {_fmt(err['relative'].mean(axis=0))}")
        print(f"  cosine of B J to the world's, median {_fmt(np.median(err['cosine'], axis=0))}")
        print(f"  mean |delta| at the noise-free views {_fmt(np.abs(delta).mean(axis=0))} deg")
        if args.jitter:
            change = np.abs(model_shifts(model, moved, moved_views, args.blur)[0] - delta)
            entry["mean_abs_shift_change_deg"] = dict(zip(JOINT_NAMES, change.mean(axis=0).round(4).tolist()))
            print(f"  mean |change of delta| after a {args.jitter:g}-deg move {_fmt(change.mean(axis=0))} deg")
        if args.smooth_views:
            part = np.abs(delta - model_shifts(model, cores, smoothed, args.blur)[0])
            entry["pixel_steps_shift_deg"] = dict(zip(JOINT_NAMES, part.mean(axis=0).round(4).tolist()))
            print(f"  mean |part of delta the pixel steps make| {_fmt(part.mean(axis=0))} deg")
        report["models"][label] = entry
    if args.out is not None:
        atomic_text(args.out, json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
