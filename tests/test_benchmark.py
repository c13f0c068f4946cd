"""The benchmark machinery (trial sets, resumable results, reports) and a reduced regression run."""

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")

from pixelai.benchmark import BenchmarkConfig, TrialConfig, TrialSet, build_trial_set, load_or_build  # noqa: E402
from pixelai.benchmark.trials import perturb  # noqa: E402
from pixelai.constants import JOINT_LIMITS, JOINT_NAMES  # noqa: E402

LOWER = np.array([JOINT_LIMITS[n][0] for n in JOINT_NAMES])
UPPER = np.array([JOINT_LIMITS[n][1] for n in JOINT_NAMES])


@pytest.fixture(scope="module")
def trial_set():
    return build_trial_set(TrialConfig(n_cores=5, tests_per_core=3, seed=11))


def test_trial_levels(trial_set):
    ts = trial_set
    assert ts.cores.shape == (5, 4) and ts.core_images.shape == (5, 1, 56, 80)
    d1 = np.degrees(np.abs(ts.starts[1] - ts.cores[:, None]))
    assert np.all((d1 > 0).sum(axis=2) == 1)  # one joint moved
    assert np.all((d1.max(axis=2) >= 5 - 1e-9) & (d1.max(axis=2) <= 10 + 1e-9))
    d2 = np.degrees(np.abs(ts.starts[2] - ts.cores[:, None]))
    assert np.all((d2 >= 5 - 1e-9) & (d2 <= 10 + 1e-9))  # all four moved
    for i in range(5):
        assert i not in ts.start_core[i]
        assert np.array_equal(ts.starts[3][i], ts.cores[ts.start_core[i]])
        assert len(set(ts.start_core[i])) == 3  # different cores
    for lvl in (1, 2, 3):
        assert np.all(ts.starts[lvl] >= LOWER) and np.all(ts.starts[lvl] <= UPPER)


def test_cores_are_in_view(trial_set):
    from renderers.nao_world import NaoWorld

    with NaoWorld() as w:
        for q in trial_set.cores:
            w.reset(q)
            assert w.arm_coverage() > 0.04


def test_perturbation_flips_sign_at_a_limit():
    core = np.array([0.0, 0.0, 0.0, JOINT_LIMITS["LElbowRoll"][1] - 0.01])
    for seed in range(20):
        q = perturb(core, [3], np.random.default_rng(seed), 5, 10)
        assert q[3] < core[3] - np.radians(5) + 1e-9


def test_trial_set_round_trip_and_mismatch(trial_set, tmp_path):
    path = trial_set.save(tmp_path / "t.npz")
    back = TrialSet.load(path)
    assert back.config == trial_set.config
    assert all(np.array_equal(back.starts[k], trial_set.starts[k]) for k in (1, 2, 3))
    assert np.array_equal(back.core_images, trial_set.core_images)
    assert load_or_build(path, trial_set.config).config == trial_set.config
    with pytest.raises(ValueError, match="built with"):
        load_or_build(path, TrialConfig(n_cores=6, tests_per_core=3, seed=11))


def test_same_seed_same_trials(trial_set):
    again = build_trial_set(TrialConfig(n_cores=5, tests_per_core=3, seed=11))
    assert np.array_equal(again.cores, trial_set.cores) and np.array_equal(again.core_images, trial_set.core_images)


def test_config_is_validated():
    with pytest.raises(ValueError, match="tasks"):
        BenchmarkConfig(tasks=("dance",))
    with pytest.raises(ValueError, match="levels"):
        BenchmarkConfig(levels=(4,))
