"""Why perception ends far off: the model's own minimum, or a search that stopped short of it?

    python experiments/gross_errors.py --results results/RUN [--model decoder] [--model-option KEY=VALUE]
        [--levels 1 2] [--threshold 5] [--datasets data/a.npz data/b.npz ...] [--radius 0.1] [--world]
        [--out FILE.json]

For each perception trial of a benchmark run with a joint more than --threshold deg from the
truth (a gross error), it evaluates the model's perception objective, the squared error
|B (x - g(mu))|^2 that perception lowers (B the run's perception blur for the model, x the
core's observation from the run's trials.npz; the Cauchy objective where the run set the model a
perception_robust_scale), at the trial's final belief and at the true pose:
- F(truth) > F(end): the model's minimum is off (a better search would not help; the model must
  improve where the view is);
- F(truth) <= F(end): perception stopped at a worse point than the truth, a search failure.
A fused model is evaluated through its likelihood with its fixed precisions; an ensemble with a
variance weight (pixelai.EnsembleModel) weighs each pixel by its precision 1 / (1 + lambda B V) at
the belief scored, as perception does.

The truth itself is not the model's minimum. With --settle K the trials are judged against the
minimum nearest the truth instead, where K Levenberg-Marquardt steps from the truth settle
(pixelai.fixed_point_loss.settle, by the same weighted objective): a trial within --near deg of it
(every joint) ended there ('at the minimum': the error is that minimum's bias); one elsewhere
with F(end) < F(settled) at another, lower minimum of the model ('model minimum'); one elsewhere
with F(end) >= F(settled) in a worse basin ('search failure'). It also reports each level's MAE
had every search failure ended at the settled minimum: what a better search could win. Use
--threshold 1 to judge every trial with a joint more than a degree off.

Per core with gross errors it lists the trials of each kind and, with --datasets (training sets
of `pixelai make-dataset`), how many training poses lie within --radius rad of the core in every
joint, beside the median count over all the run's cores: how densely the model was trained there.
With --world it also renders the simulated NAO's own view at each final belief (no pixel noise)
and at the truth, and scores them by the same objective: where the world's view at the end
scores well above its view at the truth (the camera noise alone), the camera tells the two poses
apart, and the wrong minimum is the model's rendering, not an ambiguity of the view (which no
forward model could resolve). It also draws, per level, gross_errors_L<level>.png beside the JSON:
for each such core its observation, the model's image at the truth and at one gross trial's end,
and the world's view there.
Prints a table and writes the figures as JSON (default: beside trials.csv).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai import load_forward_model  # noqa: E402
from pixelai.atomic_io import atomic_path, atomic_text  # noqa: E402
from pixelai.constants import JOINT_NAMES  # noqa: E402
from pixelai.benchmark.trials import TrialSet  # noqa: E402
from pixelai.fixed_point_loss import settle  # noqa: E402
from pixelai.free_energy import jacobian_forward  # noqa: E402
from pixelai.image_blur import GaussianBlur  # noqa: E402
from pixelai.multi_start import visual_error  # noqa: E402
from pixelai.perception import sensory_form  # noqa: E402
from pixelai.robust_likelihood import cauchy_cost  # noqa: E402
from perception_error_breakdown import load_trials  # noqa: E402


def perception_objective(model, images: torch.Tensor, mu: torch.Tensor, blur: float,
                         robust_scale: float | None = None) -> torch.Tensor:
    """|B (x - g(mu))|^2 (N,) for images (N, 1, H, W) in [0, 1] and mu (N, n) rad; B a Gaussian
    blur of std `blur` pixels (0: none). A model with a likelihood is compared through it; one with
    a `variance_weight` lambda (EnsembleModel's) weighs each pixel of B (x - g) by 1 / (1 + lambda B V)
    at mu. With robust_scale c, the Cauchy objective that perception then lowers, summed over the
    pixels (2 sum (c^2 / 2) log(1 + e^2 / c^2), the squared error for small e). It is
    multi_start.visual_error, the same objective as a mean per pixel, summed instead."""
    _, observe = sensory_form(model)
    pixels = (images if observe is None else observe(images))[0].numel()
    with torch.no_grad():
        mean = visual_error(model, images, mu, error_blur=blur, robust_scale=robust_scale)
    return mean * pixels * (1 if robust_scale is None else 2)


def _objective(e: torch.Tensor, blur: float, robust_scale: float | None) -> torch.Tensor:
    """(N,) perception_objective's score of an error e (N, C, H, W): through the blur, squared or
    Cauchy, summed."""
    if blur > 0:
        e = GaussianBlur(blur)(e)
    if robust_scale is not None:
        return 2 * cauchy_cost(e, robust_scale) * e[0].numel()
    return (e.flatten(1) ** 2).sum(dim=1)


def world_views(mu: np.ndarray) -> np.ndarray:
    """(N, 1, 56, 80) float32: the simulated NAO's noise-free view at each mu (N, n) rad, clipped to
    the joint limits."""
    from pixelai.constants import JOINT_LIMITS
    from renderers.nao_world import NaoWorld

    lower, upper = np.array([JOINT_LIMITS[name] for name in JOINT_NAMES], dtype=np.float64).T
    with NaoWorld(noise_std=0.0) as world:
        return np.array([world.reset(np.clip(q, lower, upper)) for q in np.asarray(mu, dtype=np.float64)],
                        dtype=np.float32)


def world_objective(model, images: torch.Tensor, views: np.ndarray, blur: float,
                    robust_scale: float | None = None) -> np.ndarray:
    """(N,) perception_objective's score with the world's views (N, 1, H, W), world_views, in the
    model's place: each view against the observation images (N, 1, H, W), both mapped into the
    model's sensory form (a fused model's channels)."""
    _, observe = sensory_form(model)
    views = torch.as_tensor(views, dtype=images.dtype).reshape(images.shape)
    with torch.no_grad():
        x, v = (images, views) if observe is None else (observe(images), observe(views))
        return _objective(x - v, blur, robust_scale).numpy()


def plot_cores(path: Path, rows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> None:
    """A PNG, one row per core: (label, observation, the model at the truth, the model at the end,
    the world at the end), each (H, W) in [0, 1], and the observation's misfit at the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = ("observation", "model at the truth", "model at the end", "world at the end",
              "observation - model at the truth")
    fig, axes = plt.subplots(len(rows), 5, figsize=(12.5, 1.9 * len(rows)), squeeze=False)
    for r, (label, *images) in enumerate(rows):
        for k, image in enumerate([*images, images[0] - images[1]]):
            ax = axes[r, k]
            ax.imshow(image, cmap="gray" if k < 4 else "bwr", vmin=0 if k < 4 else -1, vmax=1)
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[k], fontsize=9)
        axes[r, 0].set_ylabel(label, fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=70)
    plt.close(fig)
    from PIL import Image

    buffer.seek(0)
    with atomic_path(path, suffix=".tmp.png") as tmp:  # 64 colours: a small file for the docs
        Image.open(buffer).convert("RGB").quantize(64).save(tmp, optimize=True)


def classify(f_end: np.ndarray, f_truth: np.ndarray, at_minimum: np.ndarray | None = None) -> np.ndarray:
    """'model minimum' where the truth (or the settled minimum) scores worse than the final belief,
    else 'search failure'; 'at the minimum' where at_minimum (a bool per trial) is set."""
    kind = np.where(f_truth > f_end, "model minimum", "search failure")
    return kind if at_minimum is None else np.where(at_minimum, "at the minimum", kind)


def settled_minimum(model, images: torch.Tensor, truth: torch.Tensor, blur: float, steps: int) -> torch.Tensor:
    """(N, n) rad: where `steps` Levenberg-Marquardt steps from the truth (N, n) rad settle on the
    views images (N, 1, H, W) (fixed_point_loss.settle; the model's Jacobian in its own dtype, the
    solves in float64), weighed as perception weighs it for an ensemble with a variance weight."""
    variance_weight = getattr(model, "variance_weight", None)
    dtype = truth.dtype

    def jacobian(mu):
        out = model.jacobian_with_variance(mu.to(dtype)) if variance_weight is not None \
            else jacobian_forward(model, mu.to(dtype))
        return tuple(t.double() for t in out)

    settled = settle(jacobian, truth.double(), images.double(), steps=steps, blur=blur, variance_weight=variance_weight)[0]
    return settled.to(dtype)


def poses_near(cores: np.ndarray, poses: np.ndarray, radius: float) -> np.ndarray:
    """(C,) the number of poses (P, n) within `radius` rad of each core (C, n) in every joint."""
    return np.array([int((np.abs(poses - c).max(axis=1) < radius).sum()) for c in cores])


def _gross_trials(path: Path, model: str, level: int, threshold: float):
    core, mu, truth = load_trials(path, model, level)
    if not len(core):
        return None
    err = np.degrees(np.abs(mu - truth))
    gross = np.isfinite(err).all(axis=1) & (err > threshold).any(axis=1)
    return len(core), core[gross], mu[gross], truth[gross], err[gross], np.nanmean(err, axis=0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--results", type=Path, required=True, help="a benchmark results directory (trials.csv, trials.npz)")
    ap.add_argument("--model", default="decoder", help="the model's registry name in the results (default: decoder)")
    ap.add_argument("--model-option", action="append", default=None, metavar="KEY=VALUE",
                    help="load_forward_model options (default: the run's own for the model)")
    ap.add_argument("--levels", nargs="+", type=int, default=[1, 2], choices=[1, 2, 3])
    ap.add_argument("--threshold", type=float, default=5.0, help="deg: a gross error (default: %(default)s)")
    ap.add_argument("--datasets", nargs="+", type=Path, default=[], help="training sets to count poses near the cores")
    ap.add_argument("--radius", type=float, default=0.1, help="rad, per joint, for --datasets (default: %(default)s)")
    ap.add_argument("--world", action="store_true",
                    help="also score the simulated NAO's own view at each final belief (module docstring)")
    ap.add_argument("--settle", type=int, default=0, metavar="K",
                    help="judge against the minimum K Levenberg-Marquardt steps from the truth settle at "
                         "(module docstring; 20 reach it on the shipped decoders; default 0: the truth)")
    ap.add_argument("--near", type=float, default=0.5,
                    help="deg: with --settle, a trial this near the settled minimum in every joint ended there "
                         "(default: %(default)s)")
    ap.add_argument("--out", type=Path, default=None, help="JSON output (default: RESULTS/gross_errors.json)")
    args = ap.parse_args(argv)
    for name in ("trials.csv", "trials.npz", "config.json"):
        if not (args.results / name).is_file():
            ap.error(f"Expected a benchmark results directory with {name} at {args.results}; got none")
    if args.threshold <= 0 or args.radius <= 0 or args.settle < 0 or not args.near > 0:
        ap.error(f"Expected --threshold > 0, --radius > 0, --settle >= 0 and --near > 0; got {args.threshold}, "
                 f"{args.radius}, {args.settle}, {args.near}")

    config = json.loads((args.results / "config.json").read_text())["config"]
    if args.model_option is None:
        options = {k: v for m, k, v in config.get("model_options", []) if m == args.model}
    else:
        options = dict(text.split("=", 1) for text in args.model_option if "=" in text)
        if len(options) != len(args.model_option):
            ap.error(f"Expected --model-option KEY=VALUE; got {args.model_option}")
    blur = dict(config.get("perception_blur", [])).get(args.model, 0.0)
    robust = dict(config.get("perception_robust_scale", [])).get(args.model)
    if args.settle and robust is not None:
        ap.error(f"Expected --settle on a run without a perception_robust_scale for {args.model} (settle lowers "
                 f"the squared error); got {robust}")
    model = load_forward_model(args.model, **options).eval()
    trials = TrialSet.load(args.results / "trials.npz")
    near = None
    if args.datasets:
        poses = []
        for path in args.datasets:
            with np.load(path, allow_pickle=False) as f:
                if "angles" not in f.files:
                    ap.error(f"Expected a dataset of `pixelai make-dataset` (with 'angles') at {path}; got {f.files}")
                poses.append(f["angles"])
        near = poses_near(trials.cores, np.concatenate(poses), args.radius)

    report = {"results": str(args.results), "model": args.model, "options": options, "blur": blur,
              "robust_scale": robust,
              "threshold_deg": args.threshold, "settle_steps": args.settle,
              "near_deg": args.near if args.settle else None, "levels": {}}
    if near is not None:
        report.update(datasets=[str(p) for p in args.datasets], radius=args.radius,
                      median_poses_near_a_core=float(np.median(near)))
    for level in args.levels:
        got = _gross_trials(args.results / "trials.csv", args.model, level, args.threshold)
        if got is None:
            print(f"level {level}: no perception trials of {args.model} in {args.results}")
            continue
        n, core, mu, truth, err, mae = got
        images = torch.as_tensor(trials.core_images[core])
        dtype = images.dtype
        f_end = perception_objective(model, images, torch.as_tensor(mu, dtype=dtype), blur, robust).numpy()
        at_minimum = settled = None
        if args.settle:  # f_truth: the objective at the reference, the truth or the minimum settled from it
            settled = settled_minimum(model, images, torch.as_tensor(truth, dtype=dtype), blur, args.settle)
            f_truth = perception_objective(model, images, settled, blur).numpy()
            settled = settled.double().numpy()
            at_minimum = np.degrees(np.abs(mu - settled)).max(axis=1, initial=0.0) <= args.near
        else:
            f_truth = perception_objective(model, images, torch.as_tensor(truth, dtype=dtype), blur, robust).numpy()
        kind = classify(f_end, f_truth, at_minimum)
        f_world = f_world_truth = None
        if args.world:
            views_end = world_views(mu)
            f_world = world_objective(model, images, views_end, blur, robust)
            f_world_truth = world_objective(model, images, world_views(truth), blur, robust)
        per_core = {}
        for c in np.unique(core):
            sel = core == c
            entry = {"trials": int(sel.sum()), "model_minimum": int((kind[sel] == "model minimum").sum()),
                     "search_failure": int((kind[sel] == "search failure").sum()),
                     "mean_error_deg": np.round(err[sel].mean(axis=0), 3).tolist(),
                     "objective_end": float(np.median(f_end[sel])),
                     "objective_" + ("settled" if settled is not None else "truth"): float(f_truth[sel][0])}
            if settled is not None:
                entry["settled_error_deg"] = np.round(np.degrees(settled[sel][0] - truth[sel][0]), 3).tolist()
            if near is not None:
                entry["poses_near"] = int(near[c])
            if f_world is not None:
                entry["objective_world_end"] = float(np.median(f_world[sel]))
                entry["objective_world_truth"] = float(f_world_truth[sel][0])
            per_core[int(c)] = entry
        if args.world and len(core):
            first = [int(np.flatnonzero(core == c)[0]) for c in per_core]
            with torch.no_grad():
                at_truth = model(torch.as_tensor(truth[first], dtype=dtype)).numpy()
                at_end = model(torch.as_tensor(mu[first], dtype=dtype)).numpy()
            rows = [(f"core {c}, {e['trials']} trial{'s' * (e['trials'] != 1)}", images[i, 0].numpy(), at_truth[k, 0],
                     at_end[k, 0], views_end[i, 0]) for k, (i, (c, e)) in enumerate(zip(first, per_core.items()))]
            plot = (args.out or args.results / "gross_errors.json").with_name(f"gross_errors_L{level}.png")
            plot_cores(plot, rows)
            print(f"wrote {plot}")
        failures = int((kind == "search failure").sum())
        entry = {"trials": n, "gross": int(len(core)), "model_minimum": int((kind == "model minimum").sum()),
                 "search_failure": failures, "cores": per_core}
        if settled is not None:
            fixed = np.where((kind == "search failure")[:, None], np.degrees(np.abs(settled - truth)), err)
            entry.update(at_the_minimum=int(at_minimum.sum()), mae_deg=np.round(mae, 3).tolist(),
                         mae_search_found_deg=np.round(mae + (fixed - err).sum(axis=0) / n, 3).tolist())
        report["levels"][level] = entry
        print(f"level {level}: {len(core)} of {n} trials with a joint > {args.threshold} deg off; "
              + (f"{entry['at_the_minimum']} at the minimum settled from the truth, " if settled is not None else "")
              + f"{entry['model_minimum']} at another minimum of the model lower than "
              + ("that, " if settled is not None else "the truth, ")
              + f"{failures} search failure{'s' * (failures != 1)}")
        if settled is not None:
            print(f"  MAE {' / '.join(f'{v:.3f}' for v in entry['mae_deg'])} deg; had the search failures ended at "
                  f"the settled minimum {' / '.join(f'{v:.3f}' for v in entry['mae_search_found_deg'])}")
        for c, e in per_core.items():
            dens = "" if near is None else f", {e['poses_near']} training poses near (median {np.median(near):.0f})"
            if f_world is not None:
                dens += f", world at the end {e['objective_world_end']:.3f} vs truth {e['objective_world_truth']:.3f}"
            ref = "settled" if settled is not None else "truth"
            kinds = f"{e['model_minimum']} at another minimum, {e['search_failure']} search failures" \
                if settled is not None else f"{e['model_minimum']} at the model's minimum"
            print(f"  core {c:3d}: {e['trials']} trial{'s' * (e['trials'] != 1)} ({kinds}), mean error "
                  f"{' / '.join(f'{v:.1f}' for v in e['mean_error_deg'])} deg, objective at the end "
                  f"{e['objective_end']:.3f} vs {ref} {e['objective_' + ref]:.3f}{dens}"
                  + (f", the settled minimum off by {' / '.join(f'{v:.1f}' for v in e['settled_error_deg'])} deg"
                     if settled is not None else ""))
    out = args.out or args.results / "gross_errors.json"
    atomic_text(out, json.dumps(report, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
