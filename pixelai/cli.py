"""The ``pixelai`` command line: make-dataset, select-views, train, train-shading, benchmark."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from .benchmark.cli import add_benchmark_parser
from .data import GAUSSIANS


def _make_dataset(args) -> int:
    from .data import DatasetConfig, make_dataset, save_dataset

    cfg = DatasetConfig(samples=args.samples, uniform_fraction=args.uniform_fraction,
                        operator_fraction=args.operator_fraction, seed=args.seed, min_coverage=args.min_coverage,
                        max_coverage=args.max_coverage, noise_std=args.noise_std, gaussian=args.gaussian,
                        gaussian_scale=args.gaussian_scale, gaussian_box=tuple(args.gaussian_box),
                        resolution=tuple(args.resolution) if args.resolution else None)
    data = make_dataset(cfg, show_progress=not args.quiet)
    path = save_dataset(data, args.out)
    print(f"saved {len(data['angles'])} samples {data['provenance']['counts']} to {path}")
    return 0


def _share(text: str) -> float:
    """argparse type of a share in (0, 1], checked before any long work starts."""
    value = float(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"Expected 0 < fraction <= 1; got {text}")
    return value


def _select_views(args) -> int:
    import hashlib

    from .conv_decoder import ConvDecoder
    from .data import load_dataset, save_dataset
    from .hard_views import fixed_point_scores, select_hard_views

    data = load_dataset(args.dataset)
    model = ConvDecoder.from_checkpoint(args.checkpoint, map_location=args.device or "cpu").eval()
    scores = fixed_point_scores(model, data["angles"], data["images"], blur=args.blur, batch=args.batch,
                                show_progress=not args.quiet)
    digest = hashlib.sha256(Path(args.checkpoint).read_bytes()).hexdigest()
    subset = select_hard_views(data, scores, fraction=args.fraction, selection={
        "source": str(args.dataset), "checkpoint": str(args.checkpoint), "checkpoint_sha256": digest,
        "blur": args.blur, "score": "sum over joints of |fixed-point shift| (deg)"})
    path = save_dataset(subset, args.out)
    sel = subset["provenance"]["selection"]
    print(f"saved the {sel['kept']} of {sel['pool']} samples scoring at least {sel['threshold_score_deg']:.3f} deg "
          f"(mean {sel['mean_score_deg']['kept']:.3f} against the pool's {sel['mean_score_deg']['pool']:.3f}) to {path}")
    return 0


def _train(args) -> int:
    from .training import TrainConfig, train

    cfg = TrainConfig(lr=args.lr, lr_decay=args.lr_decay, lr_decay_every=args.lr_decay_every,
                      batch_size=args.batch_size, test_fraction=args.test_fraction, max_steps=args.max_steps,
                      eval_every=args.eval_every, patience=args.patience, seed=args.seed, threads=args.threads,
                      dropout=args.dropout, width=args.width, fourier_bands=args.fourier_bands,
                      fourier_lr_factor=args.fourier_lr_factor,
                      fixed_point_weight=args.fixed_point_weight,
                      fixed_point_blur=args.fixed_point_blur, fixed_point_scale_deg=args.fixed_point_scale,
                      fixed_point_batch=args.fixed_point_batch,
                      fixed_point_steps=args.fixed_point_steps, coverage_weight_power=args.coverage_weight_power,
                      loss_blur_weight=args.loss_blur_weight, loss_blur=args.loss_blur)
    dataset = args.dataset[0] if len(args.dataset) == 1 else args.dataset
    summary = train(dataset, args.out, cfg, device=args.device, show_progress=not args.quiet,
                    max_seconds=args.max_seconds, init=args.init)
    print(json.dumps(summary, indent=2))
    if args.export:
        shutil.copyfile(Path(args.out) / "best.pt", args.export)
        print(f"exported the best checkpoint to {args.export}")
    return 0


def _train_shading(args) -> int:
    from renderers.shading_training import ShadingTrainConfig, train_shading

    cfg = ShadingTrainConfig(lr=args.lr, batch_size=args.batch_size, max_steps=args.max_steps,
                             eval_every=args.eval_every, test_fraction=args.test_fraction, eval_views=args.eval_views,
                             seed=args.seed, threads=args.threads, channels=args.channels,
                             dilations=tuple(args.dilations))
    summary = train_shading(args.dataset, args.out, cfg, device=args.device, show_progress=not args.quiet,
                            max_seconds=args.max_seconds)
    print(json.dumps(summary, indent=2))
    if args.export:
        shutil.copyfile(Path(args.out) / "best.pt", args.export)
        print(f"exported the best checkpoint to {args.export}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="pixelai", description="Pixel-based deep active inference (PixelAI).")
    sub = ap.add_subparsers(dest="command", required=True)

    d = sub.add_parser("make-dataset", help="render the decoder's training set from the simulated NAO",
                       description="Render (joint angles, image) pairs with the paper's three methods: uniform "
                                   "random poses in view, simulated-operator trajectories with the hand centred, "
                                   "and samples of a Gaussian fitted to the operator set.")
    d.add_argument("--out", default="data/sim_nao_3200.npz", help="output .npz (default: %(default)s)")
    d.add_argument("--samples", type=int, default=3200, help="total number of samples (default: %(default)s)")
    d.add_argument("--uniform-fraction", type=float, default=0.25, help="share of uniform samples (default: %(default)s)")
    d.add_argument("--operator-fraction", type=float, default=0.20,
                   help="share of operator-trajectory samples; the rest are Gaussian (default: %(default)s; 0 only "
                        "with --gaussian authors)")
    d.add_argument("--seed", type=int, default=0, help="seed of every random choice and of the pixel noise (default: %(default)s)")
    d.add_argument("--min-coverage", type=float, default=0.04,
                   help="keep a view only if the arm covers more than this fraction of it (default: %(default)s)")
    d.add_argument("--max-coverage", type=float, default=1.0,
                   help="and only if it covers at most this fraction: below 1, a set of the views where little of "
                        "the arm is seen (default: %(default)s)")
    d.add_argument("--noise-std", type=float, default=0.007,
                   help="Gaussian pixel noise std on [0, 1], as the paper's simulated camera (default: %(default)s)")
    d.add_argument("--resolution", type=int, nargs=2, metavar=("W", "H"),
                   help="raw render resolution (default: the world's standard resolution)")
    d.add_argument("--gaussian", choices=GAUSSIANS, default="fitted",
                   help="the third set's Gaussian: 'fitted' by maximum likelihood to this operator set (the paper's "
                        "method) or 'authors', the one the authors fitted to theirs, which the benchmark draws its "
                        "cores from (default: %(default)s)")
    d.add_argument("--gaussian-scale", type=float, default=1.0,
                   help="the third set's Gaussian with its standard deviations times this: above 1 it draws more of "
                        "the poses in its tails, where the benchmark's hardest cores lie (default: %(default)s)")
    d.add_argument("--gaussian-box", nargs=3, action="append", default=[], metavar=("JOINT", "LOW", "HIGH"),
                   help="keep the third set's Gaussian draws only with JOINT in [LOW, HIGH] rad (repeatable, one "
                        "per joint): a set of one region of its poses, e.g. LElbowYaw -2.08 -0.6, where the "
                        "hand turns its fingers to the camera")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=_make_dataset)

    v = sub.add_parser("select-views", help="keep the views where a decoder's perception would err the most",
                       description="Score every sample of a dataset by the decoder's linearised fixed-point shift "
                                   "there (the sum over the joints of |delta|, deg: where perception would settle "
                                   "from the true pose, pixelai/fixed_point_loss.py) and save the highest-scoring "
                                   "share as a dataset, for training on the views the decoder serves worst.")
    v.add_argument("--dataset", required=True, help="the pool: a dataset from make-dataset")
    v.add_argument("--checkpoint", required=True, help="the ConvDecoder checkpoint that scores the views")
    v.add_argument("--fraction", type=_share, default=0.25, help="share of the pool to keep (default: %(default)s)")
    v.add_argument("--blur", type=float, default=2.0,
                   help="std (pixels) of perception's error blur in the shift (the benchmark's decoder default; "
                        "default: %(default)s)")
    v.add_argument("--batch", type=int, default=250, help="poses per Jacobian batch (default: %(default)s)")
    v.add_argument("--device", default=None, help="cpu or cuda (default: cpu)")
    v.add_argument("--out", required=True, help="output .npz")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_select_views)

    t = sub.add_parser("train", help="train the convolutional decoder (resumable)",
                       description="Train the ConvDecoder with the paper's recipe. Rerunning with the same --out "
                                   "resumes from its last.pt; the best test checkpoint is best.pt.")
    t.add_argument("--dataset", nargs="+", default=["data/sim_nao_3200.npz"],
                   help="dataset(s) from make-dataset; several are trained on as one (default: %(default)s)")
    t.add_argument("--out", default="runs/decoder_sim", help="run directory (default: %(default)s)")
    t.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (default: %(default)s)")
    t.add_argument("--lr-decay", type=float, default=0.95, help="learning-rate factor (default: %(default)s)")
    t.add_argument("--lr-decay-every", type=int, default=5000, help="steps between decays (default: %(default)s)")
    t.add_argument("--batch-size", type=int, default=200, help="mini-batch size (default: %(default)s)")
    t.add_argument("--test-fraction", type=float, default=0.10, help="held-out share (default: %(default)s)")
    t.add_argument("--max-steps", type=int, default=40000, help="upper bound on optimiser steps (default: %(default)s)")
    t.add_argument("--eval-every", type=int, default=100, help="steps between test evaluations and saves (default: %(default)s)")
    t.add_argument("--patience", type=int, default=3000,
                   help="stop after this many steps without a better test error (default: %(default)s)")
    t.add_argument("--seed", type=int, default=0, help="seed of the split, initialisation and batches (default: %(default)s)")
    t.add_argument("--dropout", type=float, default=0.15,
                   help="dropout before the last layer while training; 0 lets a fine-tuning stage fit the "
                        "network as it is evaluated (default: %(default)s, the paper's)")
    t.add_argument("--width", type=int, default=1,
                   help="hidden layers' size factor of the ConvDecoder (1: the released network; with --init, "
                        "the checkpoint's or a multiple of it, which starts from the checkpoint widened to the "
                        "same function; default: %(default)s)")
    t.add_argument("--fourier-bands", type=int, default=0,
                   help="K > 0 adds to the first layer a linear map of sin(2^k pi x) and cos(2^k pi x), k < K, of "
                        "each normalised joint x (an extension; with --init of a decoder without them, they are added "
                        "with zero weights, the same function; 0: the released network; default: %(default)s)")
    t.add_argument("--fourier-lr-factor", type=float, default=1.0,
                   help="the Fourier bands' learning rate over --lr (Adam moves a weight by about the learning "
                        "rate a step, so zero-initialised bands added to a trained decoder at a fine-tuning rate "
                        "stay near zero; default: %(default)s)")
    t.add_argument("--fixed-point-weight", type=float, default=0.0,
                   help="weight of the penalty on the shift of perception's fixed point from the true pose "
                        "(pixelai/fixed_point_loss.py) added to the MSE; 0: the paper's MSE alone (default: %(default)s)")
    t.add_argument("--fixed-point-blur", type=float, default=2.0,
                   help="std (pixels) of the blur perception sees its error through, in that penalty "
                        "(the benchmark's decoder default; default: %(default)s)")
    t.add_argument("--fixed-point-scale", type=float, default=5.0,
                   help="shift (deg) above which the penalty grows linearly, not quadratically (default: %(default)s)")
    t.add_argument("--fixed-point-batch", type=int, default=50,
                   help="samples of each mini-batch the penalty is computed on (default: %(default)s)")
    t.add_argument("--fixed-point-steps", type=int, default=0,
                   help="Levenberg-Marquardt steps from the true pose to the minimum the penalty's shift is "
                        "taken at; 0: linearised at the true pose (default: %(default)s)")
    t.add_argument("--coverage-weight-power", type=float, default=0.0,
                   help="weight each sample's MSE by max(coverage, 0.04)^-P, coverage the share of its image "
                        "the arm covers (mean weight 1), so views showing little of the arm count more; 0: the "
                        "paper's plain MSE (default: %(default)s)")
    t.add_argument("--loss-blur-weight", type=float, default=0.0,
                   help="add this weight x the mean squared error of the residual seen through a Gaussian blur "
                        "(--loss-blur), what perception's error blur sees, to each sample's MSE; 0: the paper's "
                        "plain MSE (default: %(default)s)")
    t.add_argument("--loss-blur", type=float, default=2.0,
                   help="std (pixels) of that blur (the benchmark's decoder perception blur; default: %(default)s)")
    t.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    t.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    t.add_argument("--max-seconds", type=float, default=None, help="stop cleanly after this long (resumable)")
    t.add_argument("--init", default=None, help="start from this ConvDecoder checkpoint (fine-tuning, e.g. "
                   "pixelai/checkpoints/decoder_sim.pt; its joint normalisation is kept) instead of a fresh one")
    t.add_argument("--export", default=None, help="copy best.pt here when done (e.g. pixelai/checkpoints/decoder_sim.pt)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_train)

    s = sub.add_parser("train-shading", help="train the shaded silhouette model's ShadingNet (resumable)",
                       description="Fit the correction a small CNN adds to the silhouette model's image (the "
                                   "'shaded' forward model, renderers/learned_shading.py) to a dataset's views. "
                                   "Rerunning with the same --out resumes from its last.pt; the best held-out "
                                   "checkpoint is best.pt.")
    s.add_argument("--dataset", nargs="+", required=True, help="dataset(s) from make-dataset, trained on as one")
    s.add_argument("--out", default="runs/shading_sim", help="run directory (default: %(default)s)")
    s.add_argument("--lr", type=float, default=1e-3,
                   help="Adam learning rate at the start, decaying as a cosine to 0 at --max-steps (default: %(default)s)")
    s.add_argument("--batch-size", type=int, default=64, help="mini-batch size (default: %(default)s)")
    s.add_argument("--max-steps", type=int, default=4000, help="optimiser steps (default: %(default)s)")
    s.add_argument("--eval-every", type=int, default=250,
                   help="steps between held-out evaluations and saves (default: %(default)s)")
    s.add_argument("--test-fraction", type=float, default=0.05, help="held-out share (default: %(default)s)")
    s.add_argument("--eval-views", type=int, default=2000,
                   help="held-out views each evaluation uses, spread over the held-out share (default: %(default)s)")
    s.add_argument("--channels", type=int, default=16, help="channels of each hidden layer (default: %(default)s)")
    s.add_argument("--dilations", type=int, nargs="+", default=[1, 2, 4, 8, 1, 2],
                   help="one hidden 3x3 convolution per value, with that dilation (default: %(default)s)")
    s.add_argument("--seed", type=int, default=0, help="seed of the split, initialisation and batches (default: %(default)s)")
    s.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    s.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    s.add_argument("--max-seconds", type=float, default=None, help="stop cleanly after this long (resumable)")
    s.add_argument("--export", default=None, help="copy best.pt here when done (e.g. pixelai/checkpoints/shading_sim.pt)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_train_shading)

    add_benchmark_parser(sub)

    return ap


def main(argv=None) -> int:
    """The `pixelai` command. Bad input (a ValueError or a missing file) ends it with its message, not
    a traceback; PIXELAI_TRACEBACK=1 shows the traceback too."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as err:
        if os.environ.get("PIXELAI_TRACEBACK") == "1":
            raise
        raise SystemExit(f"error: {err}") from None


if __name__ == "__main__":
    sys.exit(main())
