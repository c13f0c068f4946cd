"""Perceptual inference on toy forward models with answers known in closed form."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from pixelai import ActiveInferenceAgent, DivergenceError, InferenceParams, perceive
from pixelai.inference_params import CHAIN_FACTOR

from .toy_models import LinearModel, PoisonModel, SmoothModel

def params(**kw):
    base = dict(sigma_v=1e-2, dt=0.1, k=1.0)
    return InferenceParams(**{**base, **kw})


def fixed_point(model, x):
    """argmin_mu |x - A mu - b|^2 = (A^T A)^-1 A^T (x - b)."""
    A = model.A
    return torch.linalg.solve(A.T @ A, A.T @ (x.flatten(1) - model.b).T).T


def observation(model, q):
    return model(torch.as_tensor(q, dtype=torch.float64))


# -- the linear model: fixed point and Euler rate -----------------------------------------------
def test_linear_fixed_point_and_euler_rate():
    model = LinearModel()
    x = (observation(model, [[0.2, -0.1]]) + 0.01 * torch.linspace(-1, 1, 12).reshape(1, 1, 3, 4)).clamp(0, 1)
    mu0 = torch.tensor([[-0.1, 0.2]], dtype=torch.float64)
    p = params()
    res = perceive(model, x, mu0, p, 60, history=True, clamp_to_limits=False)
    mu_star = fixed_point(model, x)
    rate = torch.eye(2, dtype=torch.float64) - p.dt * p.k * model.A.T @ model.A / p.sigma_v
    assert torch.linalg.eigvals(rate).abs().max() < 1
    dev = (mu0 - mu_star).T
    for t in range(60):
        dev = rate @ dev
        torch.testing.assert_close(res.mu_history[t] - mu_star, dev.T, rtol=0, atol=1e-12)
    res = perceive(model, x, mu0, p, 400, clamp_to_limits=False)
    torch.testing.assert_close(res.mu, mu_star, rtol=0, atol=1e-10)
    assert res.steps_run.tolist() == [400] and not res.failed.any()


def test_error_history_is_the_mean_squared_error_before_each_step():
    model = LinearModel()
    x = observation(model, [[0.2, -0.1]])
    mu0 = torch.zeros(1, 2, dtype=torch.float64)
    res = perceive(model, x, mu0, params(), 5, history=True)
    before = torch.cat([mu0[None], res.mu_history[:-1]])
    expected = ((x - model(before[:, 0])) ** 2).flatten(1).mean(1)
    torch.testing.assert_close(res.error_history[:, 0], expected)
    torch.testing.assert_close(res.error, ((x - model(res.mu_history[-2])) ** 2).mean().reshape(1))


def test_normalized_gradient_space_divides_by_input_scale():
    scale = [0.5, 2.0]
    model = LinearModel(input_scale=scale)
    x = observation(model, [[0.2, -0.1]])
    mu0 = torch.zeros(1, 2, dtype=torch.float64)
    p = params(sigma_v=1.0)
    step_rad = perceive(model, x, mu0, p, 1).mu - mu0
    step_norm = perceive(model, x, mu0, dataclasses.replace(p, gradient_space="normalized"), 1).mu - mu0
    torch.testing.assert_close(step_norm, step_rad / torch.tensor(scale, dtype=torch.float64))
    # the keyword overrides the params' field
    torch.testing.assert_close(perceive(model, x, mu0, p, 1, gradient_space="normalized").mu - mu0, step_norm)
    with pytest.raises(ValueError, match="Expected a model with an input_scale"):
        perceive(LinearModel(), x, mu0, InferenceParams.paper("perception", 1), 1)


# -- parameters -----------------------------------------------------------------------------------
def test_paper_presets_hold_table_1():
    expect = {("perception", 1): (2e4, 0.0, 1.0, 1.0, None, 0.1), ("perception", 2): (2e4, 0.0, 1.0, 1.0, None, 0.1),
              ("perception", 3): (2e3, 0.0, 1.0, 10.0, 0.01, 0.1), ("action", 1): (6e2, 2e-5, 1e-3, 1.0, None, 0.065),
              ("action", 2): (2e2, 5e-5, 1e-3, 1.0, None, 0.065), ("action", 3): (20.0, 5e-4, 1e-3, 1.0, None, 0.065)}
    for (task, level), (sv, beta, k, gamma, thr, dt) in expect.items():
        p = InferenceParams.paper(task, level)
        assert (p.sigma_v, p.beta, p.k, p.gamma, p.error_threshold, p.dt) == (sv, beta, k, gamma, thr, dt)
        assert p.sigma_mu == 1.0 and p.gradient_space == "normalized"
        assert p.action_clip == pytest.approx(math.radians(2)) and p.min_command == 0.002
        t = InferenceParams.tuned(task, level)
        assert t.gradient_space == "radians"
        assert t.sigma_v == pytest.approx(sv * CHAIN_FACTOR) and t.beta == pytest.approx(beta / CHAIN_FACTOR)
    assert CHAIN_FACTOR == pytest.approx(2 / (-0.0349066 + 1.54462))  # LElbowRoll, the narrowest joint
    own = InferenceParams.tuned("action", 2, chain_factor=2.0)
    assert (own.sigma_v, own.beta) == pytest.approx((4e2, 2.5e-5))
    with pytest.raises(ValueError, match="Expected chain_factor finite and > 0; got 0"):
        InferenceParams.tuned("action", 2, chain_factor=0)


@pytest.mark.parametrize("change", [dict(sigma_v=0.0), dict(sigma_v=-1.0), dict(sigma_v=math.inf), dict(k=math.nan),
                                    dict(sigma_mu=0.0), dict(gamma=0.0), dict(beta=-1.0), dict(dt=0.0),
                                    dict(action_clip=0.0), dict(min_command=-0.1), dict(error_threshold=-1.0),
                                    dict(gradient_space="degrees"), dict(sigma_v="1")])
def test_params_are_validated(change):
    with pytest.raises(ValueError, match="Expected .*; got"):
        params(**change)


def test_params_presets_reject_unknown_task_and_level():
    with pytest.raises(ValueError, match="Expected task"):
        InferenceParams.paper("reach", 1)
    with pytest.raises(ValueError, match="Expected level"):
        InferenceParams.tuned("action", 4)


# -- Sigma_v adaptation ---------------------------------------------------------------------------
def test_sigma_v_changes_exactly_once_when_the_threshold_is_crossed():
    model = LinearModel()
    x = observation(model, [[0.25, 0.25], [0.2, 0.2]])
    mu0 = torch.tensor([[-0.25, -0.25], [0.2, 0.2]], dtype=torch.float64)  # trial 1 starts below threshold
    p = params(sigma_v=1e-2, gamma=10.0, error_threshold=1e-4)
    res = perceive(model, x, mu0, p, 300, history=True)
    err = res.error_history[:, 0]
    first = int((err <= 1e-4).nonzero()[0])
    assert first > 0 and res.adapted_at.tolist() == [first, 0]
    assert res.sigma_v.tolist() == pytest.approx([0.1, 0.1])  # gamma applied once, not once per step
    # the update uses sigma_v before the crossing and gamma * sigma_v from that step on
    A, rate = model.A, lambda sv: torch.eye(2, dtype=torch.float64) - p.dt * A.T @ A / sv
    mu_star = fixed_point(model, x[:1])
    dev = (mu0[:1] - mu_star).T
    for t in range(first + 3):
        dev = rate(1e-2 if t < first else 1e-1) @ dev
        torch.testing.assert_close(res.mu_history[t, :1] - mu_star, dev.T, rtol=0, atol=1e-12)


# -- batches, early exit, limits ------------------------------------------------------------------
def test_batch_equals_separate_runs_and_model_mode_is_restored():
    model = SmoothModel(dropout=0.5, trainable=True).train()  # perceive must switch dropout off and restore the mode
    gen = torch.Generator().manual_seed(3)
    q = (torch.rand(3, 2, generator=gen, dtype=torch.float64) - 0.5) * 0.6
    with torch.no_grad():
        model.eval()
        x = model(q)
        model.train()
    mu0 = q + (torch.rand(3, 2, generator=gen, dtype=torch.float64) - 0.5) * 0.2
    p = params(sigma_v=1.0)
    for kw in (dict(), dict(early_exit=True, tol=1e-4, patience=5)):
        batch = perceive(model, x, mu0, p, 100, **kw)
        for i in range(3):
            single = perceive(model, x[i:i + 1], mu0[i:i + 1], p, 100, **kw)
            torch.testing.assert_close(batch.mu[i:i + 1], single.mu, rtol=0, atol=1e-12)
            assert batch.steps_run[i] == single.steps_run[0]
    assert (batch.steps_run < 100).all()  # the early-exit run did exit
    assert (batch.mu - q).abs().max() < 1e-3
    assert model.training


def test_early_exit_stays_within_tol_and_drops_finished_trials():
    model = LinearModel()
    calls = []
    model.register_forward_hook(lambda m, inp, out: calls.append(inp[0].shape[0]))
    q = torch.tensor([[0.2, -0.1], [0.1, 0.1], [-0.2, 0.25]], dtype=torch.float64)
    x = observation(model, q)
    mu0 = q + torch.tensor([[0.1, 0.1], [-0.02, 0.01], [0.15, -0.15]], dtype=torch.float64)
    p = params(sigma_v=5e-3)
    full = perceive(model, x, mu0, p, 400)
    calls.clear()
    tol = 1e-5
    early = perceive(model, x, mu0, p, 400, early_exit=True, tol=tol, history=True)
    assert early.converged.all() and (early.steps_run < 200).all()
    assert (early.mu - full.mu).abs().max() < tol
    assert sum(calls) == int(early.steps_run.sum())  # finished trials left the batch
    assert calls == sorted(calls, reverse=True) and calls[-1] < 3
    # after its exit a trial's history repeats its final belief and has no error
    i = int(early.steps_run.argmin())
    s = int(early.steps_run[i])
    assert (early.mu_history[s:, i] == early.mu[i]).all() and early.error_history[s:, i].isnan().all()
    assert not early.error_history[:s, i].isnan().any()


def test_belief_is_clamped_to_the_joint_limits():
    model = LinearModel()
    roll_low = -0.314159
    x = observation(model, [[0.1, -0.6]]).clamp(0, 1)  # the fixed point is below the roll limit
    mu0 = torch.tensor([[0.1, 0.0]], dtype=torch.float64)
    clamped = perceive(model, x, mu0, params(), 300)
    free = perceive(model, x, mu0, params(), 300, clamp_to_limits=False)
    assert clamped.mu[0, 1] == pytest.approx(roll_low)
    assert free.mu[0, 1] == pytest.approx(-0.6, abs=1e-6)
    with pytest.raises(ValueError, match="Expected mu0 within the joint limits"):
        perceive(model, x, torch.tensor([[0.1, -0.5]], dtype=torch.float64), params(), 1)


# -- divergence and bad input ---------------------------------------------------------------------
def test_divergence_raises_for_one_trial_and_marks_batched_trials_failed():
    model = PoisonModel()
    x = observation(LinearModel(), [[0.1, 0.1], [0.1, 0.1], [0.1, 0.1]])
    mu0 = torch.tensor([[0.0, 0.0], [1.5, 0.0], [0.2, 0.2]], dtype=torch.float64)
    with pytest.raises(DivergenceError, match="trial 0 diverged at step 0: the belief"):
        perceive(model, x[1:2], mu0[1:2], params(), 10)
    res = perceive(model, x, mu0, params(), 10)
    assert res.failed.tolist() == [False, True, False]
    assert res.mu[1].isnan().all() and torch.isfinite(res.mu[[0, 2]]).all()
    assert res.steps_run.tolist() == [10, 1, 10]
    assert res.messages == ["trial 1 diverged at step 0: the belief has NaN or inf (lower dt or K, or raise Sigma_v)"]


def test_exploding_update_without_clamping_raises():
    model = LinearModel()
    x = observation(model, [[0.1, 0.1]])
    with pytest.raises(DivergenceError, match=r"trial 0 diverged at step \d+"):
        perceive(model, x, torch.zeros(1, 2, dtype=torch.float64), params(sigma_v=1e-7), 500, clamp_to_limits=False)


@pytest.mark.parametrize("images, match", [
    (torch.full((1, 1, 4, 3), 0.5, dtype=torch.float64), r"Expected images of shape \(B=1, 1, 3, 4\); got shape \(1, 1, 4, 3\)"),
    (torch.full((2, 1, 3, 4), 0.5, dtype=torch.float64), r"Expected images of shape \(B=1, 1, 3, 4\); got shape \(2, 1, 3, 4\)"),
    (torch.full((1, 3, 4), 0.5, dtype=torch.float64), r"Expected images of shape .*; got shape \(1, 3, 4\)"),
    (torch.full((1, 1, 3, 4), 1.5, dtype=torch.float64), r"Expected images in \[0, 1\]; got values in \[1.5, 1.5\]"),
    (torch.full((1, 1, 3, 4), -0.1, dtype=torch.float64), r"Expected images in \[0, 1\]; got"),
    (torch.full((1, 1, 3, 4), math.nan, dtype=torch.float64), r"Expected finite images; got NaN or inf in rows \[0\]"),
    (torch.full((1, 1, 3, 4), 1, dtype=torch.uint8), r"Expected images as floats in \[0, 1\]; got dtype torch.uint8"),
    ("image", r"Expected images as a torch.Tensor"),
])
def test_bad_images_raise(images, match):
    with pytest.raises(ValueError, match=match):
        perceive(LinearModel(), images, torch.zeros(1, 2, dtype=torch.float64), params(), 1)


@pytest.mark.parametrize("mu0, match", [
    (torch.zeros(1, 3, dtype=torch.float64), r"Expected mu0 of shape \(B, 2\) for joints .*; got shape \(1, 3\)"),
    (torch.tensor([[math.nan, 0.0]], dtype=torch.float64), r"Expected finite mu0; got NaN or inf in rows \[0\]"),
    (torch.zeros(1, 2, dtype=torch.int64), r"Expected mu0 of dtype float32 or float64; got torch.int64"),
    ([[0.0, 0.0]], r"Expected mu0 as a torch.Tensor"),
])
def test_bad_beliefs_raise(mu0, match):
    x = torch.full((1, 1, 3, 4), 0.5, dtype=torch.float64)
    with pytest.raises(ValueError, match=match):
        perceive(LinearModel(), x, mu0, params(), 1)


def test_bad_steps_and_options_raise():
    model, x, mu0 = LinearModel(), torch.full((1, 1, 3, 4), 0.5, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64)
    for kw in (dict(steps=0), dict(steps=2.5), dict(steps=5, tol=0.0), dict(steps=5, patience=0),
               dict(steps=5, gradient_space="deg")):
        with pytest.raises(ValueError, match="Expected"):
            perceive(model, x, mu0, params(), **kw)
    with pytest.raises(ValueError, match="Expected params as an InferenceParams"):
        perceive(model, x, mu0, dict(sigma_v=1.0), 5)
    with pytest.raises(ValueError, match=r"Expected a pixelai.ForwardModel \(load it with pixelai.load_forward_model\('decoder'\)\); got str"):
        perceive("decoder", x, mu0, params(), 5)
    with pytest.raises(ValueError, match="Expected a pixelai.ForwardModel; got Linear"):
        ActiveInferenceAgent(torch.nn.Linear(2, 2), params())
    with pytest.raises(ValueError, match="Expected gradient_space in"):
        ActiveInferenceAgent(model, params(), gradient_space="deg")  # at construction, not at reset
    for flag in ("history", "early_exit", "clamp_to_limits"):
        with pytest.raises(ValueError, match=f"Expected {flag} a bool; got 'False'"):
            perceive(model, x, mu0, params(), 5, **{flag: "False"})  # a non-empty string would read as true


def test_numpy_numbers_are_numbers():
    """A sweep built with numpy passes np.float32 / np.int64: the same run as with Python's numbers."""
    model, x, mu0 = LinearModel(), observation(LinearModel(), [[0.2, 0.1]]), torch.zeros(1, 2, dtype=torch.float64)
    plain = perceive(model, x, mu0, params(sigma_v=2.0), 30, tol=1e-6, patience=3)
    numpy = perceive(model, x, mu0, params(sigma_v=np.float32(2.0)), np.int64(30), tol=np.float64(1e-6), patience=np.int32(3))
    torch.testing.assert_close(numpy.mu, plain.mu)
    assert isinstance(params(sigma_v=np.float32(2.0)).sigma_v, float)
    with pytest.raises(ValueError, match="sigma_v finite and > 0"):
        params(sigma_v=np.bool_(True))


def test_model_without_image_shape_is_checked_against_its_prediction():
    class Bare(LinearModel):
        image_shape = None

        def predict(self, mu):
            return (mu @ self.A.T + self.b).reshape(-1, 1, 2, 6)

    with pytest.raises(ValueError, match=r"Expected images shaped like the model's prediction \(1, 1, 2, 6\); got \(1, 1, 3, 4\)"):
        perceive(Bare(), torch.full((1, 1, 3, 4), 0.5, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64),
                 params(), 1)


def test_float32_and_device_follow_the_inputs():
    model = LinearModel().float()
    x = observation(LinearModel(), [[0.2, 0.1]])  # float64 images are cast to mu0's dtype
    res = perceive(model, x, torch.zeros(1, 2), params(), 50)
    assert res.mu.dtype == torch.float32 and res.mu.device.type == "cpu"
    torch.testing.assert_close(res.mu, perceive(LinearModel(), x, torch.zeros(1, 2, dtype=torch.float64),
                                                params(), 50).mu.float(), rtol=0, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_inputs_run_on_cuda():
    model = LinearModel().cuda()
    x = observation(LinearModel(), [[0.2, 0.1]])
    res = perceive(model, x, torch.zeros(1, 2, dtype=torch.float64, device="cuda"), params(), 50)
    assert res.mu.device.type == "cuda"
    ref = perceive(LinearModel(), x, torch.zeros(1, 2, dtype=torch.float64), params(), 50)
    torch.testing.assert_close(res.mu.cpu(), ref.mu)
    with pytest.raises(ValueError, match="Expected mu0 on the model's device"):
        perceive(model, x, torch.zeros(1, 2, dtype=torch.float64), params(), 1)


# -- the Laplace-Newton extension -----------------------------------------------------------------
def test_forward_mode_jacobian_matches_autograd():
    from pixelai.free_energy import jacobian_forward

    model = SmoothModel(dropout=0.5, trainable=True).eval()
    mu = torch.tensor([[0.1, -0.2], [0.3, 0.05]], dtype=torch.float64)
    g, jac = jacobian_forward(model, mu)
    torch.testing.assert_close(g, model(mu).flatten(1))
    for i in range(2):
        ref = torch.autograd.functional.jacobian(lambda m: model(m[None]).flatten(), mu[i])
        torch.testing.assert_close(jac[i], ref)


def test_newton_reaches_the_linear_fixed_point_in_a_few_steps():
    model = LinearModel()
    x = (observation(model, [[0.2, -0.1]]) + 0.01 * torch.linspace(-1, 1, 12).reshape(1, 1, 3, 4)).clamp(0, 1)
    mu0 = torch.tensor([[0.17, -0.08]], dtype=torch.float64)  # within one trust-region step (0.05 rad)
    res = perceive(model, x, mu0, params(), 8, clamp_to_limits=False, method="newton", history=True)
    mu_star = fixed_point(model, x)
    torch.testing.assert_close(res.mu, mu_star, rtol=0, atol=1e-8)
    # Levenberg-Marquardt damping 1e-3: the distance shrinks by about 1e-3 per step.
    d = (res.mu_history[:, 0] - mu_star).abs().amax(dim=1)
    assert d[0] < 2e-3 * (mu0 - mu_star).abs().max() and d[2] < 1e-8


def test_newton_step_is_limited_and_method_is_checked():
    from pixelai.free_energy import laplace_newton_step

    jac = torch.tensor([[[1e-4], [0.0]]], dtype=torch.float64)
    step = laplace_newton_step(jac, torch.tensor([[1.0, 0.0]], dtype=torch.float64), max_step=0.05)
    assert step.item() == pytest.approx(0.05)
    with pytest.raises(ValueError, match="method"):
        perceive(LinearModel(), torch.full((1, 1, 3, 4), 0.5, dtype=torch.float64),
                 torch.zeros(1, 2, dtype=torch.float64), params(), 1, method="adam")


class _Square(torch.autograd.Function):
    """x^2 with a backward but no jvp: forward-mode AD is not available."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return x * x

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return 2 * x * grad


class NoJvpModel(LinearModel):
    def predict(self, mu):
        return _Square.apply(super().predict(mu))


def test_jacobian_falls_back_to_central_differences():
    from pixelai.free_energy import jacobian_forward

    model = NoJvpModel()
    mu = torch.tensor([[0.1, -0.2]], dtype=torch.float64)
    g, jac = jacobian_forward(model, mu)
    ref = torch.autograd.functional.jacobian(lambda m: model(m[None]).flatten(), mu[0])
    torch.testing.assert_close(g, model(mu).flatten(1))
    torch.testing.assert_close(jac[0], ref, rtol=1e-6, atol=1e-9)


# -- the blurred prediction error (error_blur, an extension) -------------------------------------
def blur_matrix(blur, shape):
    """The filter as a dense (P, P) matrix, one unit image at a time."""
    p = math.prod(shape)
    return blur(torch.eye(p, dtype=torch.float64).reshape(p, *shape)).reshape(p, p).T


@pytest.mark.parametrize("method", ["gradient", "newton"])
def test_blurred_error_descends_the_blurred_free_energy_to_its_minimum(method):
    from pixelai.image_blur import GaussianBlur

    model = LinearModel()
    x = (observation(model, [[0.2, -0.1]]) + 0.02 * torch.linspace(-1, 1, 12).reshape(1, 1, 3, 4) ** 2).clamp(0, 1)
    mu0 = torch.tensor([[-0.1, 0.2]], dtype=torch.float64)
    B = blur_matrix(GaussianBlur(1.0), (3, 4))
    A, r = B @ model.A, B @ (x.flatten() - model.b)
    mu_blur = torch.linalg.solve(A.T @ A, A.T @ r)[None]  # argmin |B (x - A mu - b)|^2
    assert (mu_blur - fixed_point(model, x)).abs().max() > 1e-3  # the blur moves this minimum
    steps = 3000 if method == "gradient" else 60
    res = perceive(model, x, mu0, params(), steps, clamp_to_limits=False, method=method, error_blur=1.0)
    torch.testing.assert_close(res.mu, mu_blur, rtol=0, atol=1e-8)
    exact = observation(model, [[0.2, -0.1]])  # an image the model makes exactly: the same fixed point
    res = perceive(model, exact, mu0, params(), steps, clamp_to_limits=False, method=method, error_blur=1.0)
    torch.testing.assert_close(res.mu, torch.tensor([[0.2, -0.1]], dtype=torch.float64), rtol=0, atol=1e-8)


def test_blurred_error_first_gradient_step_is_the_closed_form():
    from pixelai.image_blur import GaussianBlur

    model = LinearModel()
    x = observation(model, [[0.2, -0.1]])
    mu0 = torch.zeros(1, 2, dtype=torch.float64)
    p = params()
    B = blur_matrix(GaussianBlur(0.7), (3, 4))
    e = (x - model(mu0)).flatten()
    expected = p.dt * p.k * model.A.T @ B @ B @ e / p.sigma_v  # dt K dg/dmu^T B (B e_v) / Sigma_v
    step = perceive(model, x, mu0, p, 1, clamp_to_limits=False, error_blur=0.7).mu - mu0
    torch.testing.assert_close(step[0], expected, rtol=1e-10, atol=1e-12)
    res = perceive(model, x, mu0, p, 3, history=True, error_blur=0.7)  # the logged error stays that of e_v
    torch.testing.assert_close(res.error_history[0, 0], e.pow(2).mean())
    for bad in (-1.0, float("nan"), True):
        with pytest.raises(ValueError, match="error_blur >= 0"):
            perceive(model, x, mu0, p, 1, error_blur=bad)
