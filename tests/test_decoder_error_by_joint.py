"""experiments/decoder_error_by_joint.py: a decoder's per-image error by bins of one joint."""

import math
from pathlib import Path

import numpy as np
import pytest

from pixelai.conv_decoder import SHIPPED_CHECKPOINTS
from pixelai.data import DatasetConfig, make_dataset, save_dataset

EXPERIMENTS = str(Path(__file__).resolve().parents[1] / "experiments")


def test_bins_take_the_mean_of_their_views_and_leave_empty_ones_nan(monkeypatch):
    monkeypatch.syspath_prepend(EXPERIMENTS)
    from decoder_error_by_joint import by_bins

    rows = by_bins(np.array([-1.5, -0.9, -0.85, 0.3]), np.array([4.0, 1.0, 3.0, 10.0]), [-2.0, -1.0, -0.5, 0.0, 1.0])
    assert [r[:3] for r in rows] == [(-2.0, -1.0, 1), (-1.0, -0.5, 2), (-0.5, 0.0, 0), (0.0, 1.0, 1)]
    assert rows[0][3] == 4.0 and rows[1][3] == 2.0 and math.isnan(rows[2][3]) and rows[3][3] == 10.0


def test_the_report_covers_every_view_once(monkeypatch, tmp_path):
    pytest.importorskip("pybullet")
    monkeypatch.syspath_prepend(EXPERIMENTS)
    from decoder_error_by_joint import main

    data = make_dataset(DatasetConfig(samples=12, seed=3, uniform_fraction=0.0, operator_fraction=0.0,
                                      gaussian="authors"), show_progress=False)
    path = save_dataset(data, tmp_path / "views.npz")
    report = main([str(SHIPPED_CHECKPOINTS[1]), "--dataset", str(path), "--edges", "-2.09", "0", "2.09"])
    entry = report[str(SHIPPED_CHECKPOINTS[1])]
    assert sum(n for _, _, n, _ in entry["bins"]) == 12
    weighted = sum(n * e for _, _, n, e in entry["bins"] if n) / 12
    assert weighted == pytest.approx(entry["mean"], rel=1e-5) and 0 < entry["mean"] < 0.01
    with pytest.raises(SystemExit):
        main([str(SHIPPED_CHECKPOINTS[1]), "--dataset", str(path), "--edges", "1", "0"])
