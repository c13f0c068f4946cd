"""EnsembleModel: the weighted mean of forward models' predictions, pinned by known answers on toy models."""

import pytest
import torch

from pixelai import InferenceParams, load_forward_model, perceive
from pixelai.conv_decoder import SHIPPED_CHECKPOINTS, STAGE_W5_CHECKPOINT, STAGE_W6_CHECKPOINT, ConvDecoder
from pixelai import EnsembleModel
from pixelai.ensemble_model import load_ensemble
from pixelai.free_energy import jacobian_forward

from .toy_models import LinearModel, SmoothModel, central_differences

PARAMS = InferenceParams(sigma_v=1e-3, beta=100.0, k=0.1, dt=0.1)
MU = torch.tensor([[0.1, -0.2], [0.05, 0.2]], dtype=torch.float64)


def test_the_prediction_is_the_weighted_mean_of_the_members():
    a, b = SmoothModel(seed=1), SmoothModel(seed=2)
    ensemble = EnsembleModel([a, b], weights="3,1")
    assert ensemble.weights == (0.75, 0.25)
    torch.testing.assert_close(ensemble(MU), 0.75 * a(MU) + 0.25 * b(MU))
    torch.testing.assert_close(EnsembleModel([a, b])(MU), (a(MU) + b(MU)) / 2)


def test_its_jacobian_matches_finite_differences():
    ensemble = EnsembleModel([SmoothModel(seed=1), SmoothModel(seed=2)], weights=[1.0, 0.3])
    g, jac = ensemble.jacobian(MU)
    assert g.shape == (2, 20) and jac.shape == (2, 20, 2)
    torch.testing.assert_close(g, ensemble(MU).flatten(1))
    torch.testing.assert_close(jac, central_differences(ensemble, MU), atol=1e-8, rtol=1e-6)
    g_ad, jac_ad = jacobian_forward(ensemble, MU, use_own=False)  # the engine's path without its own jacobian
    torch.testing.assert_close(jac, jac_ad)


def test_perception_settles_where_the_mean_model_explains_the_view():
    """Two linear models g_k = A_k mu + b: their mean is linear with (A_1 + A_2) / 2, so perception of
    that mean's view settles at the true pose, which neither member alone would find."""
    a, b = LinearModel(seed=0), LinearModel(seed=1)
    ensemble = EnsembleModel([a, b])
    truth = torch.tensor([[0.1, -0.05]], dtype=torch.float64)
    x = ensemble(truth)
    res = perceive(ensemble, x, torch.zeros(1, 2, dtype=torch.float64), PARAMS, 2000, early_exit=True, tol=1e-10)
    torch.testing.assert_close(res.mu, truth, atol=1e-6, rtol=0)
    alone = perceive(a, x, torch.zeros(1, 2, dtype=torch.float64), PARAMS, 2000, early_exit=True, tol=1e-10)
    assert (alone.mu - truth).abs().max() > 1e-3


def test_bad_members_and_weights_are_refused():
    with pytest.raises(ValueError, match="one value per member"):
        EnsembleModel([LinearModel(), LinearModel(seed=1)], weights=[1.0])
    with pytest.raises(ValueError, match="weights > 0"):
        EnsembleModel([LinearModel(), LinearModel(seed=1)], weights=[1.0, 0.0])
    with pytest.raises(ValueError, match="weights > 0"):
        EnsembleModel([LinearModel(), LinearModel(seed=1)], weights=[1.0, float("nan")])
    with pytest.raises(ValueError, match="one joint_names and image_shape"):
        EnsembleModel([LinearModel(), LinearModel(image_shape=(4, 3))])
    with pytest.raises(ValueError, match="ForwardModel members"):
        EnsembleModel([LinearModel(), torch.nn.Linear(2, 2)])
    with pytest.raises(ValueError, match="other than 'ensemble'"):
        load_ensemble(members="decoder,ensemble")
    with pytest.raises(ValueError, match="MEMBER.KEY"):
        load_ensemble(**{"decodr.width": "2"})
    with pytest.raises(ValueError, match="names 3 members, so give its position"):
        load_ensemble(**{"decoder.width": "2"})


def test_the_registry_default_is_three_shipped_wider_decoders_with_the_variance_weight():
    from pixelai.conv_decoder import FINGERS_CHECKPOINT
    from pixelai.ensemble_model import DEFAULT_VARIANCE_WEIGHT

    ensemble = load_forward_model("ensemble")  # the fingers' fine-tuning, stages w6 and w5
    assert [(m.width, m.fourier_bands) for m in ensemble.members] == [(2, 4), (2, 4), (2, 0)]
    assert FINGERS_CHECKPOINT.is_file() and STAGE_W6_CHECKPOINT.is_file() and STAGE_W5_CHECKPOINT.is_file()
    mu = torch.tensor([[0.54, 0.0, 0.13, -0.70]])  # stage w6 stays the second member though width 2 is stage w7
    torch.testing.assert_close(ensemble.members[1](mu), ConvDecoder.from_checkpoint(STAGE_W6_CHECKPOINT)(mu))
    assert ensemble.weights == pytest.approx((1 / 3,) * 3) and ensemble.variance_weight == DEFAULT_VARIANCE_WEIGHT
    assert load_forward_model("ensemble", variance_weight="0").variance_weight == 0.0
    mixed = load_ensemble(members="decoder,decoder", weights="2,1",
                          **{"0.path": str(SHIPPED_CHECKPOINTS[1]), "1.width": "2"})
    assert [m.width for m in mixed.members] == [1, 2] and mixed.weights == pytest.approx((2 / 3, 1 / 3))
    assert mixed.variance_weight is None  # members of one's own choosing: the plain mean unless asked


def _disagreeing_pair(offset=0.2, pixels=slice(8, 12)):
    """Two linear models equal but for a constant offset on the last 4 of their 12 pixels: V there is
    (offset / 2)^2 at every mu, 0 elsewhere."""
    a, b = LinearModel(seed=0), LinearModel(seed=0)
    b.b[pixels] += offset
    return a, b


def test_the_variance_is_the_members_weighted_spread_about_the_mean():
    a, b = SmoothModel(seed=1), SmoothModel(seed=2)
    ensemble = EnsembleModel([a, b], weights=[3.0, 1.0], variance_weight=100.0)
    g, jac, var = ensemble.jacobian_with_variance(MU)
    g_plain, jac_plain = ensemble.jacobian(MU)
    torch.testing.assert_close(g, g_plain)
    torch.testing.assert_close(jac, jac_plain)
    ga, gb = a(MU).flatten(1), b(MU).flatten(1)
    torch.testing.assert_close(var, 0.75 * (ga - g) ** 2 + 0.25 * (gb - g) ** 2)
    torch.testing.assert_close(var, 0.75 * 0.25 * (ga - gb) ** 2)  # two members: w1 w2 (g1 - g2)^2
    _, _, constant = EnsembleModel(list(_disagreeing_pair()), variance_weight=1.0).jacobian_with_variance(MU)
    torch.testing.assert_close(constant[:, 8:], torch.full((2, 4), 0.01, dtype=torch.float64))
    assert constant[:, :8].abs().max() < 1e-15


@pytest.mark.parametrize("blur", [0.0, 0.8])
@pytest.mark.parametrize("variance_weight", [None, 0.0, 1000.0])
def test_perception_settles_at_the_precision_weighted_least_squares_pose(variance_weight, blur):
    """With V constant in mu the weights W = 1 / (1 + lambda B V) are fixed, so Newton's fixed point is
    the weighted least-squares pose truth + (A^T B W B A)^-1 A^T B W B r, r = x - g(truth): the pixels
    where the members disagree count less, by 1 / (1 + lambda V) = 1 / 11 at lambda 1000."""
    from pixelai.image_blur import GaussianBlur

    ensemble = EnsembleModel(list(_disagreeing_pair()), variance_weight=variance_weight)
    truth = torch.tensor([[0.1, -0.05]], dtype=torch.float64)
    residual = torch.zeros(1, 1, 3, 4, dtype=torch.float64)
    residual.view(-1)[8:] = torch.tensor([0.05, -0.1, 0.08, 0.02], dtype=torch.float64)  # what neither draws
    x = ensemble(truth) + residual
    res = perceive(ensemble, x, torch.zeros(1, 2, dtype=torch.float64), PARAMS, 200, early_exit=True, tol=1e-12,
                   method="newton", error_blur=blur)
    smooth = GaussianBlur(blur) if blur else (lambda t: t)
    a = ensemble.members[0].A.reshape(3, 4, 2).permute(2, 0, 1)  # the columns of A as images (2, 3, 4)
    ba, br = smooth(a).reshape(2, 12).T, smooth(residual).reshape(12)
    v = torch.zeros(1, 1, 3, 4, dtype=torch.float64)
    v.view(-1)[8:] = 0.01
    w = 1.0 / (1.0 + (variance_weight or 0.0) * smooth(v).reshape(12))
    expected = truth + torch.linalg.solve(ba.T @ (w[:, None] * ba), ba.T @ (w * br))
    torch.testing.assert_close(res.mu, expected, atol=1e-7, rtol=0)
    if variance_weight and not blur:  # the weighted pose is nearer the truth than the plain one
        plain = truth + torch.linalg.solve(ba.T @ ba, ba.T @ br)
        assert (expected - truth).norm() < 0.5 * (plain - truth).norm()


@pytest.mark.parametrize("blur", [0.0, 0.8])
def test_multi_start_ranks_the_beliefs_by_the_weighted_error(blur):
    """visual_error, by which multi-start keeps a start, weighs each pixel of the blurred error by
    1 / (1 + lambda B V) as perceive does: with V constant the weighted mean of the squared error."""
    from pixelai.image_blur import GaussianBlur
    from pixelai.multi_start import visual_error

    plain = EnsembleModel(list(_disagreeing_pair()))
    weighted = EnsembleModel(list(_disagreeing_pair()), variance_weight=1000.0)
    g, variance = weighted.predict_with_variance(MU)
    torch.testing.assert_close(g, weighted(MU))
    torch.testing.assert_close(variance.flatten(1), weighted.jacobian_with_variance(MU)[2])
    x = plain(torch.zeros(1, 2, dtype=torch.float64)).expand(len(MU), -1, -1, -1) + 0.03
    smooth = GaussianBlur(blur) if blur else (lambda t: t)
    squared = smooth(x - g) ** 2
    w = 1.0 / (1.0 + 1000.0 * smooth(variance))
    torch.testing.assert_close(visual_error(weighted, x, MU, error_blur=blur), (w * squared).flatten(1).mean(1))
    torch.testing.assert_close(visual_error(plain, x, MU, error_blur=blur), squared.flatten(1).mean(1))


def test_a_bad_variance_weight_is_refused():
    pair = list(_disagreeing_pair())
    for bad in (-1.0, float("nan"), float("inf"), "much", True):
        with pytest.raises(ValueError, match="variance_weight a finite number >= 0"):
            EnsembleModel(pair, variance_weight=bad)
    with pytest.raises(ValueError, match="two or more members"):
        EnsembleModel(pair[:1], variance_weight=1.0)
    with pytest.raises(ValueError, match=r"sequence of pixelai.ForwardModel members \(one model in a list"):
        EnsembleModel(pair[0])
    ensemble = EnsembleModel(pair, variance_weight="1500")
    assert ensemble.variance_weight == 1500.0
    with pytest.raises(ValueError, match="method='newton'"):
        perceive(ensemble, ensemble(MU), MU, PARAMS, 5)
    with pytest.raises(ValueError, match="method='newton'"):
        perceive(ensemble, ensemble(MU), MU, PARAMS, 5, method="gradient")
    loaded = load_ensemble(members="decoder,decoder", variance_weight="1500", **{"0.width": "2", "1.width": "2"})
    assert loaded.variance_weight == 1500.0


def test_a_zero_variance_weight_is_the_plain_mean_for_the_gradient_method_too():
    pair = list(_disagreeing_pair())
    zero, plain = EnsembleModel(pair, variance_weight=0.0), EnsembleModel(pair)
    x = plain(MU + 0.05)
    a, b = perceive(zero, x, MU, PARAMS, 20), perceive(plain, x, MU, PARAMS, 20)
    assert (a.mu - MU).abs().max() > 1e-4  # it moved
    torch.testing.assert_close(a.mu, b.mu)
