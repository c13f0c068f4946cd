"""Active inference: the agent and the closed loop on toy models and an integrator world."""

import dataclasses

import numpy as np
import pytest
import torch

from pixelai import JOINT_NAMES, ActiveInferenceAgent, DivergenceError, ForwardModel, InferenceParams, run_closed_loop

from .toy_models import TWO_JOINTS, LinearModel, PoisonModel, SmoothModel


class IntegratorWorld:
    """q <- q + a dt, seen through a forward model: observation g(q) (1, H, W)."""

    def __init__(self, model):
        self.model = model
        self.q = None

    def reset(self, q):
        self.q = np.array(q, dtype=np.float64)
        return self.observation()

    def step(self, velocity, dt):
        self.q = self.q + np.asarray(velocity) * dt
        return self.observation()

    def observation(self):
        with torch.no_grad():
            return self.model(torch.tensor(self.q)[None])[0].numpy()

    @property
    def joint_angles(self):
        return self.q.copy()


PARAMS = InferenceParams(sigma_v=1e-3, beta=100.0, k=0.1, dt=0.1)  # toy scale; clip 2 deg, min command 0.002 rad
Q0, GOAL = np.array([0.2, 0.1]), np.array([0.4, 0.3])


def closed_loop(model=None, q0=Q0, goal=GOAL, steps=600, params=PARAMS, **kw):
    model = model or LinearModel()
    worlds = [IntegratorWorld(LinearModel()) for _ in range(np.atleast_2d(q0).shape[0])]
    q0_t = torch.as_tensor(np.atleast_2d(q0), dtype=torch.float64)
    return run_closed_loop(ActiveInferenceAgent(model, params), worlds, q0, goal, steps, mu0=q0_t, **kw)


def test_attractor_drives_belief_and_integrator_to_the_goal():
    log = closed_loop()
    assert log.q.shape == (601, 1, 2) and log.mu.shape == (601, 1, 2) and log.action.shape == (600, 1, 2)
    assert log.visual_error.shape == (600, 1) and log.goal_image_error.shape == (601, 1)
    np.testing.assert_allclose(log.q[-1, 0], GOAL, atol=0.01)
    np.testing.assert_allclose(log.mu[-1, 0], GOAL, atol=0.01)
    np.testing.assert_allclose(log.goal_error, np.abs(log.q - GOAL))
    assert log.goal_error[-1].max() < 0.1 * log.goal_error[0].max()
    assert log.goal_image_error[-1, 0] < 1e-3 * log.goal_image_error[0, 0]
    np.testing.assert_allclose(log.q[1:], log.q[:-1] + log.action * PARAMS.dt)  # what was sent was executed
    assert not log.failed.any() and log.messages == []


def test_goal_image_gives_the_same_run_as_goal_angles():
    model = LinearModel()
    goal_image = IntegratorWorld(model).reset(GOAL)
    by_angles, by_image = closed_loop(model, steps=50), closed_loop(model, goal=goal_image, steps=50)
    np.testing.assert_allclose(by_image.q, by_angles.q)
    assert np.isnan(by_image.goal_error).all()
    np.testing.assert_allclose(by_image.goal_image_error, by_angles.goal_image_error)


def test_action_clip_and_minimum_command_hold():
    log = closed_loop(q0=np.array([-0.3, -0.2]), goal=np.array([0.5, 0.6]))  # far: the clip acts
    np.testing.assert_allclose(log.q[-1, 0], [0.5, 0.6], atol=0.01)
    step = np.abs(log.action * PARAMS.dt)
    assert step.max() <= PARAMS.action_clip + 1e-12
    assert np.isclose(step, PARAMS.action_clip).any()  # the clip was active
    sent = step[step > 0]
    assert sent.min() >= PARAMS.min_command
    assert (step == 0).any()  # and so was the minimum command


def test_one_step_is_algorithm_1():
    model, p = LinearModel(), InferenceParams(sigma_v=0.5, beta=2.0, sigma_mu=4.0, k=0.3, dt=0.1, min_command=0.0)
    A = model.A
    mu0, q = torch.tensor([[0.1, 0.2]], dtype=torch.float64), torch.tensor([[0.15, 0.1]], dtype=torch.float64)
    rho = model(torch.tensor([[0.3, 0.3]], dtype=torch.float64)).detach()
    x = model(q).detach()
    agent = ActiveInferenceAgent(model, p)
    agent.reset(mu0, goal=rho)
    out = agent.step(x)
    g = model(mu0).detach()
    e_v, e_f = (x - g).flatten(1), p.beta * (rho - g).flatten(1)
    mu_dot = p.k * e_v @ A / p.sigma_v + e_f @ A / p.sigma_mu
    a_dot = -(e_v @ A / p.sigma_v) * p.dt
    torch.testing.assert_close(out.mu, mu0 + p.dt * mu_dot)
    torch.testing.assert_close(out.action, p.dt * a_dot)
    torch.testing.assert_close(out.visual_error, (e_v ** 2).mean(1))
    torch.testing.assert_close(out.goal_error, ((rho - g) ** 2).flatten(1).mean(1))
    assert agent.steps == 1


def test_without_goal_the_action_moves_the_arm_to_the_belief():
    log = closed_loop(goal=None, steps=400, params=InferenceParams(sigma_v=1e-3, k=1e-3, dt=0.1))
    np.testing.assert_allclose(log.q[-1, 0], log.mu[-1, 0], atol=0.01)
    np.testing.assert_allclose(log.mu[-1, 0], Q0, atol=0.01)  # the belief stays (K small)
    assert np.isnan(log.goal_image_error).all() and np.isnan(log.goal_error).all()


def test_batch_equals_separate_runs():
    q0 = np.array([[0.2, 0.1], [0.0, 0.3], [0.3, -0.1]])
    goal = np.array([[0.4, 0.3], [0.1, 0.0], [0.2, 0.2]])
    batch = closed_loop(q0=q0, goal=goal, steps=80)
    for i in range(3):
        single = closed_loop(q0=q0[i], goal=goal[i], steps=80)
        np.testing.assert_allclose(batch.mu[:, i], single.mu[:, 0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(batch.q[:, i], single.q[:, 0], rtol=0, atol=1e-12)


def test_shared_goal_image_is_broadcast():
    model = LinearModel()
    goal = torch.as_tensor(IntegratorWorld(model).reset(GOAL))[None]  # (1, 1, 3, 4)
    agent = ActiveInferenceAgent(model, PARAMS)
    agent.reset(torch.tensor([[0.2, 0.1], [0.0, 0.0]], dtype=torch.float64), goal=goal)
    assert agent.goal.shape == (2, 1, 3, 4)


# -- divergence and bad input ---------------------------------------------------------------------
def test_divergence_raises_for_one_trial_and_is_reported_in_batches():
    model = PoisonModel()
    with pytest.raises(DivergenceError, match="trial 0 diverged at step 0: the belief"):
        closed_loop(model, q0=[1.5, 0.0], steps=5)
    log = closed_loop(model, q0=np.array([[0.2, 0.1], [1.5, 0.0]]), goal=np.array([[0.4, 0.3], [0.4, 0.3]]), steps=20)
    assert log.failed.tolist() == [False, True]
    assert log.messages == ["trial 1 diverged at step 0: the belief has NaN or inf (lower dt or K, or raise Sigma_v)"]
    assert np.isnan(log.mu[1:, 1]).all() and np.isfinite(log.mu[:, 0]).all()
    assert (log.action[:, 1] == 0).all() and (log.q[:, 1] == [1.5, 0.0]).all()  # the failed world is left alone
    assert np.isnan(log.visual_error[1:, 1]).all()
    np.testing.assert_allclose(log.q[:, 0], closed_loop(q0=[0.2, 0.1], steps=20).q[:, 0])


def test_overflowing_update_is_named():
    agent = ActiveInferenceAgent(LinearModel(), InferenceParams(sigma_v=1e-320, dt=0.1))  # e_v / Sigma_v overflows
    agent.reset(torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(DivergenceError, match="trial 0 diverged at step 0: the belief"):
        agent.step(torch.full((1, 1, 3, 4), 0.0, dtype=torch.float64))


@pytest.mark.parametrize("obs, match", [
    (np.full((1, 1, 4, 3), 0.5), r"Expected observation of shape \(B=1, 1, 3, 4\); got shape \(1, 1, 4, 3\)"),
    (np.full((1, 1, 3, 4), 2.0), r"Expected observation in \[0, 1\]; got values in \[2, 2\]"),
    (np.full((1, 1, 3, 4), np.nan), r"Expected finite observation; got NaN or inf in rows \[0\]"),
])
def test_bad_observations_raise(obs, match):
    agent = ActiveInferenceAgent(LinearModel(), PARAMS)
    agent.reset(torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match=match):
        agent.step(obs)


def test_misuse_raises():
    model = LinearModel()
    with pytest.raises(RuntimeError, match="Expected reset"):
        ActiveInferenceAgent(model, PARAMS).step(np.full((1, 1, 3, 4), 0.5))
    agent = ActiveInferenceAgent(model, PARAMS)
    with pytest.raises(ValueError, match=r"Expected goal of shape \(B=2, 1, 3, 4\); got shape \(2, 1, 4, 3\)"):
        agent.reset(torch.zeros(2, 2, dtype=torch.float64), goal=torch.full((2, 1, 4, 3), 0.5))
    with pytest.raises(ValueError, match="Expected a model with an input_scale"):
        ActiveInferenceAgent(model, InferenceParams.paper("action", 1)).reset(torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="Expected params as an InferenceParams"):
        ActiveInferenceAgent(model, {"sigma_v": 1.0})
    with pytest.raises(ValueError, match=r"Expected q0 of shape \(1, 2\)"):
        closed_loop(q0=[0.1, 0.2, 0.3])
    fresh = ActiveInferenceAgent(model, PARAMS)
    for what in (lambda: fresh.action_ridges, lambda: fresh.blurred, lambda: fresh.keep([0])):
        with pytest.raises(RuntimeError, match="Expected reset"):
            what()
    for bad in (dict(clamp_to_limits="False"), dict(max_step="0.05"), dict(action_ridge=True, method="newton")):
        with pytest.raises(ValueError, match="Expected (clamp_to_limits|max_step|action_ridge)"):
            ActiveInferenceAgent(model, PARAMS, **bad)


def test_keep_takes_indices_or_a_bool_mask():
    agent = ActiveInferenceAgent(LinearModel(), PARAMS)
    mu0 = torch.tensor([[0.1, 0.0], [0.2, 0.0], [0.3, 0.0]], dtype=torch.float64)
    agent.reset(mu0)
    agent.keep(torch.tensor([False, True, True]))  # a mask, not the indices 0, 1, 1
    assert torch.equal(agent.mu, mu0[1:])
    agent.keep(np.array([1]))
    assert torch.equal(agent.mu, mu0[2:])
    for bad, match in ((torch.tensor([True, False]), r"bool mask of shape \(1,\)"), ([1], r"in \[0, 1\)"),
                       ([-1], r"in \[0, 1\)"), ([0.0], "int indices")):
        with pytest.raises(ValueError, match=match):
            agent.keep(bad)
    agent.keep([])
    assert agent.mu.shape == (0, 2)


# -- the simulated NAO ----------------------------------------------------------------------------
class NaoLinear(ForwardModel):
    """A linear stand-in for the decoder at the NAO's image size (4 joints, 56x80)."""

    def __init__(self):
        super().__init__()
        gen = torch.Generator().manual_seed(0)
        self.register_buffer("A", torch.randn(56 * 80, 4, generator=gen) * 0.05)

    def predict(self, mu):
        return torch.sigmoid(mu @ self.A.T).reshape(-1, 1, 56, 80)


def test_closed_loop_drives_nao_worlds():
    pytest.importorskip("pybullet")
    from renderers.nao_world import NaoWorld

    q0 = np.array([[0.54229, -0.003462, 0.13411, -0.70217], [0.5, 0.1, 0.2, -0.8]])
    goal = q0 + np.array([0.1, 0.05, -0.1, 0.1])
    params = InferenceParams.tuned("action", 1)
    with NaoWorld() as w0, NaoWorld() as w1:
        log = run_closed_loop(ActiveInferenceAgent(NaoLinear(), params), [w0, w1], q0, goal, 3)
    assert log.q.shape == (4, 2, 4) and log.goal_image_error.shape == (4, 2) and not log.failed.any()
    np.testing.assert_allclose(log.q[0], q0)
    lower, upper = NaoWorld.lower, NaoWorld.upper
    np.testing.assert_allclose(log.q[1:], np.clip(log.q[:-1] + log.action * params.dt, lower, upper), atol=1e-12)
    assert log.goal_image_error[0].min() > 0


def test_worlds_of_other_joints_or_another_count_of_beliefs_are_refused():
    class ReversedWorld(IntegratorWorld):
        joint_names = tuple(reversed(JOINT_NAMES))

    world = ReversedWorld(NaoLinear())
    with pytest.raises(ValueError, match="Expected worlds with the model's joints .*; got ReversedWorld with"):
        run_closed_loop(ActiveInferenceAgent(NaoLinear(), InferenceParams.tuned("action", 1)), [world],
                        np.zeros(4), None, 1)
    with pytest.raises(ValueError, match=r"Expected mu0 of shape \(B=1, 4\), one belief per world; got shape \(2, 4\)"):
        run_closed_loop(ActiveInferenceAgent(NaoLinear(), InferenceParams.tuned("action", 1)), [IntegratorWorld(NaoLinear())],
                        np.zeros(4), None, 1, mu0=torch.zeros(2, 4))


def test_action_damping_settles_the_arm_faster():
    """Without damping a integrates the error twice (a spring between q and mu, damped only
    through the belief); damping by the velocity sent settles the arm at the goal sooner, and a
    joint held by the minimum command still integrates until it moves (it ends at the goal)."""
    from dataclasses import replace

    undamped = closed_loop(steps=400)
    damped = closed_loop(steps=400, params=replace(PARAMS, action_damping=1.0))
    err_undamped = np.abs(undamped.q[:, 0] - GOAL).max(axis=1)
    err_damped = np.abs(damped.q[:, 0] - GOAL).max(axis=1)
    assert err_undamped[100] > 0.01 and err_damped[100] < 0.001
    assert err_damped[-1] < 0.001 and np.ptp(damped.q[-100:], axis=0).max() < 1e-9


def test_action_damping_is_validated():
    with pytest.raises(ValueError, match="action_damping"):
        InferenceParams(sigma_v=1.0, action_damping=-1.0)


def _newton_run(model, world_model, jacobian_tol, steps=800, q0=Q0, goal=GOAL):
    # no minimum command: its dead zone would stop the arm at a path-dependent point
    params = InferenceParams(sigma_v=0.05, beta=2.0, k=1e-3, dt=0.05, action_damping=2.0, min_command=0.0)
    agent = ActiveInferenceAgent(model, params, method="newton", jacobian_tol=jacobian_tol)
    worlds = [IntegratorWorld(world_model) for _ in range(np.atleast_2d(q0).shape[0])]
    return run_closed_loop(agent, worlds, q0, goal, steps, mu0=torch.as_tensor(np.atleast_2d(q0))), agent


def test_jacobian_reuse_is_exact_for_a_linear_model():
    full, _ = _newton_run(LinearModel(), LinearModel(), 0.0)
    reused, _ = _newton_run(LinearModel(), LinearModel(), 0.05)
    np.testing.assert_allclose(reused.mu, full.mu, atol=1e-9)
    np.testing.assert_allclose(reused.q, full.q, atol=1e-9)


def test_jacobian_reuse_keeps_the_fixed_point_and_saves_jacobians(monkeypatch):
    import pixelai.agent

    q0, goal = np.array([[0.2, 0.1], [0.0, -0.1]]), np.array([[0.3, 0.25], [0.15, 0.05]])
    full, _ = _newton_run(SmoothModel(), SmoothModel(), 0.0, q0=q0, goal=goal)
    rows = []
    real = pixelai.agent.jacobian_forward
    monkeypatch.setattr(pixelai.agent, "jacobian_forward", lambda model, mu: rows.append(len(mu)) or real(model, mu))
    reused, agent = _newton_run(SmoothModel(), SmoothModel(), 0.02, q0=q0, goal=goal)
    np.testing.assert_allclose(full.q[-1], goal, atol=2e-3)
    np.testing.assert_allclose(reused.q[-1], full.q[-1], atol=1e-6)  # exact gradients: the same fixed point
    np.testing.assert_allclose(reused.mu[-1], full.mu[-1], atol=1e-6)
    assert not np.allclose(reused.mu[1:40], full.mu[1:40], atol=1e-6)  # but a different path: J was reused
    assert 2 < sum(rows) < 0.05 * 800 * 2  # Jacobians of trial rows: a few, against 1600 without reuse
    agent.keep([1])
    assert agent._jac.shape[0] == 1 and agent._jac_at.shape == (1, 2)


@pytest.mark.parametrize("kw", [dict(jacobian_tol=-0.1, method="newton"), dict(jacobian_tol=float("nan"), method="newton"),
                                dict(jacobian_tol=0.01, method="gradient")])
def test_jacobian_tol_is_validated(kw):
    with pytest.raises(ValueError, match="jacobian_tol"):
        ActiveInferenceAgent(LinearModel(), PARAMS, **kw)


@pytest.mark.parametrize("max_step", [0.05, 1.0])
def test_newton_displacements_are_limited_to_the_trust_region(max_step):
    model = LinearModel()
    params = InferenceParams(sigma_v=1.0, k=1.0, beta=0.0, dt=0.1)
    agent = ActiveInferenceAgent(model, params, method="newton", max_step=max_step)
    mu0 = torch.tensor([[0.0, 0.0]], dtype=torch.float64)
    agent.reset(mu0)
    with torch.no_grad():
        out = agent.step(model(torch.tensor([[0.3, -0.2]], dtype=torch.float64)))
    shift = torch.tensor([[0.3, -0.2]], dtype=torch.float64).clamp(-max_step, max_step)  # Newton: exact for a linear g
    tol = dict(rtol=3e-3, atol=1e-12)  # the Levenberg-Marquardt damping (1e-3) shortens the unclamped step
    torch.testing.assert_close(out.mu, mu0 + params.dt * params.k * shift / params.sigma_v, **tol)
    torch.testing.assert_close(agent.a, -params.dt * params.dt * shift / params.sigma_v, **tol)
    with pytest.raises(ValueError, match="max_step"):
        ActiveInferenceAgent(model, params, method="newton", max_step=0.0)


class WarpedWorldModel(LinearModel):
    """The world's images: LinearModel plus a pose-dependent pattern the agent's model lacks."""

    def predict(self, mu):
        pattern = torch.linspace(-1.0, 1.0, 12, dtype=mu.dtype).reshape(1, 1, 3, 4)
        return super().predict(mu) + 0.05 * torch.sin(6 * mu[:, :1]).reshape(-1, 1, 1, 1) * pattern


@pytest.mark.parametrize("method", ["newton", "gradient"])
def test_goal_action_error_is_driven_by_the_goal_image_alone(method):
    """With the model wrong about the world, the paper's action (x - g(mu)) is also driven by the
    model's error at the belief: an arm that starts at its goal is moved away and comes back.
    action_error="goal" (x - rho) sends nothing while the observation is the goal image; from
    elsewhere both settle at the goal (with a small K their fixed points coincide)."""
    if method == "newton":
        params = InferenceParams(sigma_v=0.05, beta=2.0, k=1e-3, dt=0.05, action_damping=2.0, min_command=0.0)
    else:
        params = InferenceParams(sigma_v=1e-3, beta=100.0, k=0.1, dt=0.1, action_damping=1.0, min_command=0.0)

    def run(action_error, q0, steps):
        agent = ActiveInferenceAgent(LinearModel(), params, method=method, action_error=action_error)
        return run_closed_loop(agent, [IntegratorWorld(WarpedWorldModel())], q0, GOAL, steps,
                               mu0=torch.as_tensor(q0[None]))

    assert np.abs(run("goal", GOAL, 100).q - GOAL).max() == 0.0
    assert np.abs(run("prediction", GOAL, 100).q - GOAL).max() > 1e-3
    for action_error in ("prediction", "goal"):
        np.testing.assert_allclose(run(action_error, Q0, 1500).q[-1, 0], GOAL, atol=1e-3)


def test_action_error_is_validated():
    with pytest.raises(ValueError, match="action_error"):
        ActiveInferenceAgent(LinearModel(), PARAMS, action_error="target")


class WeakJointModel(LinearModel):
    """LinearModel whose second joint the image barely shows (its column of A scaled by 1e-3)."""

    def __init__(self):
        super().__init__()
        self.A[:, 1] *= 1e-3


def test_action_ridge_damps_only_the_direction_the_model_barely_sees():
    """action_ridge r: the action's Newton displacement is (J^T J + r mean(diag) I)^-1 J^T (x - rho):
    the well seen joint moves as before, the barely seen one by s^2 / (s^2 + r mean(diag))."""
    model = WeakJointModel()
    params = InferenceParams(sigma_v=1.0, k=1.0, beta=0.0, dt=0.1, min_command=0.0)
    q0 = torch.tensor([[0.0, 0.0]], dtype=torch.float64)
    offset = torch.tensor([[0.01, 0.01]], dtype=torch.float64)  # inside the trust region

    def first_action(ridge):
        agent = ActiveInferenceAgent(model, params, method="newton", action_error="goal", action_ridge=ridge)
        with torch.no_grad():
            agent.reset(q0, goal=model(q0 - offset))
            agent.step(model(q0))
        return agent.a[0]

    j = model.A
    h = j.T @ j
    ridge = 0.01
    expected = -params.dt ** 2 / params.sigma_v * torch.linalg.solve(
        h + torch.diag(1e-3 * torch.diagonal(h) + ridge * torch.diagonal(h).mean()), h @ offset[0])
    torch.testing.assert_close(first_action(ridge), expected, rtol=1e-6, atol=1e-15)
    plain = first_action(0.0)
    ratio = first_action(ridge) / plain
    assert 0.99 < float(ratio[0]) <= 1.0
    assert float(ratio[1]) < 0.01


@pytest.mark.parametrize("kw", [dict(action_ridge=-0.1, method="newton"), dict(action_ridge=float("nan"), method="newton"),
                                dict(action_ridge=0.01, method="gradient")])
def test_action_ridge_is_validated(kw):
    with pytest.raises(ValueError, match="action_ridge"):
        ActiveInferenceAgent(LinearModel(), PARAMS, **kw)


def test_predicted_error_reduction_is_exact_for_a_linear_world():
    from pixelai.free_energy import jacobian_forward, mean_squared, predicted_error_reduction

    model = LinearModel()
    q, dq = torch.tensor([[0.1, -0.2], [0.0, 0.3]], dtype=torch.float64), torch.tensor([[0.02, 0.01], [-0.03, 0.0]],
                                                                                         dtype=torch.float64)
    rho = model(torch.tensor([[0.3, 0.0]], dtype=torch.float64))
    with torch.no_grad():
        e = model(q) - rho
        jac = jacobian_forward(model, q)[1]
        torch.testing.assert_close(predicted_error_reduction(jac, e, dq), mean_squared(e) - mean_squared(model(q + dq) - rho))


def test_adapt_action_ridge_follows_the_gain_ratio():
    from pixelai.free_energy import adapt_action_ridge

    ridge = torch.tensor([0.0, 0.04, 1.0, 0.04, 0.02, 0.04, 0.04])
    actual = torch.tensor([0.0, -1.0, 0.1, 1.0, 1.0, 0.5, 5e-6])
    predicted = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1e-5])
    new = adapt_action_ridge(ridge, actual, predicted, floor=2e-5, base=0.0, start=0.01, largest=1.0)
    # no fall: up from 0 to start; a rise: x4; at the top it stays; as predicted: /4; below start:
    # back to base; ratio 1/2: unchanged; predicted fall under the floor: not judged
    torch.testing.assert_close(new, torch.tensor([0.01, 0.16, 1.0, 0.01, 0.0, 0.04, 0.04]))
    assert float(adapt_action_ridge(torch.tensor([0.05]), torch.tensor([1.0]), torch.tensor([1.0]), floor=2e-5,
                                    base=0.05, start=0.01, largest=1.0)) == pytest.approx(0.05)  # never below action_ridge


class FlippedWeakJointModel(LinearModel):
    """LinearModel whose second joint the image shows weakly (column x 0.03); flip=True: with the
    opposite sign, the world that the agent's unflipped model gets wrong."""

    def __init__(self, flip=False):
        super().__init__()
        self.A[:, 1] *= -0.03 if flip else 0.03


TRUST_PARAMS = InferenceParams(sigma_v=0.05, beta=2.0, k=1e-3, dt=0.05, action_damping=2.0, min_command=0.0)


def _trust_run(world_models, window, q0, goal, steps=400):
    agent = ActiveInferenceAgent(FlippedWeakJointModel(), TRUST_PARAMS, method="newton", action_error="goal",
                                 action_trust_window=window, action_trust_floor=1e-12)  # the toy's tiny errors
    worlds = [IntegratorWorld(m) for m in world_models]
    return run_closed_loop(agent, worlds, q0, goal, steps, mu0=torch.as_tensor(np.atleast_2d(q0))), agent


def test_action_trust_window_leaves_a_world_that_answers_the_model_alone():
    plain, _ = _trust_run([FlippedWeakJointModel()], 0, Q0, GOAL)
    trusted, agent = _trust_run([FlippedWeakJointModel()], 10, Q0, GOAL)
    np.testing.assert_array_equal(trusted.q, plain.q)
    assert float(agent.action_ridges[0]) == 0.0


def test_action_trust_window_damps_the_direction_the_world_does_not_answer():
    """The world shows joint 2 with the opposite sign of the model's: the plain Newton action runs
    joint 2 away from its goal, the adapted ridge holds it while joint 1 still reaches its goal.
    In a batch, a trial whose world agrees with the model keeps the plain action."""
    q0, goal = np.array([[0.0, 0.0], [0.0, 0.0]]), np.array([[0.1, 0.0], [0.1, 0.0]])
    worlds = [FlippedWeakJointModel(flip=True), FlippedWeakJointModel()]
    plain, _ = _trust_run(worlds, 0, q0, goal, steps=800)
    trusted, agent = _trust_run(worlds, 10, q0, goal, steps=800)
    assert abs(plain.q[-1, 0, 1]) > 0.5
    assert abs(trusted.q[-1, 0, 1]) < 0.1 * abs(plain.q[-1, 0, 1])
    assert abs(trusted.q[-1, 0, 0] - 0.1) < 0.01
    assert float(agent.action_ridges[0]) > 0.0 and float(agent.action_ridges[1]) == 0.0
    np.testing.assert_array_equal(trusted.q[:, 1], plain.q[:, 1])
    agent.keep([0])
    assert agent.action_ridges.shape == (1,)


@pytest.mark.parametrize("kw", [dict(action_trust_window=-1), dict(action_trust_window=2.5),
                                dict(action_trust_window=10, action_error="prediction"),
                                dict(action_trust_window=10, method="gradient")])
def test_action_trust_window_is_validated(kw):
    with pytest.raises(ValueError, match="action_trust_window"):
        ActiveInferenceAgent(LinearModel(), PARAMS, **{"method": "newton", "action_error": "goal", **kw})


class BlobModel(ForwardModel):
    """A narrow Gaussian blob (std 1 px) on a 9 x 40 image whose column is 10 + 50 mu_0 and row
    4 + 10 mu_1: a silhouette that has left the goal's has no overlap with it to pull on."""

    joint_names = TWO_JOINTS
    image_shape = (9, 40)

    def predict(self, mu):
        rows = torch.arange(9, dtype=mu.dtype).view(1, 9, 1)
        cols = torch.arange(40, dtype=mu.dtype).view(1, 1, 40)
        u, v = (10 + 50 * mu[:, 0]).view(-1, 1, 1), (4 + 10 * mu[:, 1]).view(-1, 1, 1)
        return torch.exp(-0.5 * ((cols - u) ** 2 + (rows - v) ** 2)).unsqueeze(1)


BLOB_PARAMS = InferenceParams(sigma_v=0.05, beta=2.0, k=0.1, dt=0.05, action_damping=2.0, min_command=0.0)


def _blob_run(blur, steps=600):
    agent = ActiveInferenceAgent(BlobModel(), BLOB_PARAMS, method="newton", action_error="goal", action_blur=blur)
    q0, goal = np.array([0.0, 0.0]), np.array([0.2, 0.0])  # 10 px apart
    return run_closed_loop(agent, [IntegratorWorld(BlobModel())], q0, goal, steps, mu0=torch.zeros(1, 2, dtype=torch.float64))


def test_action_blur_pulls_a_silhouette_that_does_not_overlap_the_goal():
    """Plain goal error: J^T (x - rho) = 0 where the blobs do not overlap, the arm stays put.
    Blurred (4 px): the spread edges overlap, the arm reaches the goal, and x = rho stays the fixed point."""
    plain = _blob_run(0.0)
    assert np.abs(plain.q[-1, 0] - plain.q[0, 0]).max() < 1e-3
    blurred = _blob_run(4.0)
    np.testing.assert_allclose(blurred.q[-1, 0], [0.2, 0.0], atol=1e-3)
    assert blurred.goal_image_error[-1, 0] < 1e-6


@pytest.mark.parametrize("method", ["newton", "gradient"])
def test_action_blur_descends_the_blurred_error(method):
    """First action with action_blur s: Newton (BJ)^T (BJ) displacement on B (x - rho), or the
    gradient J^T B B (x - rho), B the filter's matrix."""
    from pixelai.image_blur import GaussianBlur

    model = LinearModel(image_shape=(6, 8))
    params = InferenceParams(sigma_v=1.0, k=1.0, beta=0.0, dt=0.1, min_command=0.0)
    q0 = torch.tensor([[0.0, 0.0]], dtype=torch.float64)
    offset = torch.tensor([[0.01, -0.02]], dtype=torch.float64)
    agent = ActiveInferenceAgent(model, params, method=method, action_error="goal", action_blur=1.5)
    agent.reset(q0, goal=model(q0 - offset).detach())
    agent.step(model(q0).detach())
    b = GaussianBlur(1.5)(torch.eye(48, dtype=torch.float64).reshape(48, 1, 6, 8)).reshape(48, 48).T
    bj, e = b @ model.A, model.A @ offset[0]
    if method == "newton":
        h = bj.T @ bj
        act = torch.linalg.solve(h + torch.diag(1e-3 * torch.diagonal(h)), bj.T @ (b @ e))
    else:
        act = model.A.T @ (b @ (b @ e))
    torch.testing.assert_close(agent.a[0], -params.dt ** 2 / params.sigma_v * act, rtol=1e-6, atol=1e-15)


def _newton_action(jac, e):
    h = jac.T @ jac
    return torch.linalg.solve(h + torch.diag(1e-3 * torch.diagonal(h)), jac.T @ e)


def test_action_blur_when_still_starts_unblurred_and_switches_each_trial_once_still():
    """action_blur 1.5 with action_blur_when_still 3: a trial acts on the unblurred error (Newton
    on J) until it has sent no command for 3 steps in a row, then on the blurred one (Newton on
    BJ); each trial switches on its own, and the switch is kept through keep()."""
    from pixelai.image_blur import GaussianBlur

    model = LinearModel(image_shape=(6, 8))
    params = InferenceParams(sigma_v=1.0, k=1.0, beta=0.0, dt=0.1, min_command=0.0)
    q0 = torch.zeros(2, 2, dtype=torch.float64)
    offset = torch.tensor([[0.01, 0.03], [0.02, -0.04]], dtype=torch.float64)
    goal = model(q0 - offset).detach()
    agent = ActiveInferenceAgent(model, params, method="newton", action_error="goal", action_blur=1.5,
                                 action_blur_when_still=3)
    agent.reset(q0, goal=goal)
    b = GaussianBlur(1.5)(torch.eye(48, dtype=torch.float64).reshape(48, 1, 6, 8)).reshape(48, 48).T
    e = offset @ model.A.T  # (2, 48): x - rho where the arm is at q0
    seen = torch.cat([goal[:1], model(q0[1:]).detach()])  # trial 0 sees its goal: no command, still
    agent.step(seen)
    torch.testing.assert_close(agent.a[1], -params.dt ** 2 * _newton_action(model.A, e[1]), rtol=1e-6, atol=1e-15)
    for _ in range(2):
        agent.step(seen)
    assert agent.blurred.tolist() == [True, False] and agent.a[0].abs().max() == 0
    sigma = agent.sigma_v[0].item()
    agent.step(model(q0).detach())  # trial 0 now off its goal: the blurred Newton displacement
    torch.testing.assert_close(agent.a[0], -params.dt ** 2 / sigma * _newton_action(b @ model.A, b @ e[0]),
                               rtol=1e-6, atol=1e-15)
    agent.keep([1, 0])
    assert agent.blurred.tolist() == [False, True]


def test_action_blur_when_still_frees_a_blob_that_does_not_overlap_its_goal():
    """The blob 10 px from its goal: the unblurred error gives no pull, so the arm is still; after
    action_blur_when_still steps it acts on the blurred error and reaches the goal."""
    params = dataclasses.replace(BLOB_PARAMS, min_command=1e-4)  # the unblurred pull is not 0, but far below this
    agent = ActiveInferenceAgent(BlobModel(), params, method="newton", action_error="goal", action_blur=4.0,
                                 action_blur_when_still=20)
    q0, goal = np.array([0.0, 0.0]), np.array([0.2, 0.0])
    log = run_closed_loop(agent, [IntegratorWorld(BlobModel())], q0, goal, 600,
                          mu0=torch.zeros(1, 2, dtype=torch.float64))
    assert np.abs(log.q[20, 0] - q0).max() < 1e-6  # still while unblurred
    np.testing.assert_allclose(log.q[-1, 0], [0.2, 0.0], atol=1e-3)
    assert log.goal_image_error[-1, 0] < 1e-6 and agent.blurred.tolist() == [True]


@pytest.mark.parametrize("side", ["lower", "upper"])
def test_action_limit_tol_holds_a_joint_pushed_past_its_limit_out_of_the_newton_solve(side):
    """LShoulderRoll's belief at a limit, the goal past it: without action_limit_tol the Newton
    displacement moves both joints (the roll's part the world would not execute); with it the roll
    is held (no command) and LShoulderPitch takes the one-joint Newton displacement. A goal back
    inside the limit is not held."""
    model = LinearModel(image_shape=(6, 8))
    params = InferenceParams(sigma_v=1.0, k=1.0, beta=0.0, dt=0.1, min_command=0.0)
    limit = -0.314159 if side == "lower" else 1.32645
    out = -1.0 if side == "lower" else 1.0  # the direction past the limit
    q0 = torch.tensor([[0.1, limit]], dtype=torch.float64)

    def first_action(offset, tol):
        agent = ActiveInferenceAgent(model, params, method="newton", action_error="goal", action_limit_tol=tol)
        agent.reset(q0, goal=model(q0 + offset).detach())  # the goal is where q0 + offset is seen
        agent.step(model(q0).detach())
        return agent.a[0] / params.dt  # a velocity: a dt is the displacement sent

    past = torch.tensor([[0.02, 0.03 * out]], dtype=torch.float64)
    e = -(past[0] @ model.A.T)  # x - rho
    free = first_action(past, 0.0)
    assert free[1] * out > 0  # the plain Newton step would push the roll past its limit
    held = first_action(past, 1e-3)
    a0 = model.A[:, :1]
    pitch_only = torch.linalg.solve(a0.T @ a0 * (1 + 1e-3), a0.T @ e)
    torch.testing.assert_close(held, torch.stack([-params.dt * pitch_only[0], held.new_zeros(())]),
                               rtol=1e-5, atol=1e-12)
    inside = torch.tensor([[0.02, -0.03 * out]], dtype=torch.float64)
    torch.testing.assert_close(first_action(inside, 1e-3), first_action(inside, 0.0))


@pytest.mark.parametrize("kw", [dict(action_limit_tol=-1e-3), dict(action_limit_tol=float("nan")),
                                dict(action_limit_tol=True), dict(action_limit_tol=1e-3, method="gradient"),
                                dict(action_limit_tol=1e-3, clamp_to_limits=False)])
def test_action_limit_tol_is_validated(kw):
    with pytest.raises(ValueError, match="action_limit_tol"):
        ActiveInferenceAgent(LinearModel(), PARAMS, **{"method": "newton", "action_error": "goal", **kw})


@pytest.mark.parametrize("kw", [dict(action_blur_when_still=-1), dict(action_blur_when_still=2.5),
                                dict(action_blur_when_still=True), dict(action_blur_when_still=5, action_blur=0.0)])
def test_action_blur_when_still_is_validated(kw):
    with pytest.raises(ValueError, match="action_blur_when_still"):
        ActiveInferenceAgent(LinearModel(), PARAMS, **{"method": "newton", "action_error": "goal", "action_blur": 2.0,
                                                       **kw})


@pytest.mark.parametrize("kw", [dict(action_blur=-1.0), dict(action_blur=float("nan")), dict(action_blur=True),
                                dict(action_blur=2.0, action_error="prediction")])
def test_action_blur_is_validated(kw):
    with pytest.raises(ValueError, match="action_blur"):
        ActiveInferenceAgent(LinearModel(), PARAMS, **{"method": "newton", "action_error": "goal", **kw})


def test_efference_copy_moves_the_belief_by_the_command_sent():
    """One step: the belief with efference_copy is the belief without it plus the command sent x dt
    (the paper's mu_dot[0] = mu[1] + ..., with mu[1] the command); the commands are the same."""
    model = LinearModel()
    params = dataclasses.replace(PARAMS, sigma_v=0.05, beta=2.0, k=1e-3, action_damping=2.0, min_command=0.0)
    q0 = torch.tensor([[0.2, 0.1], [0.0, -0.1]], dtype=torch.float64)
    goal = model(torch.tensor([[0.25, 0.05], [0.0, -0.1]], dtype=torch.float64)).detach()

    def one_step(efference_copy):
        agent = ActiveInferenceAgent(model, params, method="newton", action_error="goal",
                                     efference_copy=efference_copy)
        agent.reset(q0, goal=goal)
        return agent.step(model(q0).detach())

    off, on = one_step(False), one_step(True)
    torch.testing.assert_close(on.action, off.action)
    assert on.action[0].abs().min() > 0 and on.action[1].abs().max() == 0  # trial 1 is at its goal
    torch.testing.assert_close(on.mu, off.mu + on.action * params.dt)


def test_efference_copy_dead_reckons_the_arm_when_perception_is_weak():
    """Perception and attractor all but off (K and beta tiny): without efference_copy the belief
    stays where it started while the arm moves to the goal; with it the belief moves as the arm
    did (the integrator world executes what was sent), and the Jacobian is taken there."""
    params = InferenceParams(sigma_v=0.05, beta=1e-9, k=1e-9, dt=0.05, action_damping=2.0)

    def run(efference_copy):
        agent = ActiveInferenceAgent(SmoothModel(), params, method="newton", action_error="goal",
                                     efference_copy=efference_copy)
        return run_closed_loop(agent, [IntegratorWorld(SmoothModel())], Q0, GOAL, 800,
                               mu0=torch.as_tensor(Q0[None]))

    off, on = run(False), run(True)
    for log in (off, on):
        np.testing.assert_allclose(log.q[-1, 0], GOAL, atol=2e-3)
    np.testing.assert_allclose(off.mu[-1, 0], Q0, atol=1e-6)
    np.testing.assert_allclose(on.mu - on.mu[0], on.q - on.q[0], atol=1e-6)


@pytest.mark.parametrize("kw", [dict(efference_copy=1), dict(efference_copy="on"),
                                dict(efference_copy=True, action_error="prediction")])
def test_efference_copy_is_validated(kw):
    with pytest.raises(ValueError, match="efference_copy"):
        ActiveInferenceAgent(LinearModel(), PARAMS, **{"method": "newton", "action_error": "goal", **kw})


def test_reperceive_when_still_re_estimates_a_still_trials_belief_only():
    """Trial 0's arm is at its goal (no command is ever sent) but its belief starts 0.06 rad off,
    and perception is all but off (K tiny): after reperceive_when_still steps still, its belief is
    re-estimated from the frame by perception alone, to the arm's pose. Trial 1 moves toward its
    goal all along and is left exactly as without the option."""
    model = SmoothModel()
    params = InferenceParams(sigma_v=0.05, beta=1e-9, k=1e-9, dt=0.05, action_damping=2.0, min_command=0.0)
    q = torch.tensor([[0.2, 0.1], [0.2, 0.1]], dtype=torch.float64)
    mu0 = q + torch.tensor([[0.06, -0.06], [0.0, 0.0]], dtype=torch.float64)
    goal = model(torch.tensor([[0.2, 0.1], [0.4, 0.3]], dtype=torch.float64)).detach()
    obs = model(q).detach()  # the arms are held where they are: only the beliefs matter here

    def run(reperceive_when_still, steps):
        agent = ActiveInferenceAgent(model, params, method="newton", action_error="goal",
                                     reperceive_when_still=reperceive_when_still)
        agent.reset(mu0, goal=goal)
        for _ in range(steps):
            out = agent.step(obs)
        return out

    before, after, plain = run(5, 5), run(5, 6), run(0, 6)
    assert before.action[0].abs().max() == 0 and after.action[1].abs().min() > 0
    torch.testing.assert_close(before.mu[0], mu0[0], atol=1e-6, rtol=0)
    torch.testing.assert_close(after.mu[0], q[0], atol=1e-4, rtol=0)
    torch.testing.assert_close(after.mu[1], plain.mu[1])
    torch.testing.assert_close(after.action, plain.action)


def test_reperceive_when_still_keeps_the_belief_whose_re_estimate_diverges(monkeypatch):
    import pixelai.agent

    def diverge(*args, **kwargs):
        raise DivergenceError("trial 0 diverged at step 3: the belief has NaN or inf")

    monkeypatch.setattr(pixelai.agent, "perceive", diverge)
    model = SmoothModel()
    params = InferenceParams(sigma_v=0.05, beta=1e-9, k=1e-9, dt=0.05, min_command=0.0)
    q, mu0 = torch.tensor([[0.2, 0.1]], dtype=torch.float64), torch.tensor([[0.26, 0.04]], dtype=torch.float64)
    agent = ActiveInferenceAgent(model, params, method="newton", action_error="goal", reperceive_when_still=2)
    agent.reset(mu0, goal=model(q).detach())
    for _ in range(4):
        out = agent.step(model(q).detach())
    torch.testing.assert_close(out.mu, mu0, atol=1e-6, rtol=0)
    assert not out.failed.any()


@pytest.mark.parametrize("kw", [dict(reperceive_when_still=-1), dict(reperceive_when_still=2.0),
                                dict(reperceive_when_still=True), dict(reperceive_blur=-1.0),
                                dict(reperceive_blur=float("nan"))])
def test_reperceive_when_still_is_validated(kw):
    with pytest.raises(ValueError, match="reperceive"):
        ActiveInferenceAgent(LinearModel(), PARAMS, **kw)


def test_a_goal_belief_leads_the_arm_out_of_a_local_minimum_of_the_goal_images_error():
    """WavyModel's image error has local minima 2 pi / 5 rad apart in mu_0: from the next basin the
    goal image's error alone holds the arm there; with goal_mu (here the goal, 0.02 rad off, as a
    perception of the goal image would give it) the arm first drives there in joint space, then
    the image's error brings it onto the goal itself."""
    from .toy_models import WavyModel

    params = InferenceParams(sigma_v=0.012, beta=2.0, k=1e-3, dt=0.065, action_damping=4.6)  # the benchmark's
    goal, q0 = np.array([0.3, 0.1]), np.array([0.3 + 2 * np.pi / 5, 0.1])

    def run(goal_mu=None):
        agent = ActiveInferenceAgent(WavyModel(), params, method="newton", action_error="goal", goal_mu_tol=0.05,
                                     efference_copy=True)
        log = run_closed_loop(agent, [IntegratorWorld(WavyModel())], q0, goal, 500, mu0=torch.as_tensor(q0[None]),
                              goal_mu=None if goal_mu is None else torch.as_tensor(goal_mu[None]))
        return agent, log

    _, alone = run()
    assert np.abs(alone.q[-1, 0] - goal).max() > 1.0  # stuck a basin away
    agent, led = run(goal + [0.02, -0.02])
    np.testing.assert_allclose(led.q[-1, 0], goal, atol=1e-3)  # the image, not goal_mu, decides the end
    assert not bool(agent.far_from_goal.any())
    with pytest.raises(ValueError, match="goal_mu only with a goal image"):
        agent.reset(torch.as_tensor(q0[None]), goal=None, goal_mu=torch.as_tensor(goal[None]))
    with pytest.raises(ValueError, match="goal_mu of shape"):
        agent.reset(torch.as_tensor(q0[None]), goal=wavy_goal_image(goal), goal_mu=torch.zeros(1, 3, dtype=torch.float64))
    gradient = ActiveInferenceAgent(WavyModel(), params, action_error="goal")
    with pytest.raises(ValueError, match="method='newton'"):
        gradient.reset(torch.as_tensor(q0[None]), goal=wavy_goal_image(goal), goal_mu=torch.as_tensor(goal[None]))
    with pytest.raises(ValueError, match="goal_mu_tol >= 0"):
        ActiveInferenceAgent(WavyModel(), params, method="newton", action_error="goal", goal_mu_tol=-0.1)
    with pytest.raises(ValueError, match="Expected goal_mu_tol > 0"):
        ActiveInferenceAgent(WavyModel(), params, method="newton", action_error="goal", goal_mu_tol=0.0)


def wavy_goal_image(goal):
    from .toy_models import WavyModel

    return torch.as_tensor(IntegratorWorld(WavyModel()).reset(goal)[None])
