"""The shaded silhouette model: the learned correction on the analytic silhouette, its exact
Jacobian, its checkpoints and its training."""

import json

import numpy as np
import pytest
import torch

import pixelai
from pixelai.data import save_dataset
from renderers.learned_shading import (SHIPPED_CHECKPOINT, ShadedSilhouetteModel, ShadingConfig, ShadingNet,
                                       default_joint_range)
from renderers.shading_training import ShadingTrainConfig, train_shading
from renderers.silhouette_model import SilhouetteModel

MU = torch.tensor([[0.54229, -0.003462, 0.13411, -0.70217], [0.8601, 0.1253, -0.6857, -0.9896],
                   [0.2694, 0.1375, 0.7745, -0.9575]])


@pytest.fixture(scope="module")
def silhouette():
    return SilhouetteModel()


def random_net(seed=0, **config):
    """A ShadingNet with every weight drawn at random (a fresh one outputs zero)."""
    torch.manual_seed(seed)
    net = ShadingNet(*default_joint_range(), config=ShadingConfig(**config))
    for conv in net.convs:
        torch.nn.init.normal_(conv.weight, std=0.15)
        torch.nn.init.normal_(conv.bias, std=0.05)
    return net.eval()


def test_a_fresh_net_leaves_the_silhouette_as_it_is(silhouette):
    model = ShadedSilhouetteModel(ShadingNet(*default_joint_range()), silhouette=silhouette)
    assert torch.equal(model(MU), silhouette(MU))


def test_tangents_are_the_nets_exact_forward_derivatives(silhouette):
    net = random_net(channels=6, dilations=(1, 3))
    base = silhouette(MU)
    d_base = torch.randn(len(MU), 4, 1, 56, 80, generator=torch.Generator().manual_seed(1))
    r, dr = net.tangents(base, MU, d_base)
    assert torch.allclose(r, net(base, MU))
    for j in range(4):
        e = torch.zeros_like(MU)
        e[:, j] = 1.0
        _, jvp = torch.func.jvp(net, (base, MU), (d_base[:, j], e))
        assert torch.allclose(dr[:, j], jvp, atol=1e-5 * jvp.abs().max().item())


def _vjp_error(model, jac, mu, v):
    """Relative error of v^T J from jac against autograd's exact vector-Jacobian product."""
    q = mu.clone().requires_grad_(True)
    (model(q).flatten(1) * v).sum().backward()
    return ((torch.einsum("bp,bpn->bn", v, jac) - q.grad).norm() / q.grad.norm()).item()


def test_jacobian_carries_the_silhouettes_exactly_through_the_net(silhouette):
    """The silhouette's Jacobian is central differences (free_energy.jacobian_forward: its
    kernel has no forward mode); the shaded model's must add no error of its own."""
    from pixelai.free_energy import jacobian_forward

    sil = SilhouetteModel().double()
    torch.manual_seed(0)
    net = ShadingNet(*default_joint_range(), config=ShadingConfig(6, (1, 2)))
    for conv in net.convs:
        torch.nn.init.normal_(conv.weight, std=0.05)
        torch.nn.init.normal_(conv.bias, std=0.05)
    model = ShadedSilhouetteModel(net.eval(), silhouette=sil).double()
    mu = MU.double()
    g, jac = model.jacobian(mu)
    assert torch.allclose(g, model(mu).flatten(1))
    assert (g - sil(mu).flatten(1)).abs().max() > 0.02  # the net changes the image
    sil_jac = jacobian_forward(sil, mu)[1]
    for seed in range(3):
        v = torch.randn(g.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        own, theirs = _vjp_error(model, jac, mu, v), _vjp_error(sil, sil_jac, mu, v)
        assert own < 1.5 * theirs + 1e-6, (own, theirs)


def test_output_stays_in_the_unit_interval_and_the_jacobian_is_zero_where_clamped(silhouette):
    net = random_net(channels=4, dilations=(1,))
    with torch.no_grad():
        net.convs[-1].bias.fill_(2.0)  # pushes every pixel past 1
    model = ShadedSilhouetteModel(net, silhouette=silhouette)
    g, jac = model.jacobian(MU)
    assert torch.equal(g, torch.ones_like(g)) and torch.count_nonzero(jac) == 0
    assert model(MU).max() == 1.0


def test_checkpoint_round_trip_and_refusals(silhouette, tmp_path):
    model = ShadedSilhouetteModel(random_net(channels=5, dilations=(1, 4)), silhouette=silhouette)
    path = model.save(tmp_path / "shade.pt", note="test")
    back = ShadedSilhouetteModel.from_checkpoint(path, silhouette=silhouette)
    assert torch.equal(back(MU), model(MU)) and back.metadata["note"] == "test"
    assert back.shading.config == ShadingConfig(5, (1, 4))
    with pytest.raises(ValueError, match="architecture renderers.ShadingNet"):
        ShadedSilhouetteModel.from_checkpoint(pixelai.conv_decoder.SHIPPED_CHECKPOINT)
    with pytest.raises(FileNotFoundError, match="Expected a ShadingNet checkpoint"):
        ShadedSilhouetteModel.from_checkpoint(tmp_path / "none.pt")
    (tmp_path / "text.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="Expected a PixelAI ShadingNet checkpoint .* refuses"):
        ShadedSilhouetteModel.from_checkpoint(tmp_path / "text.pt")
    blob = torch.load(path, weights_only=True)
    del blob["metadata"]["config"]
    torch.save(blob, tmp_path / "no_config.pt")
    with pytest.raises(ValueError, match=r"got none for \['config'\]"):
        ShadedSilhouetteModel.from_checkpoint(tmp_path / "no_config.pt")
    blob = torch.load(path, weights_only=True)
    blob["state_dict"]["convs.0.weight"] = torch.zeros(5, 7, 5, 5)
    torch.save(blob, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="ShadingNet's parameters"):
        ShadedSilhouetteModel.from_checkpoint(tmp_path / "other.pt")
    from renderers.soft_silhouette import ShaderSettings, SoftSilhouetteShader

    darker = SilhouetteModel(shader=SoftSilhouetteShader(ShaderSettings(arm=0.05)))
    with pytest.raises(ValueError, match="shader settings the net was trained on"):
        ShadedSilhouetteModel.from_checkpoint(path, silhouette=darker)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="channels"):
        ShadingConfig(channels=0)
    with pytest.raises(ValueError, match="dilations"):
        ShadingConfig(dilations=(1, 0))
    with pytest.raises(ValueError, match="max > min"):
        ShadingNet([0.0] * 4, [0.0] * 4)
    with pytest.raises(ValueError, match="lr"):
        ShadingTrainConfig(lr=-1.0)
    with pytest.raises(ValueError, match="max_steps"):
        ShadingTrainConfig(max_steps=0)


@pytest.fixture(scope="module")
def shaded_dataset(tmp_path_factory, silhouette):
    """The silhouette's images at random poses, its arm darkened towards the image's top: a
    shading the net must learn."""
    rng = np.random.default_rng(0)
    mean = np.array([0.54229, -0.003462, 0.13411, -0.70217])
    angles = (mean + rng.normal(0, 0.15, size=(90, 4))).astype(np.float32)
    with torch.no_grad():
        coverage = silhouette.coverage(torch.as_tensor(angles)).numpy()[:, 0]
    ramp = np.linspace(0.0, 0.12, 56)[None, :, None]
    settings = silhouette.shader.settings
    images = settings.background + (settings.arm - ramp - settings.background) * coverage
    data = {"angles": angles, "images": np.round(np.clip(images, 0, 1) * 255).astype(np.uint8),
            "method": np.zeros(len(angles), np.int8), "provenance": {"config": {"seed": 0}, "synthetic": True}}
    return save_dataset(data, tmp_path_factory.mktemp("data") / "shaded.npz")


CFG = dict(lr=3e-3, batch_size=8, max_steps=24, eval_every=8, test_fraction=0.2, eval_views=18, seed=2,
           channels=6, dilations=(1, 2))


def test_training_beats_the_silhouette_and_resumes_exactly(shaded_dataset, tmp_path):
    summary = train_shading(shaded_dataset, tmp_path / "full", ShadingTrainConfig(**CFG), show_progress=False)
    history = json.loads((tmp_path / "full" / "history.json").read_text())
    assert history["step"] == [0, 8, 16, 24] and summary["silhouette_test_mse"] == history["test"][0]
    assert summary["best_test_mse"] < 0.8 * summary["silhouette_test_mse"]
    best = ShadedSilhouetteModel.from_checkpoint(tmp_path / "full" / "best.pt")
    assert best.metadata["test_mse"] == pytest.approx(summary["best_test_mse"])
    assert best.metadata["train_config"]["seed"] == 2
    assert (tmp_path / "full" / "loss_curve.png").stat().st_size > 0

    part = tmp_path / "part"
    train_shading(shaded_dataset, part, ShadingTrainConfig(**CFG), show_progress=False, max_seconds=0.0)
    assert json.loads((part / "history.json").read_text())["step"] == [0, 8]  # stopped after one evaluation
    train_shading(shaded_dataset, part, ShadingTrainConfig(**CFG), show_progress=False)
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)["model"]
    b = torch.load(part / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="same config"):
        train_shading(shaded_dataset, part, ShadingTrainConfig(**{**CFG, "lr": 1e-3}), show_progress=False)


def test_the_shipped_model_is_registered_and_fits_the_world_better_than_the_silhouette(world, in_view_poses):
    if not SHIPPED_CHECKPOINT.is_file():
        pytest.fail(f"Expected the shipped ShadingNet at {SHIPPED_CHECKPOINT} (pixelai train-shading --export)")
    model = pixelai.load_forward_model("shaded").eval()
    assert isinstance(model, ShadedSilhouetteModel)
    views = torch.tensor(np.array([world.reset(q) for q in in_view_poses]), dtype=torch.float32)
    mu = torch.as_tensor(in_view_poses, dtype=torch.float32)
    with torch.no_grad():
        shaded = (model(mu) - views).square().mean().item()
        flat = (model.silhouette(mu) - views).square().mean().item()
    assert shaded < 0.7 * flat, (shaded, flat)


def test_the_package_exports_every_name_it_lists():
    import renderers

    assert renderers.ShadedSilhouetteModel is ShadedSilhouetteModel
    assert all(getattr(renderers, name) is not None for name in renderers.__all__)
