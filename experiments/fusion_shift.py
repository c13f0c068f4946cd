"""Where perception would settle with the decoder, the silhouette and their fusion, without running it.

    python experiments/fusion_shift.py --seeds 1 2 3 [--precisions 0.05 0.1 0.2] [--decoder-width 2]
        [--decoder-blur 2] [--silhouette-blur 0] [--out FILE.json]

For each trial seed it builds the benchmark's 50 cores (poses from the authors' Gaussian in view,
their views with the seed's pixel noise) and takes, at each core, the linearised fixed-point shift
delta = (J^T J)^-1 J^T (y - l(q)) of three likelihoods l (pixelai.fixed_point_loss): the decoder
alone through its blur, the silhouette alone through its own, and pixelai.FusedModel of the two
with the silhouette at each relative precision p (the decoder at 1), where y, l and J are the
fused likelihood's channels (FusedLikelihood). It prints the mean |delta| per joint (deg) of each,
per seed and over the seeds: the decoder's and the silhouette's biases hardly correlate, so the
fused fixed point lies nearer the truth. The tuning set is seed 1 (the benchmark's is 0).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai import load_forward_model  # noqa: E402
from pixelai.atomic_io import atomic_text  # noqa: E402
from pixelai.constants import JOINT_NAMES  # noqa: E402
from pixelai.fixed_point_loss import fixed_point_shift  # noqa: E402
from pixelai.fused_model import FusedModel  # noqa: E402
from perception_over_seeds import over_seeds, print_over_seeds  # noqa: E402


def fused_shifts(model: FusedModel, cores: np.ndarray, views: np.ndarray) -> np.ndarray:
    """(C, n) delta in degrees at each core of the fused likelihood (float64)."""
    lik = model.likelihood
    with torch.no_grad():
        g, jac = lik.jacobian(torch.as_tensor(cores, dtype=torch.float32))
        y = lik.observe(torch.as_tensor(views, dtype=torch.float64))
    residual = y - g.double().reshape(y.shape)
    return np.degrees(fixed_point_shift(jac.double(), residual).numpy())


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1], help="trial seeds (default: %(default)s)")
    ap.add_argument("--precisions", type=float, nargs="+", default=[0.05, 0.1, 0.2],
                    help="the silhouette's relative precisions in the fusion (default: %(default)s)")
    ap.add_argument("--decoder-width", default="2", help="the shipped decoder's width (default: %(default)s)")
    ap.add_argument("--decoder-blur", type=float, default=2.0, help="the decoder's blur (px, default: %(default)s)")
    ap.add_argument("--silhouette-blur", type=float, default=0.0,
                    help="the silhouette's blur (px, default: %(default)s)")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = ap.parse_args(argv)
    if min(args.precisions) <= 0 or min(args.decoder_blur, args.silhouette_blur) < 0:
        ap.error(f"Expected precisions > 0 and blurs >= 0; got {args.precisions}, {args.decoder_blur}, "
                 f"{args.silhouette_blur}")
    from tqdm import tqdm

    from pixelai.benchmark.trials import TrialConfig, build_trial_set

    decoder = load_forward_model("decoder", width=args.decoder_width).eval()
    silhouette = load_forward_model("silhouette").eval()
    blurs = [args.decoder_blur, args.silhouette_blur]
    likelihoods = {"decoder": FusedModel([decoder], precisions=[1.0], blurs=blurs[:1]),
                   "silhouette": FusedModel([silhouette], precisions=[1.0], blurs=blurs[1:])}
    likelihoods.update({f"fusion p={p:g}": FusedModel([decoder, silhouette], precisions=[1.0, p], blurs=blurs)
                        for p in args.precisions})
    sets = [build_trial_set(TrialConfig(seed=seed, tests_per_core=1)) for seed in tqdm(args.seeds, desc="building cores")]
    report = {"seeds": args.seeds, "decoder_width": args.decoder_width, "blurs": blurs, "likelihoods": {}}
    for name, model in likelihoods.items():
        rows = np.array([np.abs(fused_shifts(model, ts.cores, ts.core_images)).mean(axis=0) for ts in sets])
        report["likelihoods"][name] = over_seeds(args.seeds, rows)
        print(f"{name}: mean |shift| at each seed's 50 cores (deg, {', '.join(JOINT_NAMES)})")
        print_over_seeds(report["likelihoods"][name], rows)
    if args.out is not None:
        atomic_text(args.out, json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
