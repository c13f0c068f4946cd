"""experiments/jacobian_error.py: a model's dg/dmu against the world's central differences."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

EXPERIMENTS = str(Path(__file__).resolve().parents[1] / "experiments")


def test_relative_error_and_cosine_by_hand(monkeypatch):
    monkeypatch.syspath_prepend(EXPERIMENTS)
    from jacobian_error import jacobian_error

    gen = torch.Generator().manual_seed(0)
    world = torch.randn(3, 56 * 80, 4, generator=gen, dtype=torch.float64)
    same = jacobian_error(world.clone(), world, blur=0.0)
    np.testing.assert_allclose(same["relative"], 0.0, atol=1e-12)
    np.testing.assert_allclose(same["cosine"], 1.0, atol=1e-12)
    scaled = jacobian_error(1.1 * world, world, blur=2.0)  # the blur is linear: a scale stays a scale
    np.testing.assert_allclose(scaled["relative"], 0.1, rtol=1e-9)
    np.testing.assert_allclose(scaled["cosine"], 1.0, atol=1e-12)
    turned = world.clone()
    turned[:, :, 0] = world[:, :, 1]  # an orthogonal column (to random precision): cosine near 0
    got = jacobian_error(turned, world, blur=0.0)
    assert np.abs(got["cosine"][:, 0]).max() < 0.1 and got["relative"][:, 0].min() > 1.3
    with pytest.raises(ValueError, match="one shape"):
        jacobian_error(world[:, :, :3], world, blur=0.0)
    dead = world.clone()
    dead[1, :, 2] = 0
    with pytest.raises(ValueError, match="zero column"):
        jacobian_error(world, dead, blur=0.0)


def test_the_world_jacobian_takes_the_step_it_can_at_a_limit(monkeypatch):
    """Central differences inside the limits, one-sided with the shorter divisor at a limit, both
    matching the views they difference."""
    pytest.importorskip("pybullet")
    monkeypatch.syspath_prepend(EXPERIMENTS)
    from fixed_point_shift import clean_views
    from jacobian_error import _UPPER, world_jacobian

    from pixelai.constants import NAO_GAUSSIAN_MEAN

    step = np.radians(1.0)
    core = np.array(NAO_GAUSSIAN_MEAN, dtype=np.float64)
    at_limit = core.copy()
    at_limit[1] = _UPPER[1]  # ShoulderRoll at its upper limit
    jac = world_jacobian(np.stack([core, at_limit]), step).numpy()
    up, down = at_limit.copy(), at_limit.copy()
    down[1] -= step
    expected = (clean_views(up[None]) - clean_views(down[None])).reshape(-1) / step
    np.testing.assert_allclose(jac[1, :, 1], expected, rtol=1e-6, atol=1e-6)
    assert np.abs(jac[0]).sum(axis=0).min() > 0  # every joint moves the view at the mean pose


def test_script_reports_each_models_jacobian_error_and_shift(monkeypatch, tmp_path):
    pytest.importorskip("pybullet")
    monkeypatch.syspath_prepend(EXPERIMENTS)
    from jacobian_error import main

    out = tmp_path / "jac.json"
    report = main(["--models", "silhouette", "decoder", "--cores", "3", "--jitter", "0.5", "--smooth-views", "0.25", "--out", str(out)])
    assert json.loads(out.read_text()) == report
    assert set(report["models"]) == {"silhouette", "decoder"} and report["cores"] == 3
    for entry in report["models"].values():
        rel = np.array(list(entry["relative_error"]["median"].values()))
        cos = np.array(list(entry["cosine"]["median"].values()))
        # both models tell which way each joint moves the arm (measured over 50 cores: relative
        # error 0.14-0.25, cosine above 0.97 at a 1-deg step), neither exactly
        assert (rel > 0.02).all() and (rel < 0.5).all() and (cos > 0.85).all()
        assert set(entry["mean_abs_shift_change_deg"]) == set(entry["mean_abs_shift_deg"])
        # the rasterisation's pixel steps move the fixed point, but far less than a degree
        assert 0 < max(entry["pixel_steps_shift_deg"].values()) < 1.0
    assert 0 < report["pixel_steps_mse"] < 1e-3
    with pytest.raises(SystemExit, match="model names"):
        main(["--models", "nosuch"])
    with pytest.raises(SystemExit, match="MODEL:KEY=VALUE"):
        main(["--models", "decoder", "--model-option", "silhouette:x=1"])
