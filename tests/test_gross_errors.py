"""experiments/gross_errors.py: is a gross perception error the model's minimum or a search failure?"""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pixelai import FusedModel
from pixelai.constants import JOINT_NAMES

from .toy_models import LinearModel

EXPERIMENTS = str(Path(__file__).resolve().parents[1] / "experiments")


@pytest.fixture
def gross_errors(monkeypatch):
    monkeypatch.syspath_prepend(EXPERIMENTS)
    import gross_errors

    return gross_errors


def test_objective_classification_and_density_by_hand(gross_errors):
    model = LinearModel()
    truth = torch.tensor([[0.1, -0.2]], dtype=torch.float64)
    x = model(truth)
    off = truth + torch.tensor([[0.05, 0.0]], dtype=torch.float64)
    assert gross_errors.perception_objective(model, x, truth, 0.0).item() == pytest.approx(0.0, abs=1e-24)
    expected = ((model(off) - x) ** 2).sum().item()
    assert gross_errors.perception_objective(model, x, off, 0.0).item() == pytest.approx(expected, rel=1e-12)
    blurred = gross_errors.perception_objective(model, x, off, 1.0).item()
    assert 0 < blurred < expected  # the blur removes part of the residual
    fused = FusedModel([model, LinearModel(seed=3)], precisions=[1.0, 0.25], blurs=[0.0, 0.0])
    other = LinearModel(seed=3)
    by_hand = ((model(off) - x) ** 2).sum() + 0.25 * ((other(off) - x) ** 2).sum()
    assert gross_errors.perception_objective(fused, x, off, 0.0).item() == pytest.approx(by_hand.item(), rel=1e-10)

    c = 0.05
    e = (model(off) - x).flatten()
    by_hand = (c ** 2 * torch.log1p((e / c) ** 2)).sum().item()
    assert gross_errors.perception_objective(model, x, off, 0.0, c).item() == pytest.approx(by_hand, rel=1e-10)

    kinds = gross_errors.classify(np.array([1.0, 2.0, 3.0]), np.array([2.0, 1.0, 3.0]))
    assert kinds.tolist() == ["model minimum", "search failure", "search failure"]
    cores = np.array([[0.0, 0.0], [1.0, 1.0]])
    poses = np.array([[0.05, -0.05], [0.2, 0.0], [1.0, 1.09], [0.95, 1.0]])
    assert gross_errors.poses_near(cores, poses, 0.1).tolist() == [1, 2]


def test_the_weighted_objective_and_the_settled_minimum_by_hand(gross_errors):
    """An ensemble with a variance weight is scored as perception weighs it, and the settled minimum
    of a linear model is its least-squares pose from the truth."""
    from pixelai import EnsembleModel

    a, b = LinearModel(seed=0), LinearModel(seed=0)
    b.b[8:] += 0.2  # the members disagree on the last 4 pixels: V = 0.01 there
    ensemble = EnsembleModel([a, b], variance_weight=1000.0)
    truth = torch.tensor([[0.1, -0.2]], dtype=torch.float64)
    x = ensemble(truth) + 0.03
    off = truth + torch.tensor([[0.05, 0.0]], dtype=torch.float64)
    w = torch.ones(12, dtype=torch.float64)
    w[8:] = 1.0 / 11.0
    by_hand = (w * ((x - ensemble(off)) ** 2).flatten()).sum().item()
    assert gross_errors.perception_objective(ensemble, x, off, 0.0).item() == pytest.approx(by_hand, rel=1e-12)

    model = LinearModel(seed=1)
    residual = torch.linspace(-0.02, 0.03, 12, dtype=torch.float64).reshape(1, 1, 3, 4)
    settled = gross_errors.settled_minimum(model, model(truth) + residual, truth, 0.0, 20)
    expected = truth + torch.linalg.lstsq(model.A, residual.reshape(12, 1)).solution.T
    torch.testing.assert_close(settled, expected, atol=1e-9, rtol=0)
    kinds = gross_errors.classify(np.array([1.0, 2.0, 3.0]), np.array([2.0, 1.0, 1.0]), np.array([False, False, True]))
    assert kinds.tolist() == ["model minimum", "search failure", "at the minimum"]


def test_a_run_directory_end_to_end(gross_errors, tmp_path):
    pytest.importorskip("pybullet")
    from pixelai.benchmark import TrialConfig, build_trial_set

    ts = build_trial_set(TrialConfig(n_cores=2, tests_per_core=1, seed=5))
    ts.save(tmp_path / "trials.npz")
    (tmp_path / "config.json").write_text(json.dumps({"config": {"model_options": [],
                                                                 "perception_blur": [["decoder", 2.0]]}}))
    fields = ["model", "task", "level", "core", *[f"mu_{j}" for j in JOINT_NAMES], *[f"true_{j}" for j in JOINT_NAMES]]
    with open(tmp_path / "trials.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for c, shift in ((0, np.radians(15.0)), (1, 0.0)):  # one trial 15 deg off in ElbowRoll, one exact
            mu = ts.cores[c] + np.array([0.0, 0.0, 0.0, -shift])
            w.writerow({"model": "decoder", "task": "perception", "level": 1, "core": c,
                        **{f"mu_{j}": v for j, v in zip(JOINT_NAMES, mu)},
                        **{f"true_{j}": v for j, v in zip(JOINT_NAMES, ts.cores[c])}})
    np.savez(tmp_path / "poses.npz", angles=np.concatenate([ts.cores, ts.cores[:1] + 0.5]))
    assert gross_errors.main(["--results", str(tmp_path), "--levels", "1", "--datasets", str(tmp_path / "poses.npz")]) == 0
    report = json.loads((tmp_path / "gross_errors.json").read_text())
    level = report["levels"]["1"]
    assert (level["trials"], level["gross"], level["search_failure"]) == (2, 1, 1)  # the truth fits the view better
    assert level["cores"]["0"]["poses_near"] == 1 and report["blur"] == 2.0
    assert report["robust_scale"] is None and "objective_world_end" not in level["cores"]["0"]
    assert gross_errors.main(["--results", str(tmp_path), "--levels", "1", "--world"]) == 0
    core = json.loads((tmp_path / "gross_errors.json").read_text())["levels"]["1"]["cores"]["0"]
    # the world's view at the truth differs from the observation by the camera noise alone; 15 deg off it is another view
    assert core["objective_world_truth"] < 0.05 * core["objective_world_end"]
    assert (tmp_path / "gross_errors_L1.png").stat().st_size > 1000
    assert gross_errors.main(["--results", str(tmp_path), "--levels", "1", "--threshold", "1", "--settle", "20"]) == 0
    level = json.loads((tmp_path / "gross_errors.json").read_text())["levels"]["1"]
    # 15 deg off in ElbowRoll is another basin than the minimum settled from the truth, and a worse one
    assert (level["gross"], level["search_failure"], level["at_the_minimum"]) == (1, 1, 0)
    assert level["mae_deg"][3] == pytest.approx(7.5, abs=1e-3)
    settled_off = abs(level["cores"]["0"]["settled_error_deg"][3])
    assert settled_off < 5.0  # the decoder's own minimum, not the truth
    assert level["mae_search_found_deg"][3] == pytest.approx(settled_off / 2, abs=2e-3)  # the other trial is exact
    with pytest.raises(SystemExit):
        gross_errors.main(["--results", str(tmp_path / "missing")])
    with pytest.raises(SystemExit):
        gross_errors.main(["--results", str(tmp_path), "--settle", "-1"])
