"""The fixed-point shift is where perception settles, and its penalty trains a decoder."""

import json
import math

import numpy as np
import pytest
import torch

from pixelai import ConvDecoder, InferenceParams, perceive
from pixelai.fixed_point_loss import fixed_point_penalty, fixed_point_shift, settle, settled_shift
from pixelai.free_energy import jacobian_forward, jacobian_gradient
from pixelai.training import TrainConfig, train

from .test_training import CFG, dataset  # noqa: F401  (the synthetic blob dataset fixture)
from .toy_models import LinearModel, SmoothModel

PARAMS = InferenceParams(sigma_v=1e-2, dt=0.1, k=1.0)


@pytest.mark.parametrize("blur", [0.0, 0.8])
def test_shift_is_the_linear_models_perception_fixed_point(blur):
    model = LinearModel()
    q = torch.tensor([[0.2, -0.1]], dtype=torch.float64)
    residual = 0.02 * torch.linspace(-1, 1, 12, dtype=torch.float64).reshape(1, 1, 3, 4) ** 2
    jac = jacobian_forward(model, q)[1]
    delta = fixed_point_shift(jac, residual, blur=blur, damping=0.0)
    assert delta.abs().max() > 1e-3  # the residual does move the minimum
    res = perceive(model, model(q) + residual, q, PARAMS, 60, clamp_to_limits=False, method="newton",
                   error_blur=blur)
    torch.testing.assert_close(res.mu - q, delta, rtol=0, atol=1e-8)


def test_shift_predicts_a_nonlinear_models_fixed_point_to_first_order():
    model = SmoothModel()
    q = torch.tensor([[0.1, 0.15]], dtype=torch.float64)
    gen = torch.Generator().manual_seed(4)
    direction = torch.randn(1, 1, 4, 5, generator=gen, dtype=torch.float64)
    jac = jacobian_forward(model, q)[1]
    misfits = []
    for size in (1e-2, 2e-3):  # the misfit is second order: relative to the shift, it shrinks with the residual
        residual = size * direction
        res = perceive(model, model(q) + residual, q, PARAMS, 80, clamp_to_limits=False, method="newton")
        delta = fixed_point_shift(jac, residual, damping=0.0)
        misfits.append(float((res.mu - q - delta).norm() / delta.norm()))
    assert misfits[0] < 5e-3 and misfits[1] < misfits[0] / 3, misfits


def test_shift_checks_shapes_and_is_differentiable():
    jac = torch.randn(2, 12, 2, dtype=torch.float64)
    residual = torch.randn(2, 1, 3, 4, dtype=torch.float64, requires_grad=True)
    fixed_point_penalty(fixed_point_shift(jac, residual), 0.1).backward()
    assert residual.grad is not None and residual.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="Expected jac"):
        fixed_point_shift(jac, residual[:, :, :2])
    with pytest.raises(ValueError, match="blur >= 0"):
        fixed_point_shift(jac, residual, blur=-1.0)
    with pytest.raises(ValueError, match="one dtype"):
        fixed_point_shift(jac.float(), residual)


def _blurred_error(model, mu, images, blur):
    from pixelai.image_blur import GaussianBlur

    residual = images - model(mu)
    return ((GaussianBlur(blur)(residual) if blur else residual) ** 2).flatten(1).sum(1)


@pytest.mark.parametrize("blur", [0.0, 0.8])
def test_settle_reaches_the_linear_models_least_squares_minimum(blur):
    model = LinearModel()
    q = torch.tensor([[0.2, -0.1], [0.0, 0.1]], dtype=torch.float64)
    residual = 0.02 * torch.linspace(-1, 1, 24, dtype=torch.float64).reshape(2, 1, 3, 4) ** 2
    images = model(q) + residual
    mu, jac = settle(lambda m: jacobian_forward(model, m), q, images, steps=6, blur=blur)
    jac_q = jacobian_forward(model, q)[1]
    torch.testing.assert_close(mu - q, fixed_point_shift(jac_q, residual, blur=blur, damping=0.0), rtol=0, atol=1e-9)
    torch.testing.assert_close(jac, jac_q)
    assert (mu - q).abs().max() > 1e-3


def test_settle_ends_at_a_minimum_of_a_nonlinear_model():
    model = SmoothModel(w_scale=4.0)
    q = torch.tensor([[0.1, 0.15], [-0.2, 0.05], [0.25, -0.2]], dtype=torch.float64)
    images = model(q + torch.tensor([[0.8, -0.8]], dtype=torch.float64)) + 0.03
    jacobian = lambda m: jacobian_forward(model, m)  # noqa: E731
    errors = [_blurred_error(model, settle(jacobian, q, images, steps=k)[0], images, 0.0) for k in (0, 1, 2, 4, 8)]
    for before, after in zip(errors, errors[1:]):
        assert (after <= before).all()
    mu, jac = settle(jacobian, q, images, steps=40)
    grad = jacobian_gradient(jac, images - model(mu))
    grad0 = jacobian_gradient(jacobian(q)[1], images - model(q))
    assert (grad.norm(dim=1) < 1e-6 * grad0.norm(dim=1)).all()  # J^T r = 0: a stationary point
    with pytest.raises(ValueError, match="steps an int >= 0"):
        settle(jacobian, q, images, steps=-1)


def test_settle_undoes_a_step_that_raises_the_error_and_damps_the_next():
    model = SmoothModel()
    q = torch.tensor([[0.1, 0.15], [-0.2, 0.05]], dtype=torch.float64)
    images = model(q + 0.1) + 0.01

    def too_flat(mu):  # a Jacobian 10x too small: every full Gauss-Newton step is 10x too long
        g, jac = jacobian_forward(model, mu)
        return g, 0.1 * jac

    torch.testing.assert_close(settle(too_flat, q, images, steps=1)[0], q)  # undone
    errors = [_blurred_error(model, settle(too_flat, q, images, steps=k)[0], images, 0.0) for k in (0, 4, 8, 30)]
    for before, after in zip(errors, errors[1:]):
        assert (after <= before).all()
    assert (errors[-1] < 0.5 * errors[0]).all()  # the damped steps, shorter, go downhill


def test_settled_shift_has_the_implicit_function_gradient_of_the_minimum():
    model = SmoothModel(trainable=True)
    q = torch.tensor([[0.1, 0.15], [-0.2, 0.05]], dtype=torch.float64)
    with torch.no_grad():  # a view of a pose near q, a little off the model: a small residual at the minimum
        images = model(q + torch.tensor([[0.02, -0.03]], dtype=torch.float64)) + 1e-4 * torch.linspace(
            -1, 1, 20, dtype=torch.float64).reshape(1, 1, 4, 5)
    weights = torch.tensor([[1.0, -2.0], [0.5, 1.5]], dtype=torch.float64)

    def settled():
        return settled_shift(lambda m: jacobian_forward(model, m), model, q, images, steps=30, blur=0.8,
                             damping=1e-8)  # no damping's bias in the gradient

    delta = settled()
    with torch.no_grad():
        mu = settle(lambda m: jacobian_forward(model, m), q, images, steps=30, blur=0.8, damping=1e-8)[0]
    torch.testing.assert_close(delta.detach(), mu - q)  # the value is where settle stopped
    (delta * weights).sum().backward()
    direction = torch.randn(model.W.shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    analytic = float((model.W.grad * direction).sum())
    h, moved = 1e-5, []
    for sign in (1, -1):
        with torch.no_grad():
            model.W += sign * h * direction
            moved.append(float((settled() * weights).sum()))
            model.W -= sign * h * direction
    numeric = (moved[0] - moved[1]) / (2 * h)
    assert abs(numeric) > 1e-3 and analytic == pytest.approx(numeric, rel=1e-3)


def test_settled_shift_with_no_steps_is_the_linearised_shift():
    model = SmoothModel(trainable=True)
    q = torch.tensor([[0.1, 0.15]], dtype=torch.float64)
    images = (model(q) + 0.01).detach()
    delta = settled_shift(lambda m: jacobian_forward(model, m), model, q, images, steps=0)
    jac = jacobian_forward(model, q)[1]
    torch.testing.assert_close(delta.detach(), fixed_point_shift(jac, (images - model(q)).detach()))
    assert delta.requires_grad


def test_penalty_is_quadratic_below_its_scale_and_linear_above():
    small = torch.tensor([[1e-4, 0.0]], dtype=torch.float64)
    assert fixed_point_penalty(small, 0.1).item() == pytest.approx(0.5e-8, rel=1e-4)
    big = torch.tensor([[30.0, 40.0]], dtype=torch.float64)  # ||delta|| = 50
    assert fixed_point_penalty(big, 0.1).item() == pytest.approx(0.1 * 50 - 0.01, rel=1e-3)
    with pytest.raises(ValueError, match="scale > 0"):
        fixed_point_penalty(small, 0.0)


def test_training_with_the_penalty_records_it_and_selects_on_it(dataset, tmp_path):  # noqa: F811
    cfg = TrainConfig(**{**CFG, "max_steps": 20}, fixed_point_weight=0.5, fixed_point_batch=8, fixed_point_blur=1.0)
    summary = train(dataset, tmp_path, cfg, show_progress=False)
    hist = json.loads((tmp_path / "history.json").read_text())
    assert len(hist["test_shift_deg"]) == len(hist["step"]) == 2 and len(hist["test_shift_deg"][0]) == 4
    objective = np.array(hist["test"]) < np.array(hist["test_objective"])  # the penalty adds to the MSE
    assert objective.all() and summary["best_test_objective"] == pytest.approx(min(hist["test_objective"]))
    assert hist["step"][int(np.argmin(hist["test_objective"]))] == summary["best_step"]
    assert summary["best_test_mse"] == pytest.approx(hist["test"][hist["step"].index(summary["best_step"])])
    best = torch.load(tmp_path / "best.pt", weights_only=True)["metadata"]
    assert best["test_objective"] == pytest.approx(summary["best_test_objective"])
    assert best["train_config"]["fixed_point_weight"] == 0.5


def test_training_on_the_settled_minimum(dataset, tmp_path):  # noqa: F811
    from pixelai.data import load_dataset
    from pixelai.training import _fixed_point_loss

    cfg = TrainConfig(**{**CFG, "max_steps": 20}, fixed_point_weight=0.5, fixed_point_batch=8, fixed_point_steps=3)
    train(dataset, tmp_path, cfg, show_progress=False)
    hist = json.loads((tmp_path / "history.json").read_text())
    assert len(hist["test_shift_deg"]) == 2
    model = ConvDecoder.from_checkpoint(tmp_path / "best.pt")
    assert torch.load(tmp_path / "best.pt", weights_only=True)["metadata"]["train_config"]["fixed_point_steps"] == 3
    data = load_dataset(dataset)
    angles, images = torch.as_tensor(data["angles"][:6]), torch.as_tensor(data["images"][:6])
    _, delta = _fixed_point_loss(model, angles, images, cfg)
    with torch.no_grad():
        mu = settle(model.eval().jacobian, angles, images, steps=3, blur=cfg.fixed_point_blur)[0]
    torch.testing.assert_close(delta.detach(), mu - angles)
    linear = _fixed_point_loss(model, angles, images, TrainConfig(fixed_point_weight=0.5))[1]
    assert not torch.allclose(delta, linear)


def test_penalty_reaches_the_weights_and_leaves_the_mode(dataset):  # noqa: F811
    from pixelai.data import load_dataset
    from pixelai.training import _fixed_point_loss

    data = load_dataset(dataset)
    angles, images = torch.as_tensor(data["angles"][:6]), torch.as_tensor(data["images"][:6])
    model = ConvDecoder(angles.min(0).values.numpy() - 0.1, angles.max(0).values.numpy() + 0.1, dropout=0.3).train()
    cfg = TrainConfig(fixed_point_weight=1.0)
    pen, delta = _fixed_point_loss(model, angles, images, cfg)
    assert model.training and delta.shape == (6, 4)
    pen.backward()
    assert sum(float(p.grad.abs().sum()) for p in model.parameters() if p.grad is not None) > 0
    again, _ = _fixed_point_loss(model, angles, images, cfg)  # eval mode inside: dropout does not enter
    assert again.item() == pytest.approx(pen.item(), rel=1e-6)


@pytest.mark.parametrize("bad", [dict(fixed_point_weight=-1.0), dict(fixed_point_weight=float("inf")),
                                 dict(fixed_point_scale_deg=0.0), dict(fixed_point_scale_deg=float("inf")),
                                 dict(fixed_point_blur=float("nan")), dict(fixed_point_batch=0),
                                 dict(fixed_point_batch=8.5), dict(fixed_point_weight=0.1, fixed_point_batch=300),
                                 dict(fixed_point_steps=-1), dict(fixed_point_steps=2.5)])
def test_bad_fixed_point_settings_are_refused(bad):
    with pytest.raises(ValueError, match="fixed_point"):
        TrainConfig(**bad)


def test_fixed_point_shift_script_reports_the_shift_at_each_core(monkeypatch, tmp_path):
    from pathlib import Path

    from pixelai.constants import NAO_GAUSSIAN_MEAN
    from pixelai.conv_decoder import SHIPPED_CHECKPOINT, ConvDecoder

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from fixed_point_shift import core_shifts, main

    model = ConvDecoder.from_checkpoint(SHIPPED_CHECKPOINT)
    cores = torch.tensor([NAO_GAUSSIAN_MEAN, [0.3, 0.1, 0.2, -0.8]], dtype=torch.float32)
    with torch.no_grad():  # the views of poses 2 deg off on every joint
        views = model(cores + math.radians(2.0)).numpy()
        exact = model(cores).numpy()
    g, jac = model.jacobian(cores)
    residual = torch.as_tensor(views, dtype=torch.float64) - g.double().reshape(views.shape)
    expected = np.degrees(fixed_point_shift(jac.double(), residual, blur=2.0).numpy())
    got = core_shifts(SHIPPED_CHECKPOINT, cores.numpy(), views, 2.0)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)
    assert np.abs(got).max() > 0.1  # (the decoder is not linear over 2 deg, so not exactly 2)
    assert np.abs(core_shifts(SHIPPED_CHECKPOINT, cores.numpy(), exact, 2.0)).max() < 1e-3  # its own view: none
    np.savez(tmp_path / "trials.npz", cores=cores.numpy(), core_images=views)
    report = main([str(SHIPPED_CHECKPOINT), "--trials", str(tmp_path), "--out", str(tmp_path / "shift.json")])
    np.testing.assert_allclose(list(report["checkpoints"][str(SHIPPED_CHECKPOINT)].values()),
                               np.abs(got).mean(axis=0), atol=6e-4)  # rounded to 1e-3 deg
    assert json.loads((tmp_path / "shift.json").read_text()) == report
    settled = core_shifts(SHIPPED_CHECKPOINT, cores.numpy(), views, 2.0, steps=20)
    np.testing.assert_allclose(settled, 2.0, atol=0.02)  # the minimum itself: the pose the views are of
    report = main([str(SHIPPED_CHECKPOINT), "--trials", str(tmp_path), "--steps", "20"])
    assert report["steps"] == 20
    np.testing.assert_allclose(list(report["checkpoints"][str(SHIPPED_CHECKPOINT)].values()), 2.0, atol=0.02)
    with pytest.raises(SystemExit):
        main([str(SHIPPED_CHECKPOINT), "--trials", str(tmp_path / "none")])
    with pytest.raises(SystemExit):  # the noise split is of the linearised shift, linear in the residual
        main([str(SHIPPED_CHECKPOINT), "--trials", str(tmp_path), "--steps", "5", "--noise-split"])


def test_fixed_point_shift_script_over_trial_seeds(monkeypatch, tmp_path):
    """--seeds builds each seed's benchmark cores and reports the shift there, per seed and over them."""
    from pathlib import Path

    pytest.importorskip("pybullet")
    from pixelai.benchmark.trials import TrialConfig, build_trial_set
    from pixelai.conv_decoder import SHIPPED_CHECKPOINT

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from fixed_point_shift import core_shifts, main

    report = main([str(SHIPPED_CHECKPOINT), "--seeds", "3", "4", "--out", str(tmp_path / "seeds.json")])
    entry = report["checkpoints"][str(SHIPPED_CHECKPOINT)]
    for seed in (3, 4):
        ts = build_trial_set(TrialConfig(seed=seed))  # the benchmark's own trial set of that seed
        expected = np.abs(core_shifts(SHIPPED_CHECKPOINT, ts.cores, ts.core_images, 2.0)).mean(axis=0)
        np.testing.assert_allclose(entry["per_seed"][str(seed)], expected, atol=6e-4)
    rows = np.array(list(entry["per_seed"].values()))
    np.testing.assert_allclose(list(entry["mean"].values()), rows.mean(axis=0), atol=1e-3)
    assert list(entry["max"].values()) == rows.max(axis=0).tolist()
    assert json.loads((tmp_path / "seeds.json").read_text()) == report
    with pytest.raises(SystemExit):  # --results belongs to one run's trial set
        main([str(SHIPPED_CHECKPOINT), "--seeds", "3", "--results", str(tmp_path)])



def test_fixed_point_shift_script_lists_the_cores_of_the_largest_shift(monkeypatch, tmp_path):
    from pathlib import Path

    pytest.importorskip("pybullet")
    from pixelai.conv_decoder import SHIPPED_CHECKPOINT, ConvDecoder
    from renderers.nao_world import NaoWorld

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from fixed_point_shift import core_shifts, main

    cores = np.array([[0.3, 0.1, 0.2, -0.8], [0.54, 0.0, 0.13, -0.7], [0.6, 0.2, -0.3, -0.5]], np.float32)
    offsets = np.radians([[1.0, 1.0, 1.0, 1.0], [3.0, -3.0, 3.0, -3.0], [0.0, 0.0, 0.0, 0.0]]).astype(np.float32)
    with torch.no_grad():  # views of poses off by 1, 3 and 0 deg
        views = ConvDecoder.from_checkpoint(SHIPPED_CHECKPOINT)(torch.as_tensor(cores + offsets)).numpy()
    np.savez(tmp_path / "trials.npz", cores=cores, core_images=views)
    got = np.abs(core_shifts(SHIPPED_CHECKPOINT, cores, views, 2.0))
    report = main([str(SHIPPED_CHECKPOINT), "--trials", str(tmp_path), "--worst", "2"])
    order = np.argsort(-got.sum(axis=1))[:2]
    assert [row["core"] for row in report["worst"]] == order.tolist() and order[0] == 1
    for row in report["worst"]:
        c = row["core"]
        np.testing.assert_allclose(list(row["share"].values()), got[c] / got.sum(axis=0), atol=6e-4)
        with NaoWorld() as world:
            world.reset(cores[c].astype(np.float64))
            assert row["coverage"] == pytest.approx(world.arm_coverage(), abs=1e-4)
    for bad in (["--worst", "-1"], ["--worst", "1", "--seeds", "3"]):
        with pytest.raises(SystemExit):
            main([str(SHIPPED_CHECKPOINT), *(["--trials", str(tmp_path)] if "--seeds" not in bad else []), *bad])


def test_fixed_point_shift_script_splits_the_shift_into_decoder_and_noise(monkeypatch, tmp_path):
    """--noise-split: the decoder's part is the shift at the noise-free view, the rest the noise's."""
    from pathlib import Path

    pytest.importorskip("pybullet")
    from pixelai.conv_decoder import SHIPPED_CHECKPOINT
    from renderers.nao_world import NaoWorld

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from fixed_point_shift import clean_views, core_shifts, main

    cores = np.array([[0.3, 0.1, 0.2, -0.8], [0.54, 0.0, 0.13, -0.7]])
    with NaoWorld(noise_std=0.05, seed=1) as world:  # strong noise, so that its part is plain to see
        views = np.array([world.reset(q) for q in cores], dtype=np.float32)
    clean = clean_views(cores)
    assert 0.01 < np.abs(views - clean).mean() < 0.05
    np.savez(tmp_path / "trials.npz", cores=cores, core_images=views)
    report = main([str(SHIPPED_CHECKPOINT), "--trials", str(tmp_path), "--noise-split"])
    split = report["split"][str(SHIPPED_CHECKPOINT)]
    decoder = core_shifts(SHIPPED_CHECKPOINT, cores, clean, 2.0)
    noise = core_shifts(SHIPPED_CHECKPOINT, cores, views, 2.0) - decoder
    np.testing.assert_allclose(list(split["decoder"].values()), np.abs(decoder).mean(axis=0), atol=6e-4)
    np.testing.assert_allclose(list(split["noise"].values()), np.abs(noise).mean(axis=0), atol=6e-4)
    assert max(split["noise"].values()) > 0.01
    np.savez(tmp_path / "trials.npz", cores=cores, core_images=clean)  # noise-free views: no noise part
    report = main([str(SHIPPED_CHECKPOINT), "--trials", str(tmp_path), "--noise-split"])
    assert max(report["split"][str(SHIPPED_CHECKPOINT)]["noise"].values()) == 0.0


def test_fixed_point_shift_script_takes_an_ensemble_of_decoders(monkeypatch, tmp_path):
    """'W*A+B' names pixelai.EnsembleModel of the two decoders: its shift is that of the weighted mean of
    their predictions and Jacobians."""
    from pathlib import Path

    from pixelai.conv_decoder import SHIPPED_CHECKPOINTS, ConvDecoder

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from fixed_point_shift import core_shifts, main

    narrow, wide = (ConvDecoder.from_checkpoint(SHIPPED_CHECKPOINTS[w]).eval() for w in (1, 2))
    cores = torch.tensor([[0.3, 0.1, 0.2, -0.8], [0.54, 0.0, 0.13, -0.7]])
    with torch.no_grad():
        views = narrow(cores + math.radians(2.0)).numpy()
    (g1, j1), (g2, j2) = narrow.jacobian(cores), wide.jacobian(cores)
    g, jac = (2 * g1.double() + g2.double()) / 3, (2 * j1.double() + j2.double()) / 3
    expected = np.degrees(fixed_point_shift(jac, torch.as_tensor(views, dtype=torch.float64) - g.reshape(views.shape),
                                            blur=2.0).numpy())
    spec = f"2*{SHIPPED_CHECKPOINTS[1]}+{SHIPPED_CHECKPOINTS[2]}"
    got = core_shifts(spec, cores.numpy(), views, 2.0)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    assert np.abs(got - core_shifts(SHIPPED_CHECKPOINTS[1], cores.numpy(), views, 2.0)).max() > 0.01
    np.savez(tmp_path / "trials.npz", cores=cores.numpy(), core_images=views)
    report = main([spec, "--trials", str(tmp_path)])
    np.testing.assert_allclose(list(report["checkpoints"][spec].values()), np.abs(got).mean(axis=0), atol=6e-4)
    for bad, match in ((f"x*{SHIPPED_CHECKPOINTS[1]}+{SHIPPED_CHECKPOINTS[2]}", "W a number"),
                       (f"{SHIPPED_CHECKPOINTS[1]}+", "a checkpoint path"),
                       (f"0*{SHIPPED_CHECKPOINTS[1]}+{SHIPPED_CHECKPOINTS[2]}", "weights > 0")):
        with pytest.raises(ValueError, match=match):
            core_shifts(bad, cores.numpy(), views, 2.0)


def test_pixel_weights_make_the_shift_a_weighted_least_squares_step():
    jac = torch.randn(2, 12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    residual = torch.randn(2, 1, 3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    weights = torch.rand(2, 1, 3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) + 0.1
    got = fixed_point_shift(jac, residual, damping=0.0, pixel_weights=weights)
    w = weights.flatten(1)
    for b in range(2):
        expected = torch.linalg.solve(jac[b].T @ (w[b, :, None] * jac[b]), jac[b].T @ (w[b] * residual[b].flatten()))
        torch.testing.assert_close(got[b], expected)
    torch.testing.assert_close(fixed_point_shift(jac, residual, pixel_weights=torch.ones_like(residual)),
                               fixed_point_shift(jac, residual))
    with pytest.raises(ValueError, match="pixel_weights shaped like the residual"):
        fixed_point_shift(jac, residual, pixel_weights=weights[:, :, :2])


@pytest.mark.parametrize("blur", [0.0, 0.8])
def test_settle_with_a_variance_weight_ends_where_perception_of_the_ensemble_does(blur):
    """Two nonlinear members, whose variance changes with mu: settle's weighted steps reach perceive's
    fixed point for EnsembleModel(variance_weight), and it is not the unweighted one."""
    from pixelai import EnsembleModel

    ensemble = EnsembleModel([SmoothModel(seed=1), SmoothModel(seed=2)], variance_weight=300.0)
    q = torch.tensor([[0.1, 0.15], [-0.1, 0.05]], dtype=torch.float64)
    images = ensemble(q) + 0.03 * torch.linspace(-1, 1, 40, dtype=torch.float64).reshape(2, 1, 4, 5)
    mu, _ = settle(ensemble.jacobian_with_variance, q, images, steps=40, blur=blur, variance_weight=300.0)
    res = perceive(ensemble, images, q, PARAMS, 200, early_exit=True, tol=1e-12, clamp_to_limits=False,
                   method="newton", error_blur=blur)
    torch.testing.assert_close(mu, res.mu, rtol=0, atol=1e-7)
    plain, _ = settle(ensemble.jacobian, q, images, steps=40, blur=blur)
    assert (plain - mu).abs().max() > 1e-3


def test_fixed_point_shift_script_gives_an_ensemble_its_variance_weight(monkeypatch):
    """'A+B@LAMBDA': the ensemble with that variance_weight; of two copies of one decoder (V = 0) the
    weight changes nothing."""
    from pathlib import Path

    from pixelai.conv_decoder import SHIPPED_CHECKPOINTS, ConvDecoder

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from fixed_point_shift import core_shifts, load_decoders

    one, two = SHIPPED_CHECKPOINTS[1], SHIPPED_CHECKPOINTS[2]
    assert load_decoders(f"{one}+{two}@1500").variance_weight == 1500.0
    assert load_decoders(f"{one}+{two}").variance_weight is None
    cores = np.array([[0.3, 0.1, 0.2, -0.8], [0.54, 0.0, 0.13, -0.7]], np.float32)
    with torch.no_grad():
        views = ConvDecoder.from_checkpoint(one)(torch.as_tensor(cores) + math.radians(2.0)).numpy()
    for steps in (0, 5):
        np.testing.assert_allclose(core_shifts(f"{one}+{one}@1500", cores, views, 2.0, steps),
                                   core_shifts(str(one), cores, views, 2.0, steps), atol=1e-6)
        weighted, plain = (core_shifts(f"{one}+{two}{s}", cores, views, 2.0, steps) for s in ("@1500", ""))
        assert np.abs(weighted - plain).max() > 0.01
    with pytest.raises(ValueError, match="variance_weight a finite number"):
        load_decoders(f"{one}+{two}@much")
