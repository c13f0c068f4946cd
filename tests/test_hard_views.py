"""Hard views: scored by the decoder's fixed-point shift, the top share kept with its provenance."""

import numpy as np
import pytest
import torch

from pixelai import ConvDecoder
from pixelai.cli import main
from pixelai.constants import JOINT_LIMITS, JOINT_NAMES
from pixelai.data import load_dataset
from pixelai.fixed_point_loss import fixed_point_shift
from pixelai.hard_views import fixed_point_scores, select_hard_views

from .test_training import dataset  # noqa: F401  (the synthetic blob dataset fixture)
from .toy_models import LinearModel

JMIN = [JOINT_LIMITS[n][0] for n in JOINT_NAMES]
JMAX = [JOINT_LIMITS[n][1] for n in JOINT_NAMES]


def _decoder(seed=0):
    torch.manual_seed(seed)
    return ConvDecoder(JMIN, JMAX).eval()


def test_scores_are_the_summed_fixed_point_shift_in_degrees(dataset):  # noqa: F811
    data = load_dataset(dataset)
    model = _decoder()
    angles, images = data["angles"][:7], data["images"][:7]
    scores = fixed_point_scores(model, angles, images, blur=2.0, batch=3, show_progress=False)
    g, jac = model.jacobian(torch.as_tensor(angles))
    x = torch.as_tensor(images, dtype=torch.float64)
    delta = fixed_point_shift(jac.double(), x - g.double().reshape(x.shape), blur=2.0)
    expected = np.degrees(delta.abs().sum(1).numpy())
    np.testing.assert_allclose(scores, expected, rtol=1e-6)  # float32 Jacobians of other batch sizes
    assert np.ptp(scores) > 0.1 * scores.mean()  # the samples do differ, so an ordering means something
    with pytest.raises(ValueError, match="Expected angles"):
        fixed_point_scores(model, angles, images[:6], show_progress=False)
    with pytest.raises(ValueError, match="batch"):
        fixed_point_scores(model, angles, images, batch=0, show_progress=False)


def test_a_view_moved_along_the_jacobian_scores_its_offset():
    model = LinearModel(image_shape=(8, 10))  # no jacobian of its own: forward-mode AD
    q = np.array([[0.1, -0.2], [0.0, 0.1], [-0.1, 0.05]])
    offsets = np.radians([[0.5, -1.0], [2.0, 0.0], [-0.25, 0.25]])
    images = model(torch.as_tensor(q + offsets)).numpy()  # the view of q + offset, exact for a linear g
    scores = fixed_point_scores(model, q, images, blur=0.0, show_progress=False)
    # Levenberg-Marquardt damping 1e-3 of the diagonal shortens the step by about 0.1 %
    np.testing.assert_allclose(scores, np.degrees(np.abs(offsets).sum(1)), rtol=3e-3)
    with pytest.raises(ValueError, match="model's 80 pixels"):
        fixed_point_scores(model, q, images[:, :, :4], show_progress=False)


def test_selection_keeps_the_top_share_in_order(dataset):  # noqa: F811
    data = load_dataset(dataset)
    n = len(data["angles"])
    scores = np.arange(n, dtype=np.float64)[::-1].copy()  # the first samples score highest
    scores[5] = 1e6
    subset = select_hard_views(data, scores, fraction=0.1, selection={"checkpoint": "x.pt"})
    keep = int(round(0.1 * n))
    expected = np.sort(np.r_[5, np.setdiff1d(np.arange(keep), [5])[:keep - 1]])
    np.testing.assert_array_equal(subset["angles"], data["angles"][expected])
    np.testing.assert_array_equal(subset["images"], np.round(data["images"][expected, 0] * 255).astype(np.uint8))
    sel = subset["provenance"]["selection"]
    assert sel["checkpoint"] == "x.pt" and sel["kept"] == keep and sel["pool"] == n
    assert sel["threshold_score_deg"] == scores[expected].min()
    assert subset["provenance"]["config"] == data["provenance"]["config"]  # the source's seed stays known
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="fraction"):
            select_hard_views(data, scores, fraction=bad, selection={})
    with pytest.raises(ValueError, match="finite scores"):
        select_hard_views(data, np.r_[scores[:-1], np.nan], fraction=0.5, selection={})
    with pytest.raises(ValueError, match="shape"):
        select_hard_views(data, scores[:-1], fraction=0.5, selection={})


def test_command_writes_a_trainable_subset(dataset, tmp_path, capsys):  # noqa: F811
    ckpt = _decoder(1).save(tmp_path / "d.pt")
    out = tmp_path / "hard.npz"
    assert main(["select-views", "--dataset", str(dataset), "--checkpoint", str(ckpt), "--fraction", "0.25",
                 "--batch", "50", "--out", str(out), "--quiet"]) == 0
    assert "saved the 30 of 120 samples" in capsys.readouterr().out
    subset, pool = load_dataset(out), load_dataset(dataset)
    scores = fixed_point_scores(_decoder(1), pool["angles"], pool["images"], show_progress=False)
    assert np.isin(subset["angles"], pool["angles"][np.argsort(-scores)[:30]]).all()
    sel = subset["provenance"]["selection"]
    assert sel["blur"] == 2.0 and len(sel["checkpoint_sha256"]) == 64
    assert sel["mean_score_deg"]["kept"] > sel["mean_score_deg"]["pool"]
    with pytest.raises(SystemExit):  # refused before the views are scored
        main(["select-views", "--dataset", str(dataset), "--checkpoint", str(ckpt), "--fraction", "1.5",
              "--out", str(tmp_path / "no.npz")])
    assert "Expected 0 < fraction <= 1" in capsys.readouterr().err and not (tmp_path / "no.npz").exists()


def test_the_command_line_says_what_is_wrong_without_a_traceback(tmp_path, monkeypatch):
    (tmp_path / "notes.txt").write_text("not a checkpoint\n")
    args = ["select-views", "--dataset", str(tmp_path / "none.npz"), "--checkpoint", str(tmp_path / "notes.txt"),
            "--fraction", "0.25", "--out", str(tmp_path / "out.npz")]
    with pytest.raises(SystemExit, match="^error: "):
        main(args)
    monkeypatch.setenv("PIXELAI_TRACEBACK", "1")
    with pytest.raises((ValueError, FileNotFoundError)):
        main(args)
