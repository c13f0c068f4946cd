"""Render cost per frame and observation fidelity at each supported internal resolution.

    python benchmarks/render_resolution.py [--poses 40] [--seed 0] [--out benchmarks/results/render_resolution.json]

For seeded poses from the authors' Gaussian (kept when the arm covers > 4 % of the frame), each
resolution's (56, 80) observation is compared with the one from NAO's native 640x480 frame:
mean absolute difference (on [0, 1]) and the largest per-pixel difference.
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

from pixelai.atomic_io import atomic_text  # noqa: E402
from pixelai.constants import NAO_GAUSSIAN_COV, NAO_GAUSSIAN_MEAN  # noqa: E402
from renderers.nao_world import SUPPORTED_RESOLUTIONS, NaoWorld  # noqa: E402


def in_view_poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = []
    with NaoWorld(resolution=(160, 120)) as world:
        while len(poses) < n:
            q = np.clip(rng.multivariate_normal(NAO_GAUSSIAN_MEAN, NAO_GAUSSIAN_COV), world.lower, world.upper)
            world.reset(q)
            if world.arm_coverage() > 0.04:
                poses.append(q)
    return np.array(poses)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=40, help="number of in-view poses")
    ap.add_argument("--seed", type=int, default=0, help="seed of the poses")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/render_resolution.json"))
    args = ap.parse_args(argv)
    poses = in_view_poses(args.poses, args.seed)
    obs, report = {}, {"seed": args.seed, "poses": args.poses, "machine": platform.platform(), "resolutions": {}}
    for res in SUPPORTED_RESOLUTIONS:
        with NaoWorld(resolution=res) as world:
            world.reset(poses[0]); world.observation()
            frames, t0 = [], time.perf_counter()
            for q in poses:
                frames.append(world.reset(q)[0])
            obs[res] = np.array(frames)
            report["resolutions"][f"{res[0]}x{res[1]}"] = {"ms_per_frame": 1e3 * (time.perf_counter() - t0) / len(poses)}
    ref = obs[(640, 480)]
    print(f"{'resolution':>10} {'ms/frame':>9} {'MAE vs 640x480':>15} {'max diff':>9}")
    for res in SUPPORTED_RESOLUTIONS:
        key = f"{res[0]}x{res[1]}"
        diff = np.abs(obs[res] - ref)
        entry = report["resolutions"][key]
        entry.update(mae_vs_native=float(diff.mean()), max_diff_vs_native=float(diff.max()))
        print(f"{key:>10} {entry['ms_per_frame']:9.2f} {entry['mae_vs_native']:15.5f} {entry['max_diff_vs_native']:9.3f}")
    atomic_text(args.out, json.dumps(report, indent=2))
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
