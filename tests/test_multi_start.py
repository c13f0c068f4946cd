"""Multi-start perception: the prior's candidates, the screening, the choice, and a toy with local minima."""

import math

import numpy as np
import pytest
import torch

from pixelai.constants import JOINT_LIMITS, JOINT_NAMES
from pixelai.multi_start import best_start, local_candidates, prior_candidates, screen_starts, visual_error
from tests.toy_models import TWO_JOINTS, LinearModel, WavyModel


def test_prior_candidates_are_seeded_and_within_the_limits():
    a, b = prior_candidates(500, seed=3), prior_candidates(500, seed=3)
    assert a.shape == (500, 4) and a.dtype == torch.float32 and torch.equal(a, b)
    assert not torch.equal(a, prior_candidates(500, seed=4))
    limits = torch.tensor([JOINT_LIMITS[n] for n in JOINT_NAMES], dtype=torch.float32)
    assert bool(((a >= limits[:, 0]) & (a <= limits[:, 1])).all())
    assert a[:, 2].std() > a[:, 0].std()  # ElbowYaw's variance (0.24) the Gaussian's largest, ShoulderPitch's 0.05
    with pytest.raises(ValueError, match="count an int >= 1"):
        prior_candidates(0, seed=0)
    with pytest.raises(ValueError, match=r"mean \(4,\) and cov \(4, 4\)"):
        prior_candidates(5, seed=0, mean=(0.0, 0.0))
    with pytest.raises(ValueError, match="mass inside the joint limits"):
        prior_candidates(5, seed=0, mean=(9.0, 0.0, 0.0, 0.0))


def test_visual_error_is_the_blurred_mean_squared_error():
    from pixelai.image_blur import GaussianBlur

    model = LinearModel(image_shape=(8, 10)).float()
    truth = torch.tensor([[0.1, -0.2], [0.0, 0.05]])
    images = model(truth)
    mu = truth + torch.tensor([[0.05, 0.0], [0.0, -0.1]])
    assert torch.allclose(visual_error(model, images, truth), torch.zeros(2), atol=1e-12)
    blur = GaussianBlur(1.5)
    manual = blur(images - model(mu)).pow(2).mean(dim=(1, 2, 3))
    assert torch.allclose(visual_error(model, images, mu, error_blur=1.5), manual, rtol=1e-5)
    nan_row = visual_error(model, images, torch.tensor([[0.1, -0.2], [math.nan, 0.0]]))
    assert nan_row[0] == 0 and math.isnan(nan_row[1])
    with pytest.raises(ValueError, match="error_blur >= 0"):
        visual_error(model, images, mu, error_blur=-1.0)
    with pytest.raises(ValueError, match=r"images of shape \(B=2, 1, 8, 10\)"):
        visual_error(model, images[:, :, :4], mu)


def test_screening_keeps_the_start_and_finds_the_nearest_candidates_apart():
    model = WavyModel().float()
    truth = torch.tensor([[0.3, 0.1], [-0.4, 0.0]])
    images = model(truth)
    mu0 = torch.tensor([[-1.0, 0.0], [1.0, 0.0]])
    grid = torch.stack(torch.meshgrid(torch.linspace(-1.5, 1.5, 31), torch.linspace(-0.3, 0.3, 7), indexing="ij"),
                       dim=-1).reshape(-1, 2)
    starts = screen_starts(model, images, mu0, grid, 4, separation=0.25)
    assert starts.shape == (2, 4, 2) and torch.equal(starts[:, 0], mu0)
    assert torch.allclose(starts[:, 1], truth, atol=0.051)  # the grid's nearest pose (0.1 x 0.1 rad cells)
    for b in range(2):
        apart = (starts[b, :, None] - starts[b, None]).abs().amax(dim=2) + torch.eye(4) * 9
        assert bool((apart >= 0.25).all())
    assert torch.equal(screen_starts(model, images, mu0, grid, 1), mu0[:, None])
    with pytest.raises(ValueError, match="at least count - 1 = 3 candidates"):
        screen_starts(model, images, mu0, grid[:2], 4)
    with pytest.raises(ValueError, match="candidates within the joint limits"):
        screen_starts(model, images, mu0, grid + 5.0, 2)


def test_local_candidates_lie_around_each_start_seeded_per_trial():
    mu0 = torch.tensor([[0.3, 0.0], [-0.5, 0.2], [2.08, -0.3]], dtype=torch.float64)
    spread = 0.05
    c = local_candidates(mu0, 4000, spread=spread, seeds=[1, 2, 3], joint_names=TWO_JOINTS)
    assert c.shape == (3, 4000, 2) and c.dtype == torch.float64
    torch.testing.assert_close(c[:2].mean(dim=1), mu0[:2], atol=0.004, rtol=0)
    torch.testing.assert_close(c[:2].std(dim=1), torch.full((2, 2), spread, dtype=torch.float64), atol=0.003, rtol=0)
    upper = JOINT_LIMITS["LShoulderPitch"][1]
    assert float(c[2, :, 0].max()) <= upper and float((c[2, :, 0] == upper).double().mean()) > 0.4  # clipped at the limit
    alone = local_candidates(mu0[1:2], 4000, spread=spread, seeds=[2], joint_names=TWO_JOINTS)
    assert torch.equal(alone[0], c[1])  # a trial's candidates do not depend on its batch
    assert not torch.equal(local_candidates(mu0, 8, spread=spread, seeds=[9, 2, 3], joint_names=TWO_JOINTS)[0], c[0, :8])
    for bad in (dict(spread=0.0, seeds=[1, 2, 3]), dict(spread=float("nan"), seeds=[1, 2, 3]),
                dict(spread=0.1, seeds=[1, 2])):
        with pytest.raises(ValueError, match="spread|one seed per start"):
            local_candidates(mu0, 4, joint_names=TWO_JOINTS, **bad)


def test_screening_each_trials_own_candidates():
    """With (B, C, n) candidates each trial picks among its own: the nearest in image, apart from its start."""
    model = WavyModel().float()
    truth = torch.tensor([[0.3, 0.1], [-0.4, 0.0]])
    images = model(truth)
    mu0 = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    own = torch.tensor([[[0.3, 0.1], [-0.4, 0.0], [0.02, 0.0]], [[0.3, 0.1], [-0.4, 0.0], [0.02, 0.0]]])
    own[1, 0] = torch.tensor([0.9, 0.2])  # trial 1 lacks trial 0's best guess, which it does not need
    starts = screen_starts(model, images, mu0, own, 2, separation=0.1)
    assert torch.equal(starts[:, 1], truth)  # [0.02, 0] is within the separation of the start
    shared = screen_starts(model, images, mu0, own[0], 2, separation=0.1)
    assert torch.equal(shared, starts)
    with pytest.raises(ValueError, match="per-trial candidates"):
        screen_starts(model, images, mu0, own[:1], 2)


def test_best_start_skips_failed_starts():
    errors = torch.tensor([[0.3, 0.1, math.nan], [math.nan, math.nan, math.nan], [0.2, 0.5, 0.2]])
    assert best_start(errors).tolist() == [1, 0, 0]
    with pytest.raises(ValueError, match=r"\(B, K\) with K >= 1"):
        best_start(torch.zeros(3))


def test_multi_start_perception_leaves_a_local_minimum_that_one_start_stays_in():
    from pixelai.benchmark.params import benchmark_params
    from pixelai.benchmark.runner import run_perception

    model = WavyModel().float()
    truth = np.array([[0.3, 0.1], [-0.4, 0.0]])
    images = model(torch.tensor(truth, dtype=torch.float32)).numpy()
    mu0 = truth + [[2 * math.pi / 5, 0.0], [-2 * math.pi / 5, 0.0]]  # the next basins in mu_0
    params = benchmark_params("shaded", "perception", 3)
    one = run_perception(model, images, mu0, truth, params, 300, method="newton")
    assert np.all(np.abs(one["mu"][:, 0] - truth[:, 0]) > 1.0)  # stuck a basin away
    cands = prior_candidates(200, seed=0, mean=(0.0, 0.0), cov=((0.5, 0.0), (0.0, 0.01)), joint_names=TWO_JOINTS)
    multi = run_perception(model, images, mu0, truth, params, 300, method="newton", starts=3, candidates=cands)
    assert np.allclose(multi["mu"], truth, atol=1e-3)
    assert multi["start_index"].tolist() != [0, 0] and np.all(multi["steps_all"] >= multi["steps"])
    assert multi["joint_error"].shape == one["joint_error"].shape and multi["joint_error"][-1].max() < 0.1
    again = run_perception(model, images, mu0, truth, params, 300, method="newton", starts=3, candidates=cands)
    assert np.array_equal(again["mu"], multi["mu"])  # deterministic
    with pytest.raises(ValueError, match="candidates"):
        run_perception(model, images, mu0, truth, params, 300, method="newton", starts=3)
    with pytest.raises(ValueError, match="starts an int >= 1"):
        run_perception(model, images, mu0, truth, params, 300, method="newton", starts=0)


def test_the_summary_says_when_a_run_used_several_starts_or_an_inferred_goal():
    from pixelai.benchmark.report import markdown
    from pixelai.benchmark.run import BenchmarkConfig

    stat = {"mean": 1.0, "std": 0.5}
    joints = {j: stat for j in JOINT_NAMES}
    perception = {"mae_deg": joints, "trials": 500, "steps_median": 40, "seconds": 60.0,
                  "multi_start": {"starts": 4, "kept_another_start": 0.774, "steps_all_median": 177.0}}
    action = {"goal_error_deg": joints, "success_rate": 0.9, "trials": 500, "steps_median": 300, "seconds": 900.0,
              "goal_inference_error_deg": {j: {"mean": 1.5, "std": 0.0} for j in JOINT_NAMES},
              "goal_inference": {"starts": 4, "near_deg": 5.0, "near": 434, "near_succeeded": 425, "failures": 43,
                                 "failures_far_estimate": 34}}
    provenance = {"commit": "0" * 40, "seed": 0, "machine": "m", "cpu_count": 2, "torch": "t",
                  "config": BenchmarkConfig().to_json()}
    text = markdown({"provenance": provenance, "results": {"decoder": {"perception": {"3": perception},
                                                                       "action": {"3": action}}}})
    assert "decoder, level 3: multi-start perception, 4 starts; 77.4% of the trials kept another start" in text
    assert ("the goal inferred from the goal image by perception first (4 starts), its mean absolute error 1.500 / "
            "1.500") in text
    assert ("434 trials had an estimate within 5 deg of the goal on every joint, 425 of them succeed; 34 of the "
            "43 failures had one farther off") in text
    perception.pop("multi_start"), action.pop("goal_inference_error_deg")
    plain = markdown({"provenance": provenance, "results": {"decoder": {"perception": {"3": perception},
                                                                        "action": {"3": action}}}})
    assert "multi-start" not in plain and "inferred" not in plain


def test_goal_inference_breakdown_counts_near_estimates_and_their_successes():
    from pixelai.benchmark.metrics import summarise_goal_inference

    goal = np.zeros((4, 4))
    off = np.radians([[1, 1, 1, 1], [1, 6, 1, 1], [1, 1, 1, 1], [9, 0, 0, 0]])  # estimates: near, far, near, far
    q = np.radians([[0, 0, 0, 1], [0, 0, 0, 0], [3, 0, 0, 0], [0, 0, 2.5, 0]])  # success, success, fail, fail
    g = summarise_goal_inference(goal + off, q, goal, np.zeros(4, dtype=bool))
    assert g == {"near_deg": 5.0, "near": 2, "near_succeeded": 1, "failures": 2, "failures_far_estimate": 1}
    failed = np.array([True, False, False, False])  # a failed trial never counts as a success
    assert summarise_goal_inference(goal + off, q, goal, failed)["near_succeeded"] == 0
    assert summarise_goal_inference(goal + off, q, goal, failed.astype(int)) == \
        summarise_goal_inference(goal + off, q, goal, failed)  # 0/1 flags as read from a CSV
