"""ConvDecoder: architecture, checkpoints, the authors' weights."""

from pathlib import Path

import numpy as np
import pytest
import torch

from pixelai import ConvDecoder, IMAGE_SHAPE
from pixelai.conv_decoder import SHIPPED_CHECKPOINT, SHIPPED_CHECKPOINTS, _load_state, _subpixel_kernel, _subpixel_transpose

JMIN, JMAX = [-0.5, -0.3, -1.5, -1.5], [1.5, 1.0, 1.5, -0.05]


def test_architecture_matches_the_release():
    m = ConvDecoder(JMIN, JMAX)
    assert sum(p.numel() for p in m.parameters()) == 649473
    out = m.eval()(torch.zeros(3, 4))
    assert out.shape == (3, 1, *IMAGE_SHAPE) and 0 <= out.min() and out.max() <= 1
    keys = [k for k in m.state_dict() if k.endswith("weight")]
    assert keys == ["ff_layers.0.weight", "ff_layers.2.weight", "conv_layers.0.weight", "conv_layers.2.weight",
                    "conv_layers.4.weight", "conv_layers.6.weight", "conv_layers.9.weight"]


def test_normalisation_is_inside_the_module():
    m = ConvDecoder(JMIN, JMAX)
    x = m.normalize(torch.tensor([JMIN, JMAX]))
    assert torch.allclose(x, torch.tensor([[-1.0] * 4, [1.0] * 4]))
    assert torch.allclose(m.input_scale, 2 / (torch.tensor(JMAX) - torch.tensor(JMIN)))


def test_gradient_is_in_radians():
    torch.manual_seed(0)
    m = ConvDecoder(JMIN, JMAX).double().eval()
    mu = torch.tensor([[0.3, 0.1, 0.2, -0.7]], dtype=torch.float64, requires_grad=True)
    w = torch.rand(1, 1, *IMAGE_SHAPE, dtype=torch.float64)
    (g,) = torch.autograd.grad((m(mu) * w).sum(), mu)
    eps = 1e-6
    fd = []
    for j in range(4):
        d = torch.zeros_like(mu)
        d[0, j] = eps
        fd.append(((m(mu + d) * w).sum() - (m(mu - d) * w).sum()).item() / (2 * eps))
    assert np.allclose(g[0].numpy(), fd, rtol=1e-5, atol=1e-8)


def test_jacobian_is_exact():
    """The hand-written forward-mode pass equals torch's forward AD and central differences."""
    import torch.autograd.forward_ad as fwAD

    from pixelai.free_energy import jacobian_forward

    m = ConvDecoder.from_checkpoint(SHIPPED_CHECKPOINT).double().eval()
    mu = torch.tensor([[0.54, 0.0, 0.13, -0.70], [0.3, 0.2, -0.2, -0.9]], dtype=torch.float64)
    g, jac = m.jacobian(mu)
    assert g.shape == (2, 56 * 80) and jac.shape == (2, 56 * 80, 4)
    assert torch.allclose(g, m(mu).flatten(1), rtol=0, atol=1e-14)

    def central(h):
        with torch.no_grad():
            return torch.stack([(m(mu + h * e) - m(mu - h * e)).flatten(1) / (2 * h)
                                for e in torch.eye(4, dtype=mu.dtype)], -1)

    # Where a ReLU switches within the step the difference quotient is not a derivative; there
    # it changes with the step, so compare where steps of 1e-6 and 5e-7 agree (nearly everywhere).
    fd, fd_half = central(1e-6), central(5e-7)
    smooth = torch.isclose(fd, fd_half, rtol=1e-6, atol=1e-9)
    assert smooth.float().mean() > 0.95
    assert torch.allclose(jac[smooth], fd[smooth], rtol=1e-6, atol=1e-9)
    with fwAD.dual_level():
        _, tangent = fwAD.unpack_dual(m(fwAD.make_dual(mu, torch.tensor([[0.0, 1, 0, 0]] * 2, dtype=mu.dtype))))
    assert torch.allclose(jac[..., 1], tangent.flatten(1), rtol=1e-10, atol=1e-12)
    assert jac.abs().max() > 1.0
    assert torch.equal(jacobian_forward(m, mu)[1], jac)  # the engine asks the model for it
    with pytest.raises(ValueError, match="eval mode"):
        m.train().jacobian(mu)



@pytest.mark.parametrize("c_out", [1, 3])
def test_subpixel_convolution_equals_the_transposed_one(c_out):
    """The 3x3 convolution + pixel shuffle that the Jacobian pass uses is ConvTranspose2d(4, 2, 1)."""
    gen = torch.Generator().manual_seed(3)
    layer = torch.nn.ConvTranspose2d(5, c_out, 4, stride=2, padding=1).double()
    x = torch.randn(2, 5, 7, 10, generator=gen, dtype=torch.float64)
    out = _subpixel_transpose(x, _subpixel_kernel(layer.weight), layer.bias)
    assert out.shape == (2, c_out, 14, 20)
    assert torch.allclose(out, layer(x), rtol=0, atol=1e-12)
    assert not torch.allclose(out, layer(x.flip(-1)), atol=1e-3)  # the comparison can fail


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    m = ConvDecoder(JMIN, JMAX).eval()
    path = m.save(tmp_path / "d.pt", test_mse=0.001, data_seed=7)
    back = ConvDecoder.from_checkpoint(path)
    mu = torch.rand(5, 4)
    assert torch.equal(m(mu), back(mu))
    assert back.metadata["test_mse"] == 0.001 and back.metadata["data_seed"] == 7
    assert back.metadata["joint_names"] == list(m.joint_names)
    assert not back.training


def test_wider_decoder(tmp_path):
    """width 2: twice the units and channels, the same image, an exact Jacobian, kept by checkpoints."""
    import torch.autograd.forward_ad as fwAD

    torch.manual_seed(3)
    m = ConvDecoder(JMIN, JMAX, width=2).double().eval()
    assert [layer.out_channels for layer in m.conv_layers if hasattr(layer, "out_channels")] == [128, 128, 32, 32, 1]
    mu = torch.tensor([[0.54, 0.0, 0.13, -0.70], [0.3, 0.2, -0.2, -0.9]], dtype=torch.float64)
    g, jac = m.jacobian(mu)
    assert torch.allclose(g, m(mu).flatten(1), rtol=0, atol=1e-14)
    with fwAD.dual_level():
        _, tangent = fwAD.unpack_dual(m(fwAD.make_dual(mu, torch.tensor([[0.0, 0, 1, 0]] * 2, dtype=mu.dtype))))
    assert torch.allclose(jac[..., 2], tangent.flatten(1), rtol=1e-10, atol=1e-12)
    back = ConvDecoder.from_checkpoint(m.float().save(tmp_path / "wide.pt"))
    assert back.width == 2 and torch.equal(back(mu.float()), m(mu.float()))
    with pytest.raises(ValueError, match="another architecture"):
        _load_state(ConvDecoder(JMIN, JMAX), m.state_dict(), "a width-2 state")
    for width in (0, 1.5, True):
        with pytest.raises(ValueError, match="width"):
            ConvDecoder(JMIN, JMAX, width=width)


def test_widened_decoder_computes_the_same_function():
    """Net2WiderNet: each unit copied, its outgoing weights shared out; in float64 the image and the
    Jacobian are the narrow network's to rounding, and noise tells the copies apart."""
    torch.manual_seed(4)
    m = ConvDecoder(JMIN, JMAX).double().eval()
    mu = torch.tensor([[0.54, 0.0, 0.13, -0.70], [0.3, 0.2, -0.2, -0.9]], dtype=torch.float64)
    for factor in (2, 3):
        w = m.widened(factor).double().eval()
        assert w.width == factor and w.grid == (16 * factor, 7, 10)
        torch.testing.assert_close(w(mu), m(mu), rtol=0, atol=1e-12)
        torch.testing.assert_close(w.jacobian(mu)[1], m.jacobian(mu)[1], rtol=0, atol=1e-10)
        assert torch.equal(w.joint_min, m.joint_min) and w.conv_layers[8].p == m.conv_layers[8].p
    noisy = m.widened(2, noise=0.01, seed=1).double().eval()
    first = noisy.ff_layers[0].weight
    assert not torch.equal(first[0::2], first[1::2])  # the copies differ
    gap = (noisy(mu) - m(mu)).abs().max()
    assert 0 < gap < 0.05
    assert torch.equal(m.widened(2, noise=0.01, seed=1).ff_layers[0].weight, noisy.ff_layers[0].weight)  # seeded
    for bad in (dict(factor=0), dict(factor=1.5), dict(factor=2, noise=-1.0)):
        with pytest.raises(ValueError, match="Expected"):
            m.widened(**bad)


def test_fourier_bands(tmp_path):
    """Fourier features: the first layer's input, an exact Jacobian through them, added to a trained
    decoder as the same function, kept by checkpoints and by widening; bad values refused."""
    import torch.autograd.forward_ad as fwAD

    torch.manual_seed(5)
    m = ConvDecoder(JMIN, JMAX).double().eval()
    mu = torch.tensor([[0.54, 0.0, 0.13, -0.70], [0.3, 0.2, -0.2, -0.9]], dtype=torch.float64)
    f = m.with_fourier_bands(3).double().eval()
    assert f.fourier_bands == 3 and f.fourier.weight.shape == (512, 4 * 6) and m.fourier is None
    assert set(f.state_dict()) - set(m.state_dict()) == {"fourier.weight"}  # the released layers as they were
    x = f.normalize(mu)
    feats = f.fourier_features(x)
    assert torch.allclose(feats[:, 4 * 4:4 * 5], torch.sin(4 * torch.pi * x))
    assert torch.allclose(feats[:, 4 * 5:], torch.cos(4 * torch.pi * x))
    torch.testing.assert_close(f(mu), m(mu), rtol=0, atol=0)  # the new weights are zero
    torch.testing.assert_close(f.jacobian(mu)[1], m.jacobian(mu)[1], rtol=0, atol=0)
    with torch.no_grad():
        f.fourier.weight.normal_(0, 0.3)
    assert not torch.allclose(f(mu), m(mu), atol=1e-3)  # the bands now change the image
    g, jac = f.jacobian(mu)
    torch.testing.assert_close(g, f(mu).flatten(1), rtol=0, atol=1e-14)
    for j in range(4):
        with fwAD.dual_level():
            tangent = torch.zeros_like(mu)
            tangent[:, j] = 1
            _, dual = fwAD.unpack_dual(f(fwAD.make_dual(mu, tangent)))
        torch.testing.assert_close(jac[..., j], dual.flatten(1), rtol=1e-10, atol=1e-12)
    back = ConvDecoder.from_checkpoint(f.float().save(tmp_path / "fourier.pt"))
    assert back.fourier_bands == 3 and torch.equal(back(mu.float()), f(mu.float()))
    assert ConvDecoder.from_checkpoint(m.float().save(tmp_path / "plain.pt")).fourier_bands == 0
    wide = f.double().widened(2)
    assert wide.fourier_bands == 3
    torch.testing.assert_close(wide.eval()(mu), f.double()(mu), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="unexpected"):
        _load_state(ConvDecoder(JMIN, JMAX), f.state_dict(), "a state with Fourier bands")
    with pytest.raises(ValueError, match="another architecture"):
        _load_state(ConvDecoder(JMIN, JMAX, fourier_bands=2), f.state_dict(), "a state of 3 bands")
    with pytest.raises(ValueError, match="without Fourier bands"):
        f.with_fourier_bands(2)
    for bands in (-1, 13, 1.0, True):
        with pytest.raises(ValueError, match="fourier_bands"):
            ConvDecoder(JMIN, JMAX, fourier_bands=bands)


def test_bad_checkpoints(tmp_path):
    m = ConvDecoder(JMIN, JMAX)
    path = m.save(tmp_path / "d.pt")
    blob = torch.load(path, weights_only=True)
    blob["metadata"]["version"] = 99
    torch.save(blob, tmp_path / "v.pt")
    with pytest.raises(ValueError, match="version"):
        ConvDecoder.from_checkpoint(tmp_path / "v.pt")
    blob = torch.load(path, weights_only=True)
    blob["state_dict"]["ff_layers.0.weight"] = torch.zeros(256, 4)
    torch.save(blob, tmp_path / "s.pt")
    with pytest.raises(ValueError, match="another architecture"):
        ConvDecoder.from_checkpoint(tmp_path / "s.pt")
    torch.save(m.state_dict(), tmp_path / "plain.pt")
    with pytest.raises(ValueError, match="from_reference"):
        ConvDecoder.from_checkpoint(tmp_path / "plain.pt")
    with pytest.raises(FileNotFoundError):
        ConvDecoder.from_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "notes.txt").write_text("not a checkpoint\n")
    np.savez(tmp_path / "data.npz", q=np.zeros(3))
    torch.save({"metadata": {}, "state_dict": {}, "code": ConvDecoder}, tmp_path / "code.pt")
    for foreign in ("notes.txt", "data.npz", "code.pt"):
        with pytest.raises(ValueError, match="Expected a PixelAI ConvDecoder checkpoint .*refuses"):
            ConvDecoder.from_checkpoint(tmp_path / foreign)
    no_range = {k: v for k, v in blob["metadata"].items() if k != "joint_min"}
    for meta, match in (([1, 2], "metadata .* a dict; got list"), (no_range, r"none for \['joint_min'\]")):
        torch.save(dict(blob, metadata=meta), tmp_path / "meta.pt")
        with pytest.raises(ValueError, match=match):
            ConvDecoder.from_checkpoint(tmp_path / "meta.pt")


def test_from_reference(tmp_path):
    torch.manual_seed(2)
    src = ConvDecoder(JMIN, JMAX).eval()
    theirs = {k: v for k, v in src.state_dict().items() if k not in ("joint_min", "joint_max", "input_scale")}
    torch.save(theirs, tmp_path / "weights.pt")
    np.savetxt(tmp_path / "range.csv", np.array([JMAX, JMIN]), delimiter=",")
    m = ConvDecoder.from_reference(tmp_path / "weights.pt", tmp_path / "range.csv")
    mu = torch.rand(4, 4)
    assert torch.equal(m(mu), src(mu))
    assert torch.allclose(m.joint_max, torch.tensor(JMAX)) and torch.allclose(m.joint_min, torch.tensor(JMIN))
    np.savetxt(tmp_path / "bad.csv", np.zeros((3, 4)), delimiter=",")
    with pytest.raises(ValueError, match="2x4"):
        ConvDecoder.from_reference(tmp_path / "weights.pt", tmp_path / "bad.csv")
    del theirs["conv_layers.9.bias"]
    torch.save(theirs, tmp_path / "short.pt")
    with pytest.raises(ValueError, match="missing"):
        ConvDecoder.from_reference(tmp_path / "short.pt", tmp_path / "range.csv")


def test_bad_construction_and_inputs():
    with pytest.raises(ValueError, match="max > min"):
        ConvDecoder(JMAX, JMIN)
    with pytest.raises(ValueError, match="shape"):
        ConvDecoder([0, 0], [1, 1])
    m = ConvDecoder(JMIN, JMAX)
    with pytest.raises(ValueError, match=r"shape \(B, 4\)"):
        m(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="finite"):
        m(torch.tensor([[0.0, float("nan"), 0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"shape \(B, 4\)"):
        m.normalize(torch.zeros(2, 1))  # would broadcast to (2, 4)
    for bad in ("0.1", True, 1.0):
        with pytest.raises(ValueError, match="dropout"):
            ConvDecoder(JMIN, JMAX, dropout=bad)


SHIPPED_MAX_TEST_MSE = {1: 0.00075, 2: 0.00068}
"""The shipped checkpoints' held-out MSE bounds. Width 1 (stage 6) recorded 0.000712 on the
held-out 5 % of the 144000 samples of stage w3 after 11000 steps from stage 5
(training/decoder_width1_144000_lowcov; stage 5 0.000836 on the held-out 5 % of its own 108000,
training/decoder_108000_authors; stage 1 0.001495 on the paper's recipe, the authors' figure is
0.0015). Width 2 (stage w7) recorded 0.000670 on the held-out 5 % of the 180000 samples of the
fingers' fine-tuning, 72000 of them the fingers' views (training/decoder_width2_fingers3; that
fine-tuning itself 0.000687 on the same split, training/decoder_width2_fingers2). Stage w6 before it
recorded 0.000631 on the held-out 5 % of the 144000 samples it was
fine-tuned on, a quarter of them views of the Gaussian's tail where the hand shows its fingers
(ElbowYaw below -0.6 rad, where every decoder errs most; training/decoder_width2_fingers); stage w5
before it 0.000545 on the held-out 5 % of the 108000 samples it was fine-tuned on with the
fixed-point loss (training/decoder_width2_fp05); stage w4 before it
0.000536 on the held-out 5 % of its 180000, 72000 of them views where little of the arm is seen
(training/decoder_width2_180000_tail10; stage w3 0.000593 on its 144000,
training/decoder_width2_144000_lowcov; README)."""


@pytest.mark.parametrize("width", sorted(SHIPPED_CHECKPOINTS))
def test_shipped_checkpoint_quality(width):
    m = ConvDecoder.from_checkpoint(SHIPPED_CHECKPOINTS[width])
    meta = m.metadata
    assert m.width == width
    assert meta["test_mse"] <= SHIPPED_MAX_TEST_MSE[width], f"shipped decoder test MSE {meta['test_mse']}"
    assert "data_seed" in meta and "dataset_provenance" in meta


@pytest.mark.parametrize("width, max_mean, max_median", [(1, 0.00095, 0.0007), (2, 0.00065, 0.0005)])
def test_shipped_checkpoint_predicts_the_world(monkeypatch, width, max_mean, max_median):
    """On fresh seeded poses from the authors' Gaussian (the benchmark's cores), the shipped
    decoders' mean squared error against the world's observations is 0.00089 (median 0.00063;
    the earlier stages: 0.0018 / 0.0012, 0.00131 / 0.00092, 0.00114 / 0.00081, 0.00102 / 0.00073,
    0.00099 / 0.00066) at width 1 and 0.00057 (median 0.00045; stages w6, w5, w4, w3 and w2 before it: 0.00061 / 0.00045, 0.00069 / 0.00049, 0.00069 / 0.00050,
    0.00073 / 0.00052, 0.00079 / 0.00058) at width 2 (README)."""
    pytest.importorskip("pybullet")
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from decoder_vs_world import fresh_views, per_image_mse  # python experiments/decoder_vs_world.py

    mse = per_image_mse(SHIPPED_CHECKPOINTS[width], *fresh_views(64, seed=123, world_seed=5))
    assert mse.mean() < max_mean and np.median(mse) < max_median, (mse.mean(), np.median(mse))
