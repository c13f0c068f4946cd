"""Dataset generation: the three methods, their proportions, the coverage filter, provenance."""

import re

import numpy as np
import pytest

pytest.importorskip("pybullet")

from pixelai.constants import JOINT_NAMES  # noqa: E402
from pixelai.data import (METHODS, REJECTION_REASONS, DatasetConfig, fit_gaussian, load_dataset,  # noqa: E402
                          make_dataset, save_dataset)


@pytest.fixture(scope="module")
def small():
    return make_dataset(DatasetConfig(samples=60, seed=5), show_progress=False)


def test_proportions_and_shapes(small):
    counts = np.bincount(small["method"], minlength=3)
    assert counts.tolist() == [15, 12, 33]
    assert small["angles"].shape == (60, 4) and small["images"].shape == (60, 56, 80)
    assert small["provenance"]["counts"] == dict(zip(METHODS, [15, 12, 33]))


def test_every_sample_passes_the_filter_and_matches_its_render(small):
    from renderers.nao_world import NaoWorld

    with NaoWorld() as w:
        for q, img in zip(small["angles"][::7], small["images"][::7]):
            obs = w.reset(q.astype(np.float64))
            assert w.arm_coverage() > 0.04
            assert np.abs(obs[0] - img / 255.0).max() < 0.1  # same view up to pixel noise


def test_operator_samples_are_smooth_and_hand_centred(small):
    op = small["angles"][small["method"] == 1]
    steps = np.abs(np.diff(op, axis=0)).max(axis=1)
    assert np.median(steps) < 0.6 / 15 * 1.9  # consecutive frames at 15 Hz of a 0.6 rad/s move


def test_seeded(small):
    again = make_dataset(DatasetConfig(samples=60, seed=5), show_progress=False)
    assert np.array_equal(small["angles"], again["angles"]) and np.array_equal(small["images"], again["images"])


def test_save_load_round_trip(small, tmp_path):
    path = save_dataset(small, tmp_path / "d.npz")
    back = load_dataset(path)
    assert back["images"].shape == (60, 1, 56, 80) and back["images"].dtype == np.float32
    assert np.array_equal(back["angles"], small["angles"])
    assert back["provenance"]["config"]["seed"] == 5
    assert not list(tmp_path.glob("*.tmp*"))


def test_fit_gaussian_is_maximum_likelihood():
    rng = np.random.default_rng(0)
    x = rng.multivariate_normal([1, 2], [[1, 0.5], [0.5, 2]], size=20000)
    mean, cov = fit_gaussian(x)
    assert np.allclose(mean, [1, 2], atol=0.05) and np.allclose(cov, [[1, 0.5], [0.5, 2]], atol=0.08)
    assert np.allclose(cov, np.cov(x.T, bias=True))


def test_bad_config():
    for kw, match in ((dict(samples="3200"), "samples a Python int"), (dict(seed=np.int64(1)), "seed a Python int"),
                      (dict(seed=True), "seed a Python int"), (dict(noise_std="0.1"), "noise_std a finite real"),
                      (dict(gaussian_scale=None), "gaussian_scale a finite real")):
        with pytest.raises(ValueError, match=match):
            DatasetConfig(**kw)
    with pytest.raises(ValueError, match="fractions"):
        DatasetConfig(uniform_fraction=0.7, operator_fraction=0.5)
    with pytest.raises(ValueError, match="samples"):
        DatasetConfig(samples=0)
    with pytest.raises(ValueError, match="gaussian"):
        DatasetConfig(gaussian="mine")
    with pytest.raises(ValueError, match="max_coverage"):
        DatasetConfig(min_coverage=0.2, max_coverage=0.1)
    with pytest.raises(ValueError, match="max_coverage"):
        DatasetConfig(max_coverage=1.5)
    with pytest.raises(ValueError, match="fractions"):
        DatasetConfig(uniform_fraction=-0.1)
    with pytest.raises(ValueError, match="operator samples to fit"):
        DatasetConfig(operator_fraction=0.0)  # the 'fitted' Gaussian needs an operator set
    with pytest.raises(ValueError, match="gaussian_scale"):
        DatasetConfig(gaussian_scale=0.0)


def test_a_set_without_operator_samples():
    """operator_fraction 0 with the authors' Gaussian: uniform and Gaussian samples only."""
    data = make_dataset(DatasetConfig(samples=20, seed=7, uniform_fraction=0.1, operator_fraction=0.0,
                                      gaussian="authors"), show_progress=False)
    assert np.bincount(data["method"], minlength=3).tolist() == [2, 0, 18]
    assert data["angles"].shape == (20, 4) and data["images"].shape == (20, 56, 80)
    assert data["provenance"]["operator_gaussian"] is None


def test_max_coverage_keeps_only_views_where_little_of_the_arm_is_seen():
    from renderers.nao_world import NaoWorld

    data = make_dataset(DatasetConfig(samples=30, seed=6, max_coverage=0.15), show_progress=False)
    assert data["provenance"]["config"]["max_coverage"] == 0.15
    assert np.bincount(data["method"], minlength=3).tolist() == [8, 6, 16]
    with NaoWorld() as w:
        for q in data["angles"]:
            w.reset(q.astype(np.float64))
            assert 0.04 < w.arm_coverage() <= 0.15


def test_authors_gaussian_option(small):
    """gaussian="authors" draws the third set from facts.md's Gaussian; the rest is unchanged."""
    from pixelai.constants import NAO_GAUSSIAN_MEAN

    data = make_dataset(DatasetConfig(samples=60, seed=5, gaussian="authors"), show_progress=False)
    assert data["provenance"]["config"]["gaussian"] == "authors"
    first = data["method"] < METHODS.index("gaussian")
    assert np.array_equal(data["angles"][first], small["angles"][first])
    gauss = data["angles"][~first]
    assert not np.array_equal(gauss, small["angles"][~first])
    assert np.abs(gauss.mean(axis=0) - NAO_GAUSSIAN_MEAN).max() < 0.25


def test_a_wider_gaussian_reaches_further_into_its_tails():
    """gaussian_scale 2 draws from the same Gaussian with twice its standard deviations."""
    from pixelai.constants import NAO_GAUSSIAN_COV, NAO_GAUSSIAN_MEAN

    kw = dict(samples=80, seed=8, uniform_fraction=0.0, operator_fraction=0.0, gaussian="authors")
    plain = make_dataset(DatasetConfig(**kw), show_progress=False)
    wide = make_dataset(DatasetConfig(**kw, gaussian_scale=2.0), show_progress=False)
    assert wide["provenance"]["config"]["gaussian_scale"] == 2.0
    inverse = np.linalg.inv(np.array(NAO_GAUSSIAN_COV))

    def mahalanobis(q):
        d = q - np.array(NAO_GAUSSIAN_MEAN)
        return np.sqrt(np.einsum("ni,ij,nj->n", d, inverse, d))

    # the joint limits and the view filter cut the widened tails: 1.37x here, not 2x
    assert np.median(mahalanobis(wide["angles"])) > 1.2 * np.median(mahalanobis(plain["angles"]))


def test_a_gaussian_box_truncates_the_gaussian_to_a_region():
    """gaussian_box keeps the Gaussian's draws with the joint inside the range, and only there."""
    box = (("LElbowYaw", -2.08, -0.6),)
    kw = dict(samples=40, seed=9, uniform_fraction=0.0, operator_fraction=0.0, gaussian="authors")
    data = make_dataset(DatasetConfig(**kw, gaussian_box=box), show_progress=False)
    elbow_yaw = data["angles"][:, JOINT_NAMES.index("LElbowYaw")]
    assert elbow_yaw.max() <= -0.6 and elbow_yaw.min() >= -2.08
    assert data["provenance"]["config"]["gaussian_box"] == box
    with pytest.raises(ValueError, match="gaussian_box joint among"):
        DatasetConfig(gaussian_box=(("LElbowYow", -1.0, 0.0),))
    with pytest.raises(ValueError, match="within its limits"):
        DatasetConfig(gaussian_box=(("LElbowYaw", -3.0, 0.0),))
    with pytest.raises(ValueError, match="within its limits"):
        DatasetConfig(gaussian_box=(("LElbowYaw", 0.5, 0.1),))
    with pytest.raises(ValueError, match="at most once"):
        DatasetConfig(gaussian_box=(("LElbowYaw", -1.0, 0.0), ("LElbowYaw", -0.5, 0.5)))
    with pytest.raises(ValueError, match="entries"):
        DatasetConfig(gaussian_box=(("LElbowYaw", -1.0),))


@pytest.mark.parametrize("method, fractions", [("operator", dict(uniform_fraction=0.0, operator_fraction=0.5)),
                                               ("uniform", dict(uniform_fraction=0.5, operator_fraction=0.2)),
                                               ("gaussian", dict(uniform_fraction=0.0, operator_fraction=0.0,
                                                                 gaussian="authors"))])
def test_a_band_no_view_falls_in_is_refused_not_searched_forever(method, fractions):
    cfg = DatasetConfig(samples=10, seed=8, min_coverage=0.9, max_coverage=0.95, **fractions)  # the arm never fills 90 %
    with pytest.raises(RuntimeError, match=f"the {method} sampler .* none in 50 draws in a row") as err:
        make_dataset(cfg, show_progress=False, max_rejected=50)
    message = str(err.value)
    counts = {reason: int(m.group(1)) if (m := re.search(rf"(\d+) {text}", message)) else 0
              for reason, text in REJECTION_REASONS.items()}
    assert sum(counts.values()) == 50
    if method == "operator":  # its waypoints need the arm in view too: none passes, and the message says why
        assert counts["waypoint"] == 50 and "centre_box" in message
    else:
        assert counts["band"] > 0 and counts["waypoint"] == 0 and "--min-coverage" in message
    with pytest.raises(ValueError, match="max_rejected an int >= 1"):
        make_dataset(cfg, show_progress=False, max_rejected=0)
