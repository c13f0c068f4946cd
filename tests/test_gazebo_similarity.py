"""Our simulated arm covers the same part of the image as the authors' Gazebo NAO."""

import numpy as np
import pytest

pytest.importorskip("pybullet")


def test_gazebo_cores_silhouette_iou(shared_dir):
    import cv2

    from renderers.nao_world import NaoWorld

    ref = shared_dir / "reference" / "gazebo_cores"
    angles = np.loadtxt(ref / "angles.csv", delimiter=",", ndmin=2)
    ious = []
    with NaoWorld(resolution=(640, 480)) as world:
        for i, q in enumerate(angles):
            world.reset(q)
            ours = world.segmentation()
            gazebo = cv2.imread(str(ref / f"core{i}.png"), cv2.IMREAD_GRAYSCALE) < 100
            assert ours.any(), f"core{i}: the arm is not in view"
            ious.append((ours & gazebo).sum() / (ours | gazebo).sum())
    assert min(ious) > 0.8 and np.mean(ious) >= 0.85, ious
