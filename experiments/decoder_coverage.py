"""Where the decoder's perception error comes from: its bias at the true pose, and how far the
benchmark's cores lie from its training data.

    python experiments/decoder_coverage.py --results results/full_perception
        [--checkpoint pixelai/checkpoints/decoder_sim.pt] [--dataset DATASET] [--samples 32] [--seed 0]
        [--out runs/decoder_coverage]

1. Bias at the truth: the benchmark's Newton perception (level-1 preset, 300 steps) started at
   the true angles, on `--samples` seeded held-out and training images of the dataset and on the
   benchmark's cores. Its final MAE per joint is the shipped decoder's own bias, with no search
   from afar involved.
2. Coverage: for every core of the results directory's level-1 decoder perception trials (a run
   of the same checkpoint: `compare_models.py --model-option decoder:path=...`), the
   mean error over its tests against the mean distance (angles min-max normalised over the
   dataset) from the core to its 10 nearest training poses: Pearson r, and the mean error by
   thirds of that distance.
3. The distributions: mean and std of the joint angles of the cores and of the dataset's parts.

Prints and writes summary.json and coverage.png (error against distance) under --out.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NEIGHBOURS = 10


def bias_at_truth(model, images: np.ndarray, truth: np.ndarray) -> list[float]:
    """Mean absolute error (deg) per joint of Newton perception started at the truth."""
    from pixelai.benchmark.params import benchmark_params
    from pixelai.benchmark.runner import run_perception

    params = benchmark_params("decoder", "perception", 1)
    res = run_perception(model, images, truth, truth, params, 300, method="newton")
    return np.degrees(np.abs(res["mu"] - truth)).mean(axis=0).round(3).tolist()


def stats(angles: np.ndarray) -> dict:
    return {"mean": angles.mean(axis=0).round(3).tolist(), "std": angles.std(axis=0).round(3).tolist()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, required=True, help="a benchmark results directory with decoder "
                    "perception at level 1 (e.g. results/full_perception)")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="a ConvDecoder checkpoint (default: the shipped one)")
    ap.add_argument("--dataset", type=Path, default=None,
                    help="the decoder's training dataset (default: the one its metadata names)")
    ap.add_argument("--samples", type=int, default=32, help="dataset images per split for the bias at the truth")
    ap.add_argument("--seed", type=int, default=0, help="seed of the dataset images picked")
    ap.add_argument("--out", type=Path, default=Path("runs/decoder_coverage"))
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from pixelai import load_forward_model
    from pixelai.atomic_io import atomic_figure, atomic_text
    from pixelai.benchmark.run import load_results
    from pixelai.benchmark.trials import TrialSet
    from pixelai.data import load_dataset
    from pixelai.training import split_indices

    torch.set_num_threads(1)
    runs = load_results(args.results, "decoder", "perception", 1)
    if runs is None:
        ap.error(f"Expected decoder perception level-1 chunks in {args.results}/chunks; got none")
    model = load_forward_model("decoder", path=args.checkpoint).eval()
    dataset = args.dataset or Path(model.metadata["dataset"])
    data = load_dataset(dataset)
    angles, images, method = (np.asarray(data[k]) for k in ("angles", "images", "method"))
    angles = angles.astype(np.float64)
    train_cfg = model.metadata["train_config"]
    train_idx, test_idx = split_indices(len(angles), train_cfg["test_fraction"], train_cfg["seed"])
    rng = np.random.default_rng(args.seed)
    trials = TrialSet.load(args.results / "trials.npz")

    bias = {}
    for name, idx in (("held-out", test_idx), ("training", train_idx)):
        pick = rng.choice(idx, min(args.samples, len(idx)), replace=False)
        bias[name] = bias_at_truth(model, images[pick].astype(np.float32), angles[pick])
    bias["benchmark cores"] = bias_at_truth(model, trials.core_images, trials.cores)

    lo, hi = angles.min(axis=0), angles.max(axis=0)
    train = (angles[train_idx] - lo) / (hi - lo)
    cores, which = np.unique(runs["truth"], axis=0, return_inverse=True)
    which = which.ravel()
    trial_err = np.degrees(np.abs(runs["mu"] - runs["truth"])).mean(axis=1)
    core_err = np.array([trial_err[which == i].mean() for i in range(len(cores))])
    dist = np.sqrt(((((cores - lo) / (hi - lo))[:, None] - train[None]) ** 2).sum(-1))
    near = np.sort(dist, axis=1)[:, :NEIGHBOURS].mean(axis=1)
    order = np.array_split(np.argsort(near), 3)
    report = {
        "results": str(args.results), "checkpoint": str(args.checkpoint or "shipped"), "dataset": str(dataset),
        "samples": args.samples, "seed": args.seed,
        "bias_at_truth_mae_deg": bias,
        "cores": len(cores), "pearson_r_error_vs_distance": round(float(np.corrcoef(core_err, near)[0, 1]), 3),
        "mean_error_deg_by_distance_third": [round(float(core_err[o].mean()), 3) for o in order],
        "distributions": {"benchmark cores": stats(cores),
                          **{m: stats(angles[method == i]) for i, m in enumerate(data["provenance"]["methods"])},
                          "operator + gaussian": stats(angles[method > 0])},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(near, core_err, s=14)
    ax.set_xlabel(f"mean distance to the {NEIGHBOURS} nearest training poses (normalised)")
    ax.set_ylabel("core's mean perception error, level 1 (deg)")
    ax.set_title(f"decoder: error vs training coverage (r = {report['pearson_r_error_vs_distance']})")
    fig.tight_layout()
    atomic_figure(fig, args.out / "coverage.png", dpi=110)
    plt.close(fig)
    atomic_text(args.out / "summary.json", json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
