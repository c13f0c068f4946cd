"""EnsembleModel: the weighted mean of forward models' predictions, pinned by known answers on toy models."""

import pytest
import torch

from pixelai import InferenceParams, load_forward_model, perceive
from pixelai.conv_decoder import SHIPPED_CHECKPOINTS, STAGE_W5_CHECKPOINT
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
    with pytest.raises(ValueError, match="names 2 members, so give its position"):
        load_ensemble(**{"decoder.width": "2"})


def test_the_registry_default_is_the_two_shipped_wider_decoders():
    ensemble = load_forward_model("ensemble")  # stages w6 and w5
    assert [(m.width, m.fourier_bands) for m in ensemble.members] == [(2, 4), (2, 0)]
    assert STAGE_W5_CHECKPOINT.is_file() and ensemble.weights == (0.5, 0.5)
    mixed = load_ensemble(weights="2,1", **{"0.path": str(SHIPPED_CHECKPOINTS[1]), "1.width": "2"})
    assert [m.width for m in mixed.members] == [1, 2] and mixed.weights == pytest.approx((2 / 3, 1 / 3))
