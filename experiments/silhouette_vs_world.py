"""The analytic silhouette model against the PyBullet world it mirrors.

    python experiments/silhouette_vs_world.py [--poses 200] [--seed 0] [--out runs/silhouette_vs_world]
    python experiments/silhouette_vs_world.py --calibrate [--poses 32] [--seed 1]

Evaluation: seeded in-view poses, drawn from the authors' Gaussian (pixelai.constants) clipped
to the joint limits and kept when the arm covers > 4 % of the world's frame. For each pose:

- silhouette IoU on the observation grid: the model's coverage >= 0.5 against the world's
  segmentation mask resampled exactly like the observation (OpenCV's bilinear resize to 80x60,
  rows 2..57), >= 0.5;
- intensity MAE: |model(mu) - world.observation()| averaged over the (56, 80) pixels.

Prints and writes ``summary.json`` (mean / min / median IoU, mean MAE, per-pose numbers) and
``examples.png`` (the worst and some random poses: observation, model, mask overlay) under --out.

--calibrate measures the shader's default grey levels and sharpness (the numbers stored in
renderers/soft_silhouette.py): background = mean observation where no arm pixel reaches,
arm = mean observation over pixels fully inside the arm, sharpness = the value on a grid that
minimises the mean squared image error (what perception minimises) with those greys.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pixelai.atomic_io import atomic_figure, atomic_text  # noqa: E402
from pixelai.constants import NAO_GAUSSIAN_COV, NAO_GAUSSIAN_MEAN  # noqa: E402
from pixelai.preprocessing import CROP_ROWS, RESIZED_WH  # noqa: E402

MIN_COVERAGE = 0.04
SHARPNESS_GRID = (2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 6.0, 8.0)


def observation_mask(segmentation: np.ndarray) -> np.ndarray:
    """The world's arm mask (H, W) resampled like the observation: fraction (56, 80) in [0, 1]."""
    import cv2

    small = cv2.resize(segmentation.astype(np.float32), RESIZED_WH)
    return small[CROP_ROWS:RESIZED_WH[1] - CROP_ROWS]


def world_set(n: int, seed: int):
    """n in-view poses (n, 4) with the world's observations (n, 56, 80) and masks (n, 56, 80)."""
    from renderers.nao_world import NaoWorld

    rng = np.random.default_rng(seed)
    poses, observations, masks = [], [], []
    with NaoWorld() as world:
        while len(poses) < n:
            q = np.clip(rng.multivariate_normal(NAO_GAUSSIAN_MEAN, NAO_GAUSSIAN_COV), world.lower, world.upper)
            obs = world.reset(q)
            if world.arm_coverage() > MIN_COVERAGE:
                poses.append(q)
                observations.append(obs[0])
                masks.append(observation_mask(world.segmentation()))
    return np.array(poses), np.array(observations), np.array(masks)


def model_images(model, poses: np.ndarray):
    """The model's (n, 56, 80) intensity and coverage for poses (n, 4)."""
    import torch

    mu = torch.tensor(poses, dtype=torch.float32)
    with torch.no_grad():
        return model(mu)[:, 0].numpy(), model.coverage(mu)[:, 0].numpy()


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-image IoU of boolean (n, H, W) masks (1 where both are empty)."""
    inter = (a & b).sum((1, 2))
    union = (a | b).sum((1, 2))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


def calibrate(args) -> dict:
    from renderers.silhouette_model import SilhouetteModel
    from renderers.soft_silhouette import ShaderSettings, SoftSilhouetteShader

    poses, observations, masks = world_set(args.poses, args.seed)
    background = float(observations[masks == 0].mean())
    arm = float(observations[masks == 1].mean())
    errors = {}
    for sharpness in SHARPNESS_GRID:
        shader = SoftSilhouetteShader(ShaderSettings(sharpness=sharpness, background=background, arm=arm))
        image, _ = model_images(SilhouetteModel(shader=shader), poses)
        errors[sharpness] = {"mse": float(((image - observations) ** 2).mean()),
                             "mae": float(np.abs(image - observations).mean())}
    best = min(errors, key=lambda s: errors[s]["mse"])
    result = {"poses": args.poses, "seed": args.seed, "background": background, "arm": arm,
              "background_pixels": int((masks == 0).sum()), "arm_pixels": int((masks == 1).sum()),
              "sharpness": best, "errors_by_sharpness": errors}
    print(f"background {background:.6f}  arm {arm:.6f}  (over {result['background_pixels']} and "
          f"{result['arm_pixels']} pixels of {args.poses} poses, seed {args.seed})")
    for s, e in errors.items():
        print(f"  sharpness {s:4.1f}: MSE {e['mse']:.6f}  MAE {e['mae']:.5f}{'  <- best' if s == best else ''}")
    return result


def example_figure(path: Path, poses, observations, masks, images, coverages, ious, picks) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(picks), 3, figsize=(9, 2.1 * len(picks)), squeeze=False)
    for row, i in enumerate(picks):
        overlay = np.zeros((*masks[i].shape, 3))
        overlay[..., 1] = masks[i] >= 0.5  # world: green
        overlay[..., 0] = coverages[i] >= 0.5  # model: red (both: yellow)
        for ax, img, title in zip(axes[row], (observations[i], images[i], overlay),
                                  (f"world, pose {i}", "silhouette model", f"masks, IoU {ious[i]:.3f}")):
            ax.imshow(img, cmap="gray", vmin=0, vmax=1)
            ax.set_title(title, fontsize=8)
            ax.axis("off")
    fig.tight_layout()
    atomic_figure(fig, path, dpi=110)
    plt.close(fig)


def evaluate(args) -> dict:
    import torch

    from renderers.silhouette_model import SilhouetteModel

    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    poses, observations, masks = world_set(args.poses, args.seed)
    t_world = time.perf_counter() - t0
    model = SilhouetteModel()
    images, coverages = model_images(model, poses)
    ious = iou(coverages >= 0.5, masks >= 0.5)
    mae = np.abs(images - observations).mean((1, 2))
    result = {
        "poses": args.poses, "seed": args.seed, "min_arm_coverage": MIN_COVERAGE,
        "iou_mean": float(ious.mean()), "iou_min": float(ious.min()), "iou_median": float(np.median(ious)),
        "iou_fraction_below_0.9": float((ious < 0.9).mean()),
        "mae_mean": float(mae.mean()), "mae_max": float(mae.max()),
        "mse_mean": float(((images - observations) ** 2).mean()),
        "shader": {k: v for k, v in vars(model.shader.settings).items()},
        "world_seconds": t_world, "machine": platform.platform(),
        "per_pose": [{"mu": q.tolist(), "iou": float(a), "mae": float(e), "world_arm_fraction": float(m.mean())}
                     for q, a, e, m in zip(poses, ious, mae, masks)],
    }
    print(f"{args.poses} poses (seed {args.seed}): silhouette IoU mean {ious.mean():.4f}, min {ious.min():.4f}, "
          f"median {np.median(ious):.4f}; intensity MAE mean {mae.mean():.5f} (max {mae.max():.5f})")
    args.out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    worst = list(np.argsort(ious)[:3])
    rest = [i for i in range(len(poses)) if i not in worst]
    picks = worst + list(rng.choice(rest, size=min(3, len(rest)), replace=False))
    example_figure(args.out / "examples.png", poses, observations, masks, images, coverages, ious, picks)
    return result


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=None, help="number of in-view poses (200; 32 with --calibrate)")
    ap.add_argument("--seed", type=int, default=None, help="seed of the poses (0; 1 with --calibrate)")
    ap.add_argument("--out", type=Path, default=Path("runs/silhouette_vs_world"), help="output folder")
    ap.add_argument("--calibrate", action="store_true", help="measure the default grey levels and sharpness")
    args = ap.parse_args(argv)
    if args.poses is None:
        args.poses = 32 if args.calibrate else 200
    if args.seed is None:
        args.seed = 1 if args.calibrate else 0
    if args.poses < 1:
        ap.error(f"Expected --poses >= 1; got {args.poses}")
    result = calibrate(args) if args.calibrate else evaluate(args)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "calibration.json" if args.calibrate else "summary.json"
    atomic_text(args.out / name, json.dumps(result, indent=2))
    print(f"wrote {args.out / name}")
    return result


if __name__ == "__main__":
    main()
