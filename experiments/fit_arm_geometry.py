"""Fit the arm's simple solids to the authors' Gazebo renders, or report the current fit.

    python experiments/fit_arm_geometry.py            # IoU of urdf/nao_left_arm.urdf vs Gazebo
    python experiments/fit_arm_geometry.py --fit      # search sizes, print a GEOMETRY to paste

The Gazebo images (../shared/reference/gazebo_cores, real NAO meshes) are thresholded at grey
100 to give the arm's silhouette; our silhouette is the world's segmentation mask at the same
joint angles. The report is the per-pose and mean IoU at 640x480.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "urdf"))

import make_nao_urdf  # noqa: E402

GAZEBO = ROOT.parent / "shared" / "reference" / "gazebo_cores"
ARM_THRESHOLD = 100

# name, (link, primitive index, field, component or None), lower, upper
PARAMS = [
    ("bicep_r", ("LBicep", 0, 3, None), 0.02, 0.045),
    ("elbow_r", ("LElbow", 0, 2, None), 0.02, 0.045),
    ("fore_r", ("LForeArm", 0, 3, None), 0.02, 0.045),
    ("fore_x1", ("LForeArm", 0, 2, 0), 0.02, 0.12),
    ("hand_x", ("l_wrist", 0, 1, 0), 0.0, 0.07),
    ("hand_y", ("l_wrist", 0, 1, 1), -0.02, 0.02),
    ("hand_z", ("l_wrist", 0, 1, 2), -0.03, 0.01),
    ("hand_a", ("l_wrist", 0, 3, 0), 0.015, 0.08),
    ("hand_b", ("l_wrist", 0, 3, 1), 0.015, 0.05),
    ("hand_c", ("l_wrist", 0, 3, 2), 0.015, 0.05),
    ("thumb_r", ("l_wrist", 1, 3, None), 0.005, 0.02),
]


def gazebo_set(resolution):
    import cv2

    angles = np.loadtxt(GAZEBO / "angles.csv", delimiter=",", ndmin=2)
    masks = []
    for i in range(len(angles)):
        gray = cv2.imread(str(GAZEBO / f"core{i}.png"), cv2.IMREAD_GRAYSCALE)
        masks.append(cv2.resize(gray, resolution, interpolation=cv2.INTER_AREA) < ARM_THRESHOLD)
    return angles, masks


def mean_iou(resolution=(640, 480), verbose=False):
    from renderers.nao_world import NaoWorld

    angles, masks = gazebo_set(resolution)
    ious = []
    with NaoWorld(resolution=resolution) as world:
        for i, (q, gm) in enumerate(zip(angles, masks)):
            world.reset(q)
            m = world.segmentation()
            ious.append((m & gm).sum() / max((m | gm).sum(), 1))
            if verbose:
                print(f"core{i}: IoU {ious[-1]:.3f}  (ours covers {m.mean():.1%}, Gazebo {gm.mean():.1%})")
    return float(np.mean(ious)), ious


def _geometry(x):
    geo = {k: [list(map(lambda v: list(v) if isinstance(v, tuple) else v, prim)) for prim in prims]
           for k, prims in make_nao_urdf.GEOMETRY.items()}
    for (_, (link, idx, field, comp), _, _), value in zip(PARAMS, x):
        if comp is None:
            geo[link][idx][field] = float(value)
        else:
            geo[link][idx][field][comp] = float(value)
    return geo


def fit(iterations: int, seed: int):
    from scipy.optimize import minimize

    tmp = Path(tempfile.mkdtemp()) / "nao.urdf"
    (tmp.parent / "meshes").symlink_to(ROOT / "urdf" / "meshes")
    os.environ["PIXELAI_URDF"] = str(tmp)
    lo = np.array([p[2] for p in PARAMS])
    hi = np.array([p[3] for p in PARAMS])
    x0 = []
    for _, (link, idx, field, comp), _, _ in PARAMS:
        v = make_nao_urdf.GEOMETRY[link][idx][field]
        x0.append(v if comp is None else v[comp])
    x0 = np.clip(np.array(x0), lo, hi)

    def loss(x):
        make_nao_urdf.write_urdf(tmp, _geometry(np.clip(x, lo, hi)))
        return -mean_iou((160, 120))[0]

    print("start IoU", -loss(x0))
    res = minimize(loss, x0, method="Nelder-Mead",
                   options={"maxiter": iterations, "initial_simplex": None, "xatol": 1e-4, "fatol": 1e-4})
    x = np.clip(res.x, lo, hi)
    print("fitted IoU (160x120)", -loss(x))
    for (name, *_), v in zip(PARAMS, x):
        print(f"{name} = {v:.4f}")
    print(_geometry(x))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fit", action="store_true", help="search the sizes instead of reporting")
    ap.add_argument("--iterations", type=int, default=400, help="Nelder-Mead iterations for --fit")
    ap.add_argument("--seed", type=int, default=0, help="seed (recorded; the search is deterministic)")
    args = ap.parse_args(argv)
    if not GAZEBO.is_dir():
        sys.exit(f"Expected the Gazebo samples at {GAZEBO}; got no such folder")
    if args.fit:
        fit(args.iterations, args.seed)
    else:
        miou, _ = mean_iou(verbose=True)
        print(f"mean IoU {miou:.3f}")


if __name__ == "__main__":
    main()
