from pathlib import Path

import numpy as np
import pytest
import torch

# Small-batch tests run on one thread: on a 2-core machine shared with another job, torch's
# second thread makes them many times slower, and no result depends on it.
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


@pytest.fixture
def shared_dir() -> Path:
    """../shared beside the checkout (paper, reference images); tests skip without it."""
    if not (SHARED / "reference").is_dir():
        pytest.skip(f"needs the shared reference folder at {SHARED}")
    return SHARED


@pytest.fixture
def world():
    pytest.importorskip("pybullet")
    from renderers.nao_world import NaoWorld

    with NaoWorld() as w:
        yield w


@pytest.fixture
def in_view_poses():
    """A few fixed poses near the centre of the authors' Gaussian."""
    return np.array([
        [0.54229, -0.003462, 0.13411, -0.70217],
        [0.8601, 0.1253, -0.6857, -0.9896],
        [0.2694, 0.1375, 0.7745, -0.9575],
        [0.3274, -0.1578, 0.9342, -0.7096],
    ])
