"""A short training run: the loss falls, checkpoints are written, resuming is exact."""

import json

import numpy as np
import pytest
import torch

from pixelai import ConvDecoder
from pixelai.data import save_dataset
from pixelai.training import TrainConfig, train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A synthetic dataset: a dark blob whose position follows two of the joints."""
    rng = np.random.default_rng(0)
    n = 120
    angles = rng.uniform(-1, 1, size=(n, 4)).astype(np.float32)
    yy, xx = np.mgrid[0:56, 0:80]
    images = []
    for a in angles:
        cy, cx = 28 + 15 * a[0], 40 + 25 * a[1]
        blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 60.0)
        images.append(np.round((0.6 - 0.45 * blob) * 255))
    data = {"angles": angles, "images": np.array(images, np.uint8), "method": np.zeros(n, np.int8),
            "provenance": {"config": {"seed": 0}, "synthetic": True}}
    return save_dataset(data, tmp_path_factory.mktemp("data") / "toy.npz")


CFG = dict(lr=1e-3, batch_size=20, max_steps=40, eval_every=10, patience=1000, seed=3, threads=1)


def test_loss_falls_and_best_checkpoint_is_kept(dataset, tmp_path):
    summary = train(dataset, tmp_path, TrainConfig(**CFG), show_progress=False)
    hist = json.loads((tmp_path / "history.json").read_text())
    from pixelai.data import load_dataset

    images = load_dataset(dataset)["images"]
    untrained = float(((images - 0.5) ** 2).mean())  # a fresh decoder's sigmoid outputs about 0.5
    assert hist["test"][-1] < 0.5 * untrained and hist["train"][-1] < hist["train"][0]
    assert summary["best_test_mse"] == pytest.approx(min(hist["test"]))
    best = ConvDecoder.from_checkpoint(tmp_path / "best.pt")
    assert best.metadata["test_mse"] == pytest.approx(summary["best_test_mse"])
    assert (tmp_path / "loss_curve.png").stat().st_size > 0


def test_resume_gives_the_same_weights(dataset, tmp_path):
    full = tmp_path / "full"
    train(dataset, full, TrainConfig(**CFG), show_progress=False)
    part = tmp_path / "part"
    cfg = TrainConfig(**{**CFG, "max_steps": 20})
    train(dataset, part, cfg, show_progress=False)
    # Continue the interrupted run to the full length.
    train(dataset, part, TrainConfig(**CFG), show_progress=False)
    a = torch.load(full / "last.pt", weights_only=True)["model"]
    b = torch.load(part / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_another_config(dataset, tmp_path):
    train(dataset, tmp_path, TrainConfig(**{**CFG, "max_steps": 10}), show_progress=False)
    with pytest.raises(ValueError, match="same config"):
        train(dataset, tmp_path, TrainConfig(**{**CFG, "max_steps": 10, "lr": 5e-4}), show_progress=False)
    # The thread count and the step bound may change.
    train(dataset, tmp_path, TrainConfig(**{**CFG, "max_steps": 20, "threads": 2}), show_progress=False)
    assert json.loads((tmp_path / "history.json").read_text())["step"][-1] == 20


def test_init_starts_from_a_checkpoint_and_keeps_its_normalisation(dataset, tmp_path):
    first = tmp_path / "first"
    train(dataset, first, TrainConfig(**{**CFG, "max_steps": 20}), show_progress=False)
    base = ConvDecoder.from_checkpoint(first / "best.pt")
    cfg = TrainConfig(**{**CFG, "max_steps": 10, "eval_every": 10, "lr": 1e-12})  # a step too small to move it
    train(dataset, tmp_path / "tuned", cfg, show_progress=False, init=first / "best.pt")
    tuned = ConvDecoder.from_checkpoint(tmp_path / "tuned" / "best.pt")
    assert tuned.metadata["init"] == str(first / "best.pt")
    for key, value in base.state_dict().items():
        assert torch.allclose(tuned.state_dict()[key], value, atol=1e-8), key
    with pytest.raises(ValueError, match="init"):
        train(dataset, tmp_path / "tuned", cfg, show_progress=False)


def test_dropout_setting(dataset, tmp_path):
    with pytest.raises(ValueError, match="dropout"):
        TrainConfig(dropout=1.0)
    train(dataset, tmp_path, TrainConfig(**{**CFG, "max_steps": 10, "eval_every": 10, "dropout": 0.0}),
          show_progress=False)
    assert ConvDecoder.from_checkpoint(tmp_path / "best.pt").metadata["dropout"] == 0.0
    # A state written before dropout was a setting (no key) resumes as the 0.15 it was trained with.
    state = torch.load(tmp_path / "last.pt", weights_only=True)
    del state["config"]["dropout"]
    torch.save(state, tmp_path / "last.pt")
    with pytest.raises(ValueError, match="same config"):
        train(dataset, tmp_path, TrainConfig(**{**CFG, "max_steps": 20, "eval_every": 10, "dropout": 0.0}),
              show_progress=False)
    train(dataset, tmp_path, TrainConfig(**{**CFG, "max_steps": 20, "eval_every": 10}), show_progress=False)


def test_width_setting(dataset, tmp_path):
    with pytest.raises(ValueError, match="width"):
        TrainConfig(width=0)
    wide = tmp_path / "wide"
    train(dataset, wide, TrainConfig(**{**CFG, "max_steps": 10, "eval_every": 10, "width": 2}), show_progress=False)
    assert ConvDecoder.from_checkpoint(wide / "best.pt").width == 2
    with pytest.raises(ValueError, match="--width 2"):  # fine-tuning keeps the checkpoint's width
        train(dataset, tmp_path / "tune", TrainConfig(**{**CFG, "max_steps": 10, "eval_every": 10}),
              show_progress=False, init=wide / "best.pt")
    narrow = tmp_path / "narrow"
    train(dataset, narrow, TrainConfig(**{**CFG, "max_steps": 10, "eval_every": 10}), show_progress=False)
    widened = tmp_path / "widened"  # a width-1 init trained at width 2 starts from it widened
    train(dataset, widened, TrainConfig(**{**CFG, "max_steps": 10, "eval_every": 10, "width": 2}), show_progress=False,
          init=narrow / "best.pt")
    assert ConvDecoder.from_checkpoint(widened / "best.pt").width == 2
    with pytest.raises(ValueError, match="multiple"):
        train(dataset, tmp_path / "odd", TrainConfig(**{**CFG, "max_steps": 10, "eval_every": 10, "width": 3}),
              show_progress=False, init=wide / "best.pt")


def test_fourier_bands_setting(dataset, tmp_path):
    for bands in (-1, 13, True):
        with pytest.raises(ValueError, match="fourier_bands"):
            TrainConfig(fourier_bands=bands)
    for factor in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="fourier_lr_factor"):
            TrainConfig(fourier_lr_factor=factor)
    short = {**CFG, "max_steps": 10, "eval_every": 10}
    plain = tmp_path / "plain"
    train(dataset, plain, TrainConfig(**short), show_progress=False)
    tuned = tmp_path / "tuned"  # bands added to a decoder without them: it starts as the same function
    summary = train(dataset, tuned, TrainConfig(**{**short, "fourier_bands": 2, "max_steps": 1, "eval_every": 1,
                                                   "lr": 1e-12}), show_progress=False, init=plain / "best.pt")
    before = ConvDecoder.from_checkpoint(plain / "best.pt")
    after = ConvDecoder.from_checkpoint(tuned / "best.pt")
    assert after.fourier_bands == 2 and after.metadata["fourier_bands"] == 2 and summary["steps"] == 1
    mu = torch.rand(6, 4) * 2 - 1
    torch.testing.assert_close(after(mu), before(mu), rtol=0, atol=1e-5)
    fast = tmp_path / "fast"  # their own learning rate: at 1000x, one step moves them, the rest hardly
    train(dataset, fast, TrainConfig(**{**short, "fourier_bands": 2, "max_steps": 1, "eval_every": 1,
                                        "lr": 1e-7, "fourier_lr_factor": 1e3}), show_progress=False,
          init=plain / "best.pt")
    moved = ConvDecoder.from_checkpoint(fast / "best.pt")
    assert 0.5e-4 < moved.fourier.weight.abs().max() < 2e-4  # Adam's first step: about the learning rate
    assert (moved.ff_layers[0].weight - before.ff_layers[0].weight).abs().max() < 2e-7
    fresh = tmp_path / "fresh"
    train(dataset, fresh, TrainConfig(**{**short, "fourier_bands": 2}), show_progress=False)
    assert ConvDecoder.from_checkpoint(fresh / "best.pt").fourier_bands == 2
    with pytest.raises(ValueError, match="can be added, not changed"):
        train(dataset, tmp_path / "changed", TrainConfig(**{**short, "fourier_bands": 3}), show_progress=False,
              init=fresh / "best.pt")
    with pytest.raises(ValueError, match="same config"):  # a run's bands are part of what resumes
        train(dataset, fresh, TrainConfig(**{**short, "fourier_bands": 1}), show_progress=False)


def _resaved(dataset, path, **config):
    """The toy dataset saved again with other provenance settings."""
    from pixelai.data import load_dataset

    d = load_dataset(dataset)
    images = np.round(d["images"][:, 0] * 255).astype(np.uint8)
    return save_dataset({"angles": d["angles"], "images": images, "method": d["method"],
                         "provenance": {"config": {"seed": 0, **config}}}, path)


def test_several_datasets_train_as_their_concatenation(dataset, tmp_path):
    from pixelai.data import load_dataset, load_datasets

    second = _resaved(dataset, tmp_path / "second.npz", seed=5)
    both = load_datasets([dataset, second])
    one = load_dataset(dataset)
    assert len(both["angles"]) == 2 * len(one["angles"])
    np.testing.assert_array_equal(both["images"][len(one["images"]):], one["images"])
    assert [p["config"]["seed"] for p in both["provenance"]] == [0, 5]

    cfg = TrainConfig(**{**CFG, "max_steps": 10, "eval_every": 10})
    train([dataset, second], tmp_path / "run", cfg, show_progress=False)
    meta = ConvDecoder.from_checkpoint(tmp_path / "run" / "best.pt").metadata
    assert meta["dataset"] == [str(dataset), str(second)] and meta["data_seed"] == [0, 5]
    with pytest.raises(ValueError, match="same config"):  # resuming with another list of datasets
        train([second, dataset], tmp_path / "run", TrainConfig(**{**CFG, "max_steps": 20, "eval_every": 10}),
              show_progress=False)

    other = _resaved(dataset, tmp_path / "other.npz", resolution=[320, 240])
    with pytest.raises(ValueError, match="one resolution"):
        load_datasets([dataset, other])


def test_coverage_weights_follow_the_arm_share_with_a_floor():
    from pixelai.training import COVERAGE_FLOOR, coverage_weights

    images = torch.full((3, 1, 56, 80), 155 / 255)
    images[0, 0, :28] = 40 / 255  # half the frame: arm
    images[1, 0, :2, :56] = 130 / 255  # 112 pixels, 2.5 %: below the floor
    w = coverage_weights(images, 1.0)  # the third: no arm at all, the floor too
    assert w.tolist() == pytest.approx([2.0, 1 / COVERAGE_FLOOR, 1 / COVERAGE_FLOOR])
    assert coverage_weights(images, 2.0)[0].item() == pytest.approx(4.0)
    assert torch.equal(coverage_weights(images, 0.0), torch.ones(3))


def test_weighted_evaluate_is_the_weighted_mean_of_the_samples_errors():
    from pixelai.training import evaluate

    model = ConvDecoder(np.full(4, -1.0), np.full(4, 1.0)).eval()
    angles, images = torch.zeros(4, 4), torch.rand(4, 1, 56, 80)
    with torch.no_grad():
        err = (model(angles) - images).square().mean((1, 2, 3))
    weights = torch.tensor([1.0, 0.0, 3.0, 0.5])
    assert evaluate(model, angles, images, batch=3, weights=weights) == pytest.approx(
        float((err * weights).sum() / weights.sum()), rel=1e-5)
    assert evaluate(model, angles, images, batch=3) == pytest.approx(float(err.mean()), rel=1e-5)


def test_coverage_weighted_training_selects_on_the_weighted_error(dataset, tmp_path):
    cfg = TrainConfig(**{**CFG, "max_steps": 20}, coverage_weight_power=1.0)
    summary = train(dataset, tmp_path / "weighted", cfg, show_progress=False)
    hist = json.loads((tmp_path / "weighted" / "history.json").read_text())
    assert len(hist["test_objective"]) == len(hist["test"]) == 2
    assert summary["best_test_objective"] == pytest.approx(min(hist["test_objective"]))
    assert hist["step"][int(np.argmin(hist["test_objective"]))] == summary["best_step"]
    # The blob covers 9.2-9.4 % of every image, so the weights are near 1, but they do reach the gradient: the same seed without them ends elsewhere.
    plain = tmp_path / "plain"
    train(dataset, plain, TrainConfig(**{**CFG, "max_steps": 20}), show_progress=False)
    a = torch.load(tmp_path / "weighted" / "last.pt", weights_only=True)["model"]
    b = torch.load(plain / "last.pt", weights_only=True)["model"]
    assert not all(torch.equal(a[k], b[k]) for k in a)
    assert torch.load(tmp_path / "weighted" / "best.pt", weights_only=True)["metadata"]["train_config"][
        "coverage_weight_power"] == 1.0


@pytest.mark.parametrize("power", [-0.5, float("nan"), float("inf")])
def test_coverage_weight_power_out_of_range_is_refused(power):
    with pytest.raises(ValueError, match="coverage_weight_power"):
        TrainConfig(coverage_weight_power=power)


def test_blurred_loss_adds_the_blurred_residual_and_selects_on_it(dataset, tmp_path):
    """--loss-blur-weight W: each sample's error is its MSE + W x the MSE of its residual through the
    blur, in training and in the held-out objective the best checkpoint is chosen on."""
    from pixelai.image_blur import GaussianBlur
    from pixelai.training import evaluate

    model = ConvDecoder(np.full(4, -1.0), np.full(4, 1.0)).eval()
    angles, images = torch.zeros(3, 4), torch.rand(3, 1, 56, 80)
    blur = GaussianBlur(2.0)
    with torch.no_grad():
        residual = model(angles) - images
    expected = residual.square().mean() + 5.0 * blur(residual).square().mean()
    assert evaluate(model, angles, images, blur=blur, blur_weight=5.0) == pytest.approx(float(expected), rel=1e-5)
    assert blur(residual).square().mean() < 0.5 * residual.square().mean()  # the blur drops the noise's fine detail

    cfg = TrainConfig(**{**CFG, "max_steps": 20}, loss_blur_weight=5.0)
    summary = train(dataset, tmp_path / "blurred", cfg, show_progress=False)
    hist = json.loads((tmp_path / "blurred" / "history.json").read_text())
    assert len(hist["test_objective"]) == len(hist["test"]) == 2
    assert all(o > t for o, t in zip(hist["test_objective"], hist["test"]))  # the objective holds the MSE and more
    assert summary["best_test_objective"] == pytest.approx(min(hist["test_objective"]))
    assert hist["step"][int(np.argmin(hist["test_objective"]))] == summary["best_step"]
    plain = tmp_path / "plain"  # the term reaches the gradient: the same seed without it ends elsewhere
    train(dataset, plain, TrainConfig(**{**CFG, "max_steps": 20}), show_progress=False)
    a = torch.load(tmp_path / "blurred" / "last.pt", weights_only=True)["model"]
    b = torch.load(plain / "last.pt", weights_only=True)["model"]
    assert not all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="Expected to resume"):  # a run of another loss does not resume this one
        train(dataset, tmp_path / "blurred", TrainConfig(**{**CFG, "max_steps": 30}, loss_blur_weight=2.0),
              show_progress=False)


@pytest.mark.parametrize("bad", [dict(loss_blur_weight=-1.0), dict(loss_blur_weight=float("nan")),
                                 dict(loss_blur=0.0), dict(loss_blur=float("inf"))])
def test_bad_loss_blur_settings_are_refused(bad):
    with pytest.raises(ValueError, match="loss_blur"):
        TrainConfig(**bad)
