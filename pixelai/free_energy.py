"""The terms of the PixelAI update (paper section 3, Algorithm 1), one function per term.

Shapes: mu (B, n) rad; images x, rho, g (B, C, H, W) in [0, 1]; per-trial scalars (B,) or
floats. Batch rows never mix: every function acts row by row. Equation names are the paper's
labels (eq:df_dmu, eq:df_da, eq:attractor, eq:derv_exp) and the lines of Algorithm 1.
"""

from __future__ import annotations

import torch


def _per_row(value, like: torch.Tensor) -> torch.Tensor | float:
    """A float, or a (B,) tensor reshaped to broadcast against `like` (B, ...)."""
    if isinstance(value, torch.Tensor):
        return value.reshape(-1, *([1] * (like.ndim - 1)))
    return value


def predict_with_graph(model, mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The single forward pass of a step (Alg. 1, line 4): (leaf mu (B, n), g(mu) (B, C, H, W)).

    The leaf requires grad, so both gradient terms below come from this one graph.
    """
    leaf = mu.detach().requires_grad_(True)
    return leaf, model(leaf)


def prediction_error(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """e_v = x_v - g(mu) (Alg. 1, line 6), (B, C, H, W); g is detached."""
    return x - g.detach()


def mean_squared(e: torch.Tensor) -> torch.Tensor:
    """Mean over pixels of e^2, (B,): the visual error that is logged and thresholded."""
    return e.pow(2).flatten(1).mean(dim=1)


def visual_free_energy(x: torch.Tensor, g: torch.Tensor, sigma_v) -> torch.Tensor:
    """F_g = sum_k (x_k - g_k(mu))^2 / (2 Sigma_v) (B,): minus the log-likelihood ln p(x_v | mu)
    without its constant (section 3.1). Its gradient -dF_g/dmu is `perception_term`."""
    return (x - g).pow(2).flatten(1).sum(dim=1) / (2 * sigma_v)


def attractor_free_energy(rho: torch.Tensor, g: torch.Tensor, beta: float, sigma_mu: float) -> torch.Tensor:
    """F_f = beta / (2 Sigma_mu) * sum_k (rho_k - g_k(mu))^2 (B,): the dynamics term with the
    paper's simplifications (mu^[1] = 0, df/dmu ~ -1, section 3.3). Its gradient is `attractor_term`."""
    return beta * (rho - g).pow(2).flatten(1).sum(dim=1) / (2 * sigma_mu)


def perception_term(g: torch.Tensor, mu: torch.Tensor, e_v: torch.Tensor, sigma_v, *,
                    retain_graph: bool = False) -> torch.Tensor:
    """dg/dmu^T Sigma_v^-1 e_v = -dF_g/dmu (eq:df_dmu, eq:derv_exp), (B, n) per radian.

    One backward pass: torch.autograd.grad of sum(g * e_v / Sigma_v) with the weights held fixed.
    g comes from `predict_with_graph` and mu is its leaf; sigma_v is a float or (B,).
    """
    weight = e_v.detach() / _per_row(sigma_v, e_v)
    (grad,) = torch.autograd.grad((g * weight).sum(), mu, retain_graph=retain_graph)
    return grad


def attractor_term(g: torch.Tensor, mu: torch.Tensor, rho: torch.Tensor, beta: float,
                   sigma_mu: float, *, retain_graph: bool = False) -> torch.Tensor:
    """dg/dmu^T beta (rho - g(mu)) / Sigma_mu = -dF_f/dmu (eq:attractor; Alg. 1, lines 10-11), (B, n).

    A second vector-Jacobian product on the graph of the same forward pass.
    """
    weight = beta * (rho - g.detach()) / sigma_mu
    (grad,) = torch.autograd.grad((g * weight).sum(), mu, retain_graph=retain_graph)
    return grad


def error_to_goal(x: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """e_rho = x_v - rho (B, C, H, W): the observation's error to the goal image, which the
    action descends with action_error="goal" (an extension of eq:df_da, ActiveInferenceAgent):
    a_dot = -(dg/dmu^T Sigma_v^-1 e_rho) dt, dg/dmu standing in for dx/da as in the paper."""
    return x - rho


def to_normalized(term: torch.Tensor, input_scale: torch.Tensor) -> torch.Tensor:
    """A gradient per radian (B, n) -> per unit of the normalised input: term / input_scale (n,).

    input_scale = d(normalised)/d(rad), so dg/dmu_n = dg/dmu / input_scale: the gradient the
    released experiments applied directly to the angles (gradient_space="normalized").
    """
    return term / input_scale


def belief_derivative(perception: torch.Tensor, attractor: torch.Tensor | None, k: float) -> torch.Tensor:
    """mu_dot = K dg^T e_v / Sigma_v (+ dg^T beta (rho - g) / Sigma_mu) (Alg. 1, lines 7 and 11), (B, n)."""
    mu_dot = k * perception
    return mu_dot if attractor is None else mu_dot + attractor


def action_derivative(perception: torch.Tensor, dt: float, sent: torch.Tensor | None = None,
                      damping: float = 0.0) -> torch.Tensor:
    """a_dot = -(dg^T e_v / Sigma_v) dt (eq:df_da with dq/da = dt; Alg. 1, line 8), (B, n).

    With damping lambda > 0 (an extension, InferenceParams.action_damping) the velocity state
    is damped by the velocity actually sent, `sent` (B, n): a_dot -= lambda * sent. A joint
    held still by the minimum command is not damped, so its a keeps integrating the error
    until the command passes the minimum (no dead zone).
    """
    a_dot = -perception * dt
    return a_dot if not damping else a_dot - damping * sent


def euler_step(value: torch.Tensor, derivative: torch.Tensor, dt: float) -> torch.Tensor:
    """First-order Euler: value + dt * derivative (Alg. 1, line 13), for mu and for a."""
    return value + dt * derivative


def clip_action(a: torch.Tensor, action_clip: float, dt: float) -> torch.Tensor:
    """Clamp the velocity a (B, n, rad/s) so that |a dt| <= action_clip (rad per step; section 4.3)."""
    bound = action_clip / dt
    return a.clamp(-bound, bound)


def gate_command(a: torch.Tensor, dt: float, min_command: float) -> torch.Tensor:
    """The velocity actually sent: a where |a dt| >= min_command (rad), 0 elsewhere, (B, n)."""
    return torch.where((a * dt).abs() >= min_command, a, torch.zeros_like(a))


def adapt_sigma_v(sigma_v: torch.Tensor, adapted: torch.Tensor, error: torch.Tensor, gamma: float,
                  threshold: float | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Sigma_v <- gamma Sigma_v once per trial, the first time error <= threshold (section 4.3).

    sigma_v (B,), adapted (B,) bool (already changed), error (B,) mean squared visual error.
    Returns (sigma_v, adapted), new tensors.
    """
    if threshold is None:
        return sigma_v, adapted
    crossing = (error <= threshold) & ~adapted
    return torch.where(crossing, sigma_v * gamma, sigma_v), adapted | crossing


def jacobian_forward(model, mu: torch.Tensor, *, fd_step: float = 1e-3,
                     use_own: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """g(mu) (B, P) and dg/dmu (B, P, n) in one batched pass of the model on n*B rows.

    A model with its own `jacobian(mu) -> (g (B, P), dg/dmu (B, P, n))` (ConvDecoder) is asked
    for it (unless use_own=False). Otherwise forward-mode AD; a model that does not support it (e.g. a custom
    autograd.Function without jvp) gets central finite differences with step fd_step (rad)
    instead, on 2n*B rows.
    """
    import torch.autograd.forward_ad as fwAD

    own = getattr(model, "jacobian", None) if use_own else None
    if callable(own):
        g, jac = own(mu.detach())
        return g.detach(), jac.detach()
    b, n = mu.shape
    basis = torch.eye(n, dtype=mu.dtype, device=mu.device)
    primal = mu.detach().repeat_interleave(n, dim=0)  # rows: trial 0 joint 0..n-1, trial 1 ...
    tangent = basis.repeat(b, 1)
    try:
        with fwAD.dual_level():
            out = model(fwAD.make_dual(primal, tangent))
            g, dg = fwAD.unpack_dual(out)
        g = g.reshape(b, n, -1)[:, 0]
        return g.detach(), dg.reshape(b, n, -1).transpose(1, 2).detach()
    except NotImplementedError:
        with torch.no_grad():
            g = model(mu.detach()).flatten(1)
            both = model(torch.cat([primal + fd_step * tangent, primal - fd_step * tangent])).reshape(2, b, n, -1)
        return g, ((both[0] - both[1]) / (2 * fd_step)).transpose(1, 2)


def metric_solve(jac: torch.Tensor, residual: torch.Tensor, *, damping=1e-3, ridge=0.0) -> torch.Tensor:
    """(J^T J + damping diag(J^T J) + eps)^-1 J^T r (B, n) rad, for J (B, P, n), r (B, ...) with P values.

    damping: a float or a (B,) tensor (Levenberg-Marquardt); ridge (a float or (B,)): adds
    ridge * mean(diag J^T J) I (Tikhonov, the same in every direction, so it also damps a weak
    combination of joints that the per-joint damping leaves alone).

    Under the Laplace approximation J^T Sigma_v^-1 J is the precision of q(z); its inverse turns
    a gradient J^T r into a displacement in radians, the same in every direction.
    """
    return solve_metric(jac, jacobian_gradient(jac, residual), damping=damping, ridge=ridge)


def jacobian_gradient(jac: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
    """J^T r (B, n), for J (B, P, n) and r (B, ...) with P values."""
    return (jac.transpose(1, 2) @ residual.flatten(1).unsqueeze(2)).squeeze(2)


def solve_metric(jac: torch.Tensor, grad: torch.Tensor, *, damping=1e-3, ridge=0.0) -> torch.Tensor:
    """(J^T J + damping diag(J^T J) + eps)^-1 grad (B, n), for J (B, P, n) and a gradient grad (B, n).

    `metric_solve` with the gradient given: e.g. an exact J^T r from a backward pass while the
    metric comes from a Jacobian taken a little earlier (ActiveInferenceAgent's jacobian_tol);
    damping and ridge as there.
    """
    h = jac.transpose(1, 2) @ jac
    diag = torch.diagonal(h, dim1=1, dim2=2)
    eps = 1e-9 * diag.amax(dim=1, keepdim=True).clamp_min(1e-12)
    lam = damping[:, None] if isinstance(damping, torch.Tensor) else damping
    if isinstance(ridge, torch.Tensor) or ridge:
        eps = eps + _per_row(ridge, diag) * diag.mean(dim=1, keepdim=True)
    return torch.linalg.solve(h + torch.diag_embed(lam * diag + eps), grad)


def predicted_error_reduction(jac: torch.Tensor, e: torch.Tensor, dq: torch.Tensor) -> torch.Tensor:
    """mean(e^2) - mean((e + J dq)^2) (B,): how much moving the arm by dq (B, n) rad lowers the
    mean squared error e = x - rho (B, ...) with P values, if the image changes as the model's
    J (B, P, n) says (its first-order prediction of x)."""
    moved = e.flatten(1) + (jac @ dq.unsqueeze(2)).squeeze(2)
    return mean_squared(e) - mean_squared(moved)


RIDGE_UP, RIDGE_DOWN = 0.25, 0.75  # gain ratios below / above which the ridge grows / shrinks


def adapt_action_ridge(ridge: torch.Tensor, actual: torch.Tensor, predicted: torch.Tensor, *, floor: float,
                       base: float, start: float, largest: float, factor: float = 4.0) -> torch.Tensor:
    """The trust-region rule of Levenberg-Marquardt on the closed loop's gain ratio (an extension).

    ridge (B,): each trial's current action ridge; actual (B,): how much the observed error to the
    goal fell over a window of steps; predicted (B,): the sum of the model's predictions of it
    (`predicted_error_reduction`) for the commands sent. Where predicted > floor, a gain ratio
    actual / predicted below RIDGE_UP (the world did not answer as the model said) multiplies
    the ridge by `factor` (at least `start`, at most `largest`), one above RIDGE_DOWN divides it
    by `factor` (back to `base` once below `start`); elsewhere the ridge stays.
    """
    judged = predicted > floor
    ratio = actual / torch.where(judged, predicted, torch.ones_like(predicted))
    up = (ridge * factor).clamp(min=max(start, base), max=max(largest, base))
    down = ridge / factor
    down = torch.where(down < start, torch.full_like(down, base), down).clamp(min=base)
    return torch.where(judged & (ratio < RIDGE_UP), up, torch.where(judged & (ratio > RIDGE_DOWN), down, ridge))


def laplace_newton_step(jac: torch.Tensor, e_v: torch.Tensor, *, damping=1e-3,
                        max_step: float = 0.05) -> torch.Tensor:
    """A Gauss-Newton (Levenberg-Marquardt) step on F_g (B, n) rad, an extension of Alg. 1.

    metric_solve(J, e_v): every direction converges at the same rate, where the plain gradient
    is slowed by the spread of J^T J's eigenvalues (about 1000 for the NAO arm). Sigma_v
    cancels. Each joint's step is limited to +-max_step (rad, a trust region). `perceive`
    adapts the damping per trial: a step that does not lower the error is refused and the
    damping raised x10, an accepted one lowers it /3.
    """
    return metric_solve(jac, e_v, damping=damping).clamp(-max_step, max_step)
