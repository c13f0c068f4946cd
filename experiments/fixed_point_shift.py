"""Where a decoder's perception would settle at the benchmark's cores, without running it.

    python experiments/fixed_point_shift.py CHECKPOINT [CHECKPOINT ...] --trials results/RUN
        [--results results/RUN] [--level 1] [--blur 2] [--steps K] [--worst K] [--noise-split]
        [--out FILE.json]
    python experiments/fixed_point_shift.py CHECKPOINT [CHECKPOINT ...] --seeds 0 1 2 ... [--steps K]
        [--noise-split] [--out FILE.json]

For each core of the run's trials.npz (its true pose q and the world's view x there) it takes the
checkpoint's linearised fixed-point shift delta = (J^T B^2 J)^-1 J^T B^2 (x - g(q))
(pixelai.fixed_point_loss, B the benchmark's 2-px perception blur) and prints the mean |delta|
per joint over the cores: what the per-joint MAE of perception would be if every test of a core
ended at its linearised fixed point. With --steps K it takes instead the minimum itself, where K
Levenberg-Marquardt steps from the truth settle (pixelai.fixed_point_loss.settle; 20 reach it on
the shipped decoders), which also follows the image error past the first Newton step. With --results (a perception run of the first checkpoint on those
trials) it also prints, per joint, the correlation between delta and the run's per-core mean
signed error mu - q at --level, and the run's mean |that bias|: how much of the measured error the
shift explains. With --worst K it lists the first checkpoint's K cores of the largest |delta| (summed
over the joints), with the share of the arm in each view and each core's share of the sum of |delta|
over the cores per joint: how few cores the mean is made of. With --noise-split it renders each
core's view again in the world without pixel noise (x0) and splits delta, which is linear in the
residual, into the decoder's part (x0 - g(q)) and the camera noise's part (x - x0): how much of
the shift a perfect decoder would still leave.

With --seeds instead of --trials it builds the benchmark's cores for each trial seed (50 poses from
the authors' Gaussian in view, their views with the seed's pixel noise; no perception is run) and
prints each checkpoint's mean |delta| per seed and its mean, min and max over the seeds: how much
the benchmark's perception MAE depends on which 50 cores a seed draws.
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
from pixelai.constants import JOINT_NAMES  # noqa: E402
from pixelai.conv_decoder import ConvDecoder  # noqa: E402
from pixelai.ensemble_model import EnsembleModel, variance_precision  # noqa: E402
from pixelai.fixed_point_loss import fixed_point_shift, settle  # noqa: E402
from pixelai.image_blur import GaussianBlur  # noqa: E402
from perception_error_breakdown import core_coverage, load_trials  # noqa: E402
from perception_over_seeds import over_seeds, print_over_seeds  # noqa: E402


def load_decoders(spec) -> ConvDecoder | EnsembleModel:
    """The decoder a CHECKPOINT argument names (eval mode): one checkpoint's path, or members joined by
    '+', each 'PATH' or 'W*PATH' (W > 0 its weight), with an optional '@LAMBDA' suffix (the
    variance_weight), as an EnsembleModel of their decoders."""
    spec = str(spec)
    if "+" not in spec:
        return ConvDecoder.from_checkpoint(spec).eval()
    members, _, variance_weight = spec.rpartition("@") if "@" in spec else (spec, "", None)
    paths, weights = [], []
    for token in members.split("+"):
        weight, star, path = token.partition("*")
        if not star:
            weight, path = "1", token
        try:
            weights.append(float(weight))
        except ValueError:
            raise ValueError(f"Expected an ensemble member as PATH or W*PATH (W a number); got {token!r} in {spec!r}") from None
        if not path:
            raise ValueError(f"Expected a checkpoint path in each member of {spec!r}; got {token!r}")
        paths.append(path)
    return EnsembleModel([ConvDecoder.from_checkpoint(p) for p in paths], weights=weights,
                         variance_weight=variance_weight).eval()


def core_shifts(checkpoint, cores: np.ndarray, views: np.ndarray, blur: float, steps: int = 0) -> np.ndarray:
    """(C, n) delta in degrees at each core (float64): linearised, or with steps > 0 the settled
    minimum's mu* - q. checkpoint: a path or an ensemble's spec (load_decoders)."""
    model = load_decoders(checkpoint)
    q, x = torch.as_tensor(cores, dtype=torch.float64), torch.as_tensor(views, dtype=torch.float64)
    variance_weight = getattr(model, "variance_weight", None)
    own = model.jacobian if variance_weight is None else model.jacobian_with_variance

    def jacobian(mu):  # the decoder's float32 pass, the solves in float64
        return tuple(t.double() for t in own(mu.float()))

    if steps:
        return np.degrees((settle(jacobian, q, x, steps=steps, blur=blur, variance_weight=variance_weight)[0]
                           - q).numpy())
    g, jac, *variance = jacobian(q)
    weights = None if variance_weight is None else \
        variance_precision(variance[0].reshape(x.shape), variance_weight, GaussianBlur(blur) if blur else None)
    return np.degrees(fixed_point_shift(jac, x - g.reshape(x.shape), blur=blur, pixel_weights=weights).numpy())


def clean_views(cores: np.ndarray) -> np.ndarray:
    """(C, 1, 56, 80) float32: the world's views at the cores without pixel noise."""
    from renderers.nao_world import NaoWorld

    with NaoWorld(noise_std=0.0) as world:
        return np.array([world.reset(q) for q in np.asarray(cores, dtype=np.float64)], dtype=np.float32)


def noise_split(checkpoint, cores: np.ndarray, total: np.ndarray, clean: np.ndarray, blur: float) -> dict:
    """Mean |delta| per joint (deg) of the decoder's part (clean - g) and the noise's part (the rest
    of total, core_shifts (C, n) at the benchmark's views)."""
    decoder = core_shifts(checkpoint, cores, clean, blur)
    return {"decoder": np.abs(decoder).mean(axis=0), "noise": np.abs(total - decoder).mean(axis=0)}


def _print_split(label: str, split: dict) -> None:
    print(f"  {label}: the decoder's part " + " / ".join(f"{v:.3f}" for v in split["decoder"]) +
          ", the camera noise's part " + " / ".join(f"{v:.3f}" for v in split["noise"]) + " (deg)")


def run_bias(results: Path, level: int, n_cores: int) -> np.ndarray:
    """(C, n) the run's per-core mean signed error mu - q (deg) of the decoder's perception at a level."""
    core, mu, truth = load_trials(results / "trials.csv", "decoder", level)
    if core.size == 0:
        raise ValueError(f"Expected decoder perception trials at level {level} in {results / 'trials.csv'}; got none")
    signed = np.degrees(mu - truth)
    finite = np.isfinite(signed).all(axis=1)  # a failed trial has no final belief
    core, signed = core[finite], signed[finite]
    missing = sorted(set(range(n_cores)) - set(core.tolist()))
    if missing:
        raise ValueError(f"Expected finite decoder perception trials at every core at level {level}; got none at "
                         f"cores {missing}")
    return np.array([signed[core == c].mean(axis=0) for c in range(n_cores)])


def seeds_report(checkpoints: list, seeds: list, blur: float, out: Path | None, split: bool = False,
                 steps: int = 0) -> dict:
    """Mean |delta| per joint at the cores of each trial seed, and over the seeds, per checkpoint
    (with split: also its decoder's and noise's parts, each over the seeds)."""
    from tqdm import tqdm

    from pixelai.benchmark.trials import build_trial_set, TrialConfig

    sets = {seed: build_trial_set(TrialConfig(seed=seed, tests_per_core=1))
            for seed in tqdm(seeds, desc="building cores")}  # the cores do not depend on tests_per_core
    report = {"seeds": seeds, "blur": blur, "steps": steps, "cores": sets[seeds[0]].config.n_cores, "checkpoints": {}}
    clean = {seed: clean_views(ts.cores) for seed, ts in sets.items()} if split else {}
    for path in checkpoints:
        shifts = {seed: core_shifts(path, ts.cores, ts.core_images, blur, steps) for seed, ts in sets.items()}
        per_seed = np.array([np.abs(shift).mean(axis=0) for shift in shifts.values()])
        entry = over_seeds(seeds, per_seed)
        report["checkpoints"][str(path)] = entry
        print(f"{path}: mean |shift| at each seed's {report['cores']} cores (deg, {', '.join(JOINT_NAMES)})")
        print_over_seeds(entry, per_seed)
        if split:
            parts = [noise_split(path, ts.cores, shifts[seed], clean[seed], blur) for seed, ts in sets.items()]
            entry["split"] = {part: over_seeds(seeds, np.array([p[part] for p in parts]))
                              for part in ("decoder", "noise")}
            _print_split(f"mean over {len(seeds)} seeds",
                         {part: np.array(list(entry["split"][part]["mean"].values())) for part in entry["split"]})
    if out is not None:
        atomic_text(out, json.dumps(report, indent=2))
    return report


def worst_cores(trials: Path, shifts: np.ndarray, k: int) -> list[dict]:
    """The k cores of the largest summed |delta| (C, n deg): index, coverage, delta, share of the sum."""
    magnitude = np.abs(shifts)
    order = np.argsort(-magnitude.sum(axis=1), kind="stable")[:k]
    coverage = core_coverage(trials)
    rows = []
    print(f"the {len(order)} cores of the largest shift (deg; share of the sum over the {len(shifts)} cores):")
    for c in order:
        share = magnitude[c] / magnitude.sum(axis=0)
        rows.append({"core": int(c), "coverage": round(float(coverage[c]), 4),
                     "shift_deg": {j: round(float(v), 3) for j, v in zip(JOINT_NAMES, shifts[c])},
                     "share": {j: round(float(v), 3) for j, v in zip(JOINT_NAMES, share)}})
        print(f"  core {c} (the arm covers {100 * coverage[c]:.1f} %): " +
              " / ".join(f"{v:+.2f} ({100 * f:.0f} %)" for v, f in zip(shifts[c], share)))
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", type=Path,
                    help="ConvDecoder checkpoints; 'A.pt+B.pt' (or '2*A.pt+B.pt', 'A.pt+B.pt@1500') an ensemble of them")
    source = ap.add_mutually_exclusive_group(required=True)
    source.add_argument("--trials", type=Path, help="a benchmark results directory with trials.npz")
    source.add_argument("--seeds", type=int, nargs="+",
                        help="build the benchmark's cores of these trial seeds instead (50 cores each)")
    ap.add_argument("--results", type=Path, default=None,
                    help="a perception run of the first checkpoint on those trials, to compare with")
    ap.add_argument("--level", type=int, default=1, choices=(1, 2, 3), help="level of that run (default: %(default)s)")
    ap.add_argument("--blur", type=float, default=2.0,
                    help="perception's error blur (px; the benchmark's decoder default: %(default)s)")
    ap.add_argument("--steps", type=int, default=0,
                    help="Levenberg-Marquardt steps from the truth to the minimum itself; 0: the linearised shift "
                         "(default: %(default)s)")
    ap.add_argument("--worst", type=int, default=0,
                    help="with --trials: list the first checkpoint's K cores of the largest shift (default: none)")
    ap.add_argument("--noise-split", action="store_true",
                    help="split the shift into the decoder's part and the camera noise's part (renders the cores "
                         "again without noise; needs pybullet)")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = ap.parse_args(argv)
    if args.blur < 0:
        ap.error(f"Expected --blur >= 0 (pixels); got {args.blur}")
    if args.steps < 0:
        ap.error(f"Expected --steps >= 0; got {args.steps}")
    if args.steps and args.noise_split:
        ap.error("Expected --noise-split with the linearised shift (--steps 0), which is linear in the residual; "
                 f"got --steps {args.steps}")
    if args.worst < 0:
        ap.error(f"Expected --worst >= 0 (cores); got {args.worst}")
    if args.seeds is not None:
        for given, name in ((args.results is not None, "--results"), (args.worst > 0, "--worst")):
            if given:
                ap.error(f"Expected {name} with --trials (the run's own trial set); got it with --seeds")
        return seeds_report(args.checkpoints, args.seeds, args.blur, args.out, split=args.noise_split,
                            steps=args.steps)
    trials_file = args.trials / "trials.npz"
    if not trials_file.is_file():
        ap.error(f"Expected a benchmark's trials.npz in {args.trials}; got no such file")
    trials = np.load(trials_file)
    cores, views = trials["cores"], trials["core_images"]
    report = {"trials": str(args.trials), "blur": args.blur, "steps": args.steps, "cores": len(cores),
              "checkpoints": {}}
    shifts = {}
    clean = clean_views(cores) if args.noise_split else None
    for path in args.checkpoints:
        shifts[path] = core_shifts(path, cores, views, args.blur, args.steps)
        mean_abs = np.abs(shifts[path]).mean(axis=0)
        report["checkpoints"][str(path)] = {j: round(float(v), 3) for j, v in zip(JOINT_NAMES, mean_abs)}
        print(f"{path}: mean |shift| at the {len(cores)} cores (deg) " +
              " / ".join(f"{v:.3f}" for v in mean_abs) + f" ({', '.join(JOINT_NAMES)})")
        if clean is not None:
            split = noise_split(path, cores, shifts[path], clean, args.blur)
            report.setdefault("split", {})[str(path)] = {
                part: {j: round(float(v), 3) for j, v in zip(JOINT_NAMES, split[part])} for part in split}
            _print_split("split", split)
    if args.worst > 0:
        report["worst"] = worst_cores(args.trials, shifts[args.checkpoints[0]], args.worst)
    if args.results is not None:
        bias = run_bias(args.results, args.level, len(cores))
        first = shifts[args.checkpoints[0]]
        corr = [float(np.corrcoef(first[:, k], bias[:, k])[0, 1]) for k in range(len(JOINT_NAMES))]
        report["run"] = {"results": str(args.results), "level": args.level, "checkpoint": str(args.checkpoints[0]),
                         "correlation": dict(zip(JOINT_NAMES, corr)),
                         "mean_abs_bias_deg": {j: round(float(v), 3) for j, v in
                                               zip(JOINT_NAMES, np.abs(bias).mean(axis=0))}}
        print(f"{args.results} level {args.level}: correlation of shift and per-core bias " +
              " / ".join(f"{c:.2f}" for c in corr) + "; mean |bias| (deg) " +
              " / ".join(f"{v:.3f}" for v in np.abs(bias).mean(axis=0)))
    if args.out is not None:
        atomic_text(args.out, json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
