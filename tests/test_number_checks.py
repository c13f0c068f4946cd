"""Numeric arguments: numpy's numbers are accepted where Python's are, bools and strings refused."""

import numpy as np
import pytest
import torch

from pixelai import ConvDecoder
from pixelai.constants import JOINT_LIMITS, JOINT_NAMES
from pixelai.fixed_point_loss import settle
from pixelai.image_blur import GaussianBlur
from pixelai.multi_start import local_candidates, prior_candidates
from pixelai.number_checks import is_int, is_real, nonnegative, nonnegative_int, positive
from pixelai.robust_likelihood import check_robust_scale


def test_is_int_and_is_real():
    for value in (3, np.int64(3), np.int32(-1)):
        assert is_int(value) and is_real(value)
    for value in (2.5, np.float32(2.5), np.float64(-1e-3)):
        assert is_real(value) and not is_int(value)
    for value in (True, np.bool_(True), "3", None, [3], torch.tensor(3)):
        assert not is_int(value) and not is_real(value)


def test_nonnegative_returns_python_numbers():
    assert type(nonnegative(np.float32(0.5), "x", "rad")) is float
    assert type(nonnegative_int(np.int64(5), "n", "steps")) is int
    with pytest.raises(ValueError, match=r"Expected x >= 0 \(rad\); got -1"):
        nonnegative(-1, "x", "rad")
    with pytest.raises(ValueError, match="Expected n an int >= 0"):
        nonnegative_int(2.0, "n", "steps")
    assert type(positive(np.float32(0.5), "dt", "s")) is float
    for bad in (0, -1.0, float("inf"), "1", True):
        with pytest.raises(ValueError, match=r"Expected dt > 0 \(s\); got"):
            positive(bad, "dt", "s")


def test_numpy_numbers_give_the_same_results():
    mins = [JOINT_LIMITS[n][0] for n in JOINT_NAMES]
    maxs = [JOINT_LIMITS[n][1] for n in JOINT_NAMES]
    decoder = ConvDecoder(mins, maxs, width=np.int64(2), fourier_bands=np.int64(1))
    assert type(decoder.width) is int and type(decoder.fourier_bands) is int
    assert torch.equal(prior_candidates(np.int64(5), seed=1), prior_candidates(5, seed=1))
    mu0 = torch.zeros(2, 4)
    assert torch.equal(local_candidates(mu0, np.int64(3), spread=np.float64(0.1), seeds=[1, 2]),
                       local_candidates(mu0, 3, spread=0.1, seeds=[1, 2]))
    image = torch.rand(1, 1, 8, 8)
    assert torch.equal(GaussianBlur(np.float64(1.5))(image), GaussianBlur(1.5)(image))
    assert check_robust_scale(np.float32(0.5)) == 0.5


@pytest.mark.parametrize("bad", [True, "2", 2.0, 0])
def test_bad_counts_are_refused(bad):
    with pytest.raises(ValueError, match="Expected count an int >= 1"):
        prior_candidates(bad, seed=0)
    with pytest.raises(ValueError, match="Expected width an int >= 1"):
        ConvDecoder([-1.0] * 4, [1.0] * 4, width=bad)


def test_bad_reals_are_refused():
    for bad in (True, "1.0", float("nan"), 0.0):
        with pytest.raises(ValueError, match="blur std sigma > 0"):
            GaussianBlur(bad)
    with pytest.raises(ValueError, match="steps an int >= 0"):
        settle(None, None, None, steps=np.float64(2.0))


def test_config_number_fields_are_checked():
    from renderers.camera import CameraSpec

    with pytest.raises(ValueError, match="Expected fov_h_deg a finite real number; got '60'"):
        CameraSpec(fov_h_deg="60")
    assert CameraSpec(near=np.float64(0.02)).near == 0.02
    from pixelai.benchmark import TrialConfig
    from pixelai.training import TrainConfig
    from renderers.soft_silhouette import ShaderSettings, SharpnessSchedule

    for make, match in ((lambda: TrainConfig(lr="1e-4"), "lr a finite real"),
                        (lambda: TrainConfig(batch_size=np.int64(200)), "batch_size a Python int"),
                        (lambda: TrialConfig(n_cores="50"), "n_cores a Python int"),
                        (lambda: ShaderSettings(sharpness=None), "sharpness a finite real"),
                        (lambda: SharpnessSchedule(steps=10.0), "steps a Python int")):
        with pytest.raises(ValueError, match=match):
            make()
