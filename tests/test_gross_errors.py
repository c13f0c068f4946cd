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
    with pytest.raises(SystemExit):
        gross_errors.main(["--results", str(tmp_path / "missing")])
