"""Active inference in closed loop: `ActiveInferenceAgent` (Algorithm 1) and `run_closed_loop`.

Each step takes the current camera observation, updates the belief mu (perception term and,
with a goal image rho, the attractor term) and the velocity a (action term), and returns the
belief and the velocity command to send. a is an Euler-integrated state (Alg. 1, line 13),
clamped after every step so that |a dt| <= params.action_clip (anti-windup: the stored state is
the clipped one); the command sent is a with the components where |a dt| < params.min_command
set to 0 (they keep accumulating in a). With a goal, the attractor term is a second
vector-Jacobian product on the step's single forward pass: the action needs the perception
term alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .free_energy import (action_derivative, adapt_action_ridge, adapt_sigma_v, attractor_term, belief_derivative,
                          clip_action, euler_step, error_to_goal, gate_command, jacobian_forward, jacobian_gradient,
                          mean_squared, metric_solve, perception_term, predict_with_graph, predicted_error_reduction,
                          prediction_error, solve_metric, to_normalized)
from .image_blur import GaussianBlur
from .inference_params import GRADIENT_SPACES, InferenceParams
from .number_checks import is_int, nonnegative, nonnegative_int, positive
from .perception import (DivergenceError, check_beliefs, check_images, check_model, check_prediction,
                         divergence_message, eval_mode, gradient_scale, joint_bounds, perceive, sensory_form)


@dataclass
class AgentStep:
    """One agent step, tensors (B, ...) on the agent's device.

    mu: (B, n) belief after the step (rad); NaN for failed trials.
    action: (B, n) velocity command to send (rad/s): clipped and gated; 0 for failed trials.
    visual_error: (B,) mean squared error x - g(mu) before the update.
    goal_error: (B,) mean squared error rho - g(mu) before the update; None without a goal.
    failed: (B,) bool, trials whose belief or action has become NaN or inf (at this or an earlier step).
    """

    mu: torch.Tensor
    action: torch.Tensor
    visual_error: torch.Tensor
    goal_error: torch.Tensor | None
    failed: torch.Tensor


ACTION_ERRORS = ("prediction", "goal")
TRUST_RIDGE_START, TRUST_RIDGE_MAX = 0.01, 1.0  # the action_trust_window ridge's first and largest value
REPERCEIVE_STEPS = 100  # the most Newton steps of a reperceive_when_still re-estimate


class ActiveInferenceAgent:
    """PixelAI's perception-and-action loop for B independent trials.

    model: a ForwardModel; params: InferenceParams (e.g. InferenceParams.paper("action", level)).
    gradient_space: overrides params.gradient_space; clamp_to_limits: clamp mu to the joint
    limits after each step (see pixelai.perception).
    method: "gradient" (the paper) or "newton" (an extension): both terms are premultiplied by
    the inverse Laplace precision (free_energy.metric_solve), so they are displacements in
    radians and every joint direction moves at the same rate; Sigma_v then sets the stiffness
    (s^2) of the spring between q and mu and beta the rate (1/s) of the attractor. Each
    displacement is limited to +-max_step rad per joint (the trust region of perceive's Newton
    step): far from mu the linearisation says little, and an unbounded displacement along a
    weakly seen direction drove the arm out of view (measured on the benchmark's level-1 trials, README).
    jacobian_tol (newton only, rad): the metric J^T J comes from a Jacobian reused until the
    trial's belief has moved more than this (max over joints) from where it was taken, while
    the gradients J^T e_v and J^T (rho - g) stay exact (backward passes on the step's single
    forward pass), so the fixed points are those of the full Newton update. The Jacobian costs
    about 2n forward passes, the backward passes about two; 0 (default) takes J at every step.
    action_error: what the action descends. "prediction" (the paper): e_v = x - g(mu), so the arm
    follows the belief, which the attractor pulls toward the goal; e_v also holds the model's
    own error at the belief, x(mu) - g(mu), which drives the arm too (at the start, when the
    belief is at the arm, it is all the drive there is) and changes as the belief moves. "goal"
    (an extension): e_rho = x - rho, the observation's error to the goal image, with the
    Jacobian dg/dmu at the belief and the same clip, metric and gains: the model enters only
    through its Jacobian, and an arm whose view is the goal image is not moved. With a small
    K both settle where dg/dmu^T (x - rho) = 0. Without a goal image both are the paper's action.
    action_ridge (newton only): the action's metric becomes J^T J + action_ridge * mean(diag J^T J) I
    (Tikhonov), the belief's keeps its own. A direction the model sees with eigenvalue s^2 of J^T J
    then moves by s^2 / (s^2 + action_ridge * mean diag) of its Newton displacement: the strongly
    seen ones nearly as before, while an error along a barely seen one (pixel noise, or the model's
    error, which 1 / s amplifies) no longer drives the arm along a direction whose motion the camera
    would hardly show. On the decoder's runaway trials it stops them, but short of the goal, and it
    slows the others (README); 0 (default): the plain Newton metric.
    action_trust_window (newton with action_error "goal"; steps, 0: off): the action ridge adapts
    per trial, as Levenberg-Marquardt's damping does, to how well the world answers the model.
    Every step the model predicts how much the command it sends will lower the observed error to
    the goal, mean((x - rho)^2) (`free_energy.predicted_error_reduction`, from J at the belief);
    every action_trust_window steps the fall actually observed over the window (two frames'
    noise, whatever the window's length) is compared with the sum of those predictions: a
    gain ratio under 1/4 raises the trial's ridge (x4, from TRUST_RIDGE_START to TRUST_RIDGE_MAX),
    one over 3/4 lowers it (/4, back to action_ridge), and a window whose predicted fall is below
    action_trust_floor (mean squared units; the default is a few times the frame-to-frame noise
    of that error on the benchmark's camera) is not judged (`free_energy.adapt_action_ridge`).
    A trial whose arm moves as the model expects keeps the plain Newton action; one whose
    commands the image does not answer (a direction the model sees wrongly, a joint at its limit)
    has them damped.
    action_blur (action_error "goal"; pixels, 0: off): the action descends the goal error seen
    through a Gaussian low-pass B of this std (`image_blur.GaussianBlur`): e_rho becomes B (x - rho)
    and the Newton metric and predictions use B J (the gradient method's term is J^T B (B e_rho));
    the trust window judges that blurred error. An arm whose silhouette has left the goal's still
    gets a pull from the blurred edges, and the small mismatches between the model's image and
    the world's, which B smooths away, weigh less. The fixed point x = rho is the same. With
    the decoder, 2 px raised success on the tuning trials and cut the steps, but left the full
    benchmark's success as it was (README), so 0 (off) is the default.
    action_blur_when_still (with action_blur; steps, 0: off): each trial acts on the unblurred error
    until it has sent no command (every joint under min_command) for this many steps in a row,
    then on the blurred one to the end. A trial that the unblurred error has brought to the goal
    stays there (x = rho is both errors' fixed point); one it has left still short of the goal, at
    a pose where the model's Jacobian sees no way down (J^T (x - rho) = 0 with x != rho: a J that
    places an edge a pixel off, a silhouette that no longer overlaps the goal's), gets the blurred
    error's wider, smoother pull from there. The trial's trust window restarts at the switch.
    action_blur_above (with action_blur_when_still; mean squared error): only a still trial whose
    unblurred error to the goal is at least this switches. Measured on the benchmark, a trial
    that has converged also goes still, and the blurred Newton step there (B J is weaker and
    worse conditioned than J) can run away on the camera noise (README); 0: every still trial.
    action_limit_tol (newton with action_error "goal"; rad, 0: off): a joint whose belief lies
    within this of a joint limit (the belief is clamped to the limits) and that the action's Newton
    displacement would push past it is held out of the solve: its column of J and its gradient
    are zeroed and the system solved again, so it gets no command and the other joints the Newton
    displacement of the problem without it (one active-set pass). Without the hold, the world
    drops the pinned joint's part of the displacement and executes the rest, which was solved
    as if that joint moved.
    efference_copy (action_error "goal"; an extension): the belief also moves by the velocity
    command the step sends, mu += dt (mu_dot + a_sent): the paper's first-order belief dynamics,
    mu_dot[0] = mu[1] + ..., with mu[1] the agent's own command (its experiments set mu[1] = 0).
    The belief no longer waits for the attractor and the image to carry it along the way the arm
    is moving, so the action's Jacobian is taken further along that way, nearer the goal (in the
    benchmark's first level-2 chunk, the median distance of belief to goal after 100 steps fell
    from 10.7 to 2.6 deg; README). Not with the paper's action error: that action moves the arm
    toward the belief, which would then move away by the same command. False (default): the paper.
    reperceive_when_still (steps, 0: off; an extension): a trial that has sent no command for this
    many steps in a row has its belief re-estimated from the current frame by perceptual inference
    alone (`perceive`, Newton, from its belief, at most REPERCEIVE_STEPS steps, through a Gaussian
    low-pass of reperceive_blur pixels, 0: none), and again after as many more still steps. In action the
    belief moves mostly by the attractor and the efference copy, the perception gain K being small,
    so it can end degrees from the arm; the action's Jacobian, taken there, then sees no way down
    the error left (J^T (x - rho) = 0 with x != rho) and the arm stops short of the goal. Taken
    at the arm's perceived pose the Jacobian does (README).
    goal_mu_tol (rad; with reset's goal_mu, an extension): reset(mu0, goal, goal_mu=...) gives the
    agent an estimate of the goal's joint angles, e.g. perception of the goal image itself (the
    benchmark's action_goal_inference). Each trial then first drives its arm the joint space's way
    to goal_mu (its action's displacement mu - goal_mu instead of the image's Newton displacement,
    the same clamp, gains and clip; the attractor on its belief off, so that the belief follows the
    arm, by perception and the efference copy, instead of running ahead of it) until its belief is
    within goal_mu_tol of goal_mu (max over the joints), and from then on acts on the error to the
    goal image as before (its trust window restarting). Far from the goal the image's error says
    little about the way there (the arm's silhouette may not overlap the goal's); goal_mu, found by
    a global search, does. Newton with action_error "goal" only.
    Call `reset(mu0, goal=None)`, then `step(observation)` once per camera frame.
    A single trial (B = 1) that diverges raises DivergenceError; in a batch it is marked failed.
    """

    def __init__(self, model, params: InferenceParams, *, gradient_space: str | None = None,
                 clamp_to_limits: bool = True, method: str = "gradient", jacobian_tol: float = 0.0,
                 max_step: float = 0.05, action_error: str = "prediction", action_ridge: float = 0.0,
                 action_trust_window: int = 0, action_trust_floor: float = 2e-5, action_blur: float = 0.0,
                 action_blur_when_still: int = 0, action_blur_above: float = 0.0, action_limit_tol: float = 0.0,
                 efference_copy: bool = False, reperceive_when_still: int = 0, reperceive_blur: float = 0.0,
                 goal_mu_tol: float = 0.05):
        if not isinstance(params, InferenceParams):
            raise ValueError(f"Expected params as an InferenceParams; got {type(params).__name__}")
        if method not in ("gradient", "newton"):
            raise ValueError(f"Expected method 'gradient' or 'newton'; got {method!r}")
        if not isinstance(clamp_to_limits, bool):
            raise ValueError(f"Expected clamp_to_limits a bool; got {clamp_to_limits!r}")
        jacobian_tol = nonnegative(jacobian_tol, "jacobian_tol", "rad")
        if jacobian_tol > 0 and method != "newton":
            raise ValueError(f"Expected jacobian_tol only with method='newton'; got method={method!r}")
        max_step = positive(max_step, "max_step", "rad")
        action_ridge = nonnegative(action_ridge, "action_ridge", "the Newton metric's ridge")
        if action_ridge > 0 and method != "newton":
            raise ValueError(f"Expected action_ridge only with method='newton'; got method={method!r}")
        if action_error not in ACTION_ERRORS:
            raise ValueError(f"Expected action_error in {ACTION_ERRORS}; got {action_error!r}")
        action_trust_window = nonnegative_int(action_trust_window, "action_trust_window", "steps")
        if action_trust_window and (method != "newton" or action_error != "goal"):
            raise ValueError("Expected action_trust_window only with method='newton' and action_error='goal'; got "
                             f"method={method!r}, action_error={action_error!r}")
        action_trust_floor = positive(action_trust_floor, "action_trust_floor", "the ridge's lower bound")
        action_blur = nonnegative(action_blur, "action_blur", "pixels")
        if action_blur and action_error != "goal":
            raise ValueError(f"Expected action_blur only with action_error='goal'; got action_error={action_error!r}")
        action_blur_when_still = nonnegative_int(action_blur_when_still, "action_blur_when_still", "steps")
        if action_blur_when_still and not action_blur:
            raise ValueError(f"Expected action_blur_when_still only with action_blur > 0; got action_blur={action_blur!r}")
        self.action_blur_when_still = action_blur_when_still
        action_blur_above = nonnegative(action_blur_above, "action_blur_above", "mean squared error")
        if action_blur_above and not action_blur_when_still:
            raise ValueError("Expected action_blur_above only with action_blur_when_still > 0; got "
                             f"action_blur_when_still={action_blur_when_still!r}")
        self.action_blur_above = float(action_blur_above)
        action_limit_tol = nonnegative(action_limit_tol, "action_limit_tol", "rad")
        if action_limit_tol and (method != "newton" or action_error != "goal" or not clamp_to_limits):
            raise ValueError("Expected action_limit_tol only with method='newton', action_error='goal' and "
                             f"clamp_to_limits; got method={method!r}, action_error={action_error!r}, "
                             f"clamp_to_limits={clamp_to_limits!r}")
        self.action_limit_tol = float(action_limit_tol)
        if not isinstance(efference_copy, bool):
            raise ValueError(f"Expected efference_copy a bool; got {efference_copy!r}")
        if efference_copy and action_error != "goal":
            raise ValueError("Expected efference_copy only with action_error='goal' (the paper's action chases the "
                             f"belief, which would then move with it); got action_error={action_error!r}")
        self.efference_copy = efference_copy
        reperceive_when_still = nonnegative_int(reperceive_when_still, "reperceive_when_still", "steps")
        self.reperceive_when_still = reperceive_when_still
        self.reperceive_blur = nonnegative(reperceive_blur, "reperceive_blur", "pixels")
        self.goal_mu_tol = nonnegative(goal_mu_tol, "goal_mu_tol", "rad")
        if self.goal_mu_tol == 0:
            raise ValueError("Expected goal_mu_tol > 0 (rad: a belief within it of goal_mu turns to the goal image; "
                             "at 0 no noisy belief ever would); got 0.0")
        self.action_blur = float(action_blur)
        self._blur = GaussianBlur(action_blur) if action_blur else None
        self.action_trust_window = action_trust_window
        self.action_trust_floor = action_trust_floor
        self.action_error = action_error
        self.action_ridge = action_ridge
        self.method = method
        self.jacobian_tol = jacobian_tol
        self.max_step = max_step
        check_model(model)
        self.model = model
        self._engine, self._observe = sensory_form(model)
        self.params = params
        self.gradient_space = params.gradient_space if gradient_space is None else gradient_space
        if self.gradient_space not in GRADIENT_SPACES:
            raise ValueError(f"Expected gradient_space in {GRADIENT_SPACES}; got {self.gradient_space!r}")
        self.clamp_to_limits = clamp_to_limits
        self.mu: torch.Tensor | None = None
        self.a: torch.Tensor | None = None
        self.goal: torch.Tensor | None = None
        self.goal_mu: torch.Tensor | None = None
        self._far: torch.Tensor | None = None
        self.sigma_v: torch.Tensor | None = None
        self.adapted: torch.Tensor | None = None
        self.failed: torch.Tensor | None = None
        self._jac: torch.Tensor | None = None
        self._jac_at: torch.Tensor | None = None
        self.messages: list[str] = []
        self.steps = 0

    def reset(self, mu0: torch.Tensor, goal=None, goal_mu: torch.Tensor | None = None) -> None:
        """Start B trials: belief mu0 (B, n) rad, velocity 0, optional goal image rho.

        goal: (B, 1, H, W) in [0, 1], or (1, 1, H, W) shared by all trials; None: no attractor.
        goal_mu: (B, n) rad, an estimate of the goal's joint angles (see goal_mu_tol); needs a
        goal, method "newton" and action_error "goal".
        """
        mu0 = check_beliefs(self.model, mu0, clamp_to_limits=self.clamp_to_limits)
        if goal_mu is not None:
            if goal is None or self.method != "newton" or self.action_error != "goal":
                raise ValueError("Expected goal_mu only with a goal image, method='newton' and action_error='goal'; "
                                 f"got goal={'None' if goal is None else 'an image'}, method={self.method!r}, "
                                 f"action_error={self.action_error!r}")
            goal_mu = check_beliefs(self.model, goal_mu, name="goal_mu", clamp_to_limits=self.clamp_to_limits)
            if goal_mu.shape != mu0.shape:
                raise ValueError(f"Expected goal_mu shaped like mu0 {tuple(mu0.shape)}; got {tuple(goal_mu.shape)}")
            goal_mu = goal_mu.to(mu0)
        self._scale = gradient_scale(self.model, self.gradient_space, mu0)
        self._bounds = joint_bounds(self.model, mu0) if self.clamp_to_limits else None
        if goal is not None:
            goal_batch = goal.shape[0] if hasattr(goal, "shape") and len(goal.shape) == 4 else None
            like = mu0[:1] if goal_batch == 1 else mu0
            goal = check_images(self.model, goal, like, name="goal")
            goal = goal.expand(mu0.shape[0], *goal.shape[1:])
            if self._observe is not None:
                goal = self._observe(goal)
        batch = mu0.shape[0]
        self.mu, self.a, self.goal = mu0.clone(), torch.zeros_like(mu0), goal
        self.goal_mu = goal_mu
        self._far = None if goal_mu is None else (mu0 - goal_mu).abs().amax(dim=1) > self.goal_mu_tol
        self.sigma_v = torch.full((batch,), self.params.sigma_v, dtype=mu0.dtype, device=mu0.device)
        self.adapted = torch.zeros(batch, dtype=torch.bool, device=mu0.device)
        self.failed = torch.zeros(batch, dtype=torch.bool, device=mu0.device)
        self._jac, self._jac_at = None, None
        self._ridge = torch.full((batch,), self.action_ridge, dtype=mu0.dtype, device=mu0.device)
        self._window_error = torch.full((batch,), math.nan, dtype=mu0.dtype, device=mu0.device)
        self._window_fall = torch.zeros(batch, dtype=mu0.dtype, device=mu0.device)
        self._blurred = torch.zeros(batch, dtype=torch.bool, device=mu0.device)
        self._still = torch.zeros(batch, dtype=torch.long, device=mu0.device)
        self.messages = []
        self.steps = 0

    def _check_reset(self, what: str) -> None:
        if self.mu is None:
            raise RuntimeError(f"Expected reset(mu0) before {what}; got {what} on an agent that was never reset")

    @property
    def action_ridges(self) -> torch.Tensor:
        """(B,) each trial's current action ridge (action_ridge, or as action_trust_window adapted it)."""
        self._check_reset("action_ridges")
        return self._ridge.clone()

    def step(self, observation) -> AgentStep:
        """One iteration of Algorithm 1 on observation (B, 1, H, W) in [0, 1] (tensor or array)."""
        self._check_reset("step()")
        p, t = self.params, self.steps
        x_all = check_images(self.model, observation, self.mu, name="observation")
        batch = self.mu.shape[0]
        if self.reperceive_when_still:
            self._reperceive(x_all)
        if self._observe is not None:
            x_all = self._observe(x_all)
        rows = None if not bool(self.failed.any()) else (~self.failed).nonzero().flatten()

        def live(v):
            return v if rows is None or v is None else v[rows]

        visual_error = torch.full((batch,), math.nan, dtype=self.mu.dtype, device=self.mu.device)
        goal_error = None if self.goal is None else visual_error.clone()
        if rows is None or rows.numel() > 0:
            mu, a, x, goal = live(self.mu), live(self.a), live(x_all), live(self.goal)
            with eval_mode(self._engine):
                reuse = self.method == "newton" and self.jacobian_tol > 0
                if self.method == "newton" and not reuse:
                    g, jac = jacobian_forward(self._engine, mu)
                    g = g.reshape(x.shape)
                else:
                    leaf, g = predict_with_graph(self._engine, mu)
                    jac = self._metric_jacobian(mu, rows) if reuse else None
                if t == 0:
                    check_prediction(g, x, name="observation")
                e_v = prediction_error(x, g)
                err = mean_squared(e_v)
                sigma, adapted = adapt_sigma_v(live(self.sigma_v), live(self.adapted), err, p.gamma,
                                               p.error_threshold)
                with_attractor = goal is not None and p.beta > 0
                e_rho = error_to_goal(x, goal) if goal is not None and self.action_error == "goal" else None
                jac_rho, rho_weight = jac, e_rho  # the action's Jacobian, and its backward pass's weight
                if self._blur is not None and e_rho is not None:
                    sharp, e_rho = e_rho, self._blur(e_rho)
                    rho_weight = self._blur(e_rho) if reuse or self.method != "newton" else None
                    jac_rho = None if jac is None else self._blur.jacobian(jac, x.shape[1:])
                    if self.action_blur_when_still:
                        blurred = live(self._blurred)
                        at = blurred[:, None, None, None]
                        e_rho = torch.where(at, e_rho, sharp)
                        rho_weight = None if rho_weight is None else torch.where(at, rho_weight, sharp)
                        jac_rho = None if jac is None else torch.where(blurred[:, None, None], jac_rho, jac)
                more = e_rho is not None  # a third product on the same graph follows
                trust = bool(self.action_trust_window) and e_rho is not None
                ridge = self._trust_ridge(rows, mean_squared(e_rho)) if trust else self.action_ridge
                if self.method == "newton":
                    if reuse:
                        shift = solve_metric(jac, perception_term(g, leaf, e_v, 1.0,
                                                                  retain_graph=with_attractor or more))
                        pull = solve_metric(jac, attractor_term(g, leaf, goal, 1.0, 1.0, retain_graph=more)) \
                            if with_attractor else None
                        grad_rho = None if e_rho is None else perception_term(g, leaf, rho_weight, 1.0)
                    else:
                        shift = metric_solve(jac, e_v)
                        pull = metric_solve(jac, goal - g) if with_attractor else None
                        grad_rho = None if e_rho is None else jacobian_gradient(jac_rho, e_rho)
                    drive = None if e_rho is None else solve_metric(jac_rho, grad_rho, ridge=ridge)
                    if drive is not None and self.action_limit_tol:
                        drive = self._hold_at_limits(mu, drive, jac_rho, grad_rho, ridge)
                    if drive is not None and self.goal_mu is not None:  # far from goal_mu: its way in joint space
                        drive = torch.where(live(self._far)[:, None], mu.detach() - live(self.goal_mu), drive)
                    term = shift.clamp(-self.max_step, self.max_step) / sigma[:, None]
                    attr = None if pull is None else p.beta * pull.clamp(-self.max_step, self.max_step) / p.sigma_mu
                    if attr is not None and self.goal_mu is not None:  # the arm leads there, the belief follows it
                        attr = torch.where(live(self._far)[:, None], torch.zeros_like(attr), attr)
                    act = term if drive is None else drive.clamp(-self.max_step, self.max_step) / sigma[:, None]
                else:
                    term = perception_term(g, leaf, e_v, sigma, retain_graph=with_attractor or more)
                    attr = attractor_term(g, leaf, goal, p.beta, p.sigma_mu, retain_graph=more) \
                        if with_attractor else None
                    act = term if e_rho is None else perception_term(g, leaf, rho_weight, sigma)
            if self._scale is not None:
                term, act = to_normalized(term, self._scale), to_normalized(act, self._scale)
                attr = None if attr is None else to_normalized(attr, self._scale)
            new_mu = euler_step(mu, belief_derivative(term, attr, p.k), p.dt)
            a_dot = action_derivative(act, p.dt, gate_command(a, p.dt, p.min_command), p.action_damping)
            new_a = clip_action(euler_step(a, a_dot, p.dt), p.action_clip, p.dt)
            if self.efference_copy:
                new_mu = new_mu + gate_command(new_a, p.dt, p.min_command) * p.dt
            bad_mu = ~torch.isfinite(new_mu).all(dim=1)
            bad = bad_mu | ~torch.isfinite(new_a).all(dim=1)
            if self._bounds is not None:
                new_mu = torch.maximum(torch.minimum(new_mu, self._bounds[1]), self._bounds[0])
            if bool(bad.any()):
                live_ids = torch.arange(batch, device=bad.device) if rows is None else rows
                failures = [(int(i), "belief" if bool(b) else "action") for i, b in zip(live_ids[bad], bad_mu[bad])]
                if batch == 1:
                    raise DivergenceError(divergence_message(0, t, failures[0][1]))
                self.messages += [divergence_message(i, t, what) for i, what in failures]
                new_mu = torch.where(bad[:, None], torch.full_like(new_mu, math.nan), new_mu)
                new_a = torch.where(bad[:, None], torch.zeros_like(new_a), new_a)
            self._store(rows, new_mu, new_a, sigma, adapted, bad)
            if self.goal_mu is not None:
                self._arrive(rows, new_mu)
            if (self.action_blur_when_still and e_rho is not None) or self.reperceive_when_still:
                self._count_still(rows, gate_command(new_a, p.dt, p.min_command),
                                  mean_squared(sharp) if self.action_blur_when_still and e_rho is not None else None)
            if trust:
                sent = gate_command(new_a, p.dt, p.min_command) * p.dt
                self._put(self._window_fall, rows, live(self._window_fall) + predicted_error_reduction(jac_rho, e_rho, sent))
            self._put(visual_error, rows, err)
            if goal_error is not None:
                self._put(goal_error, rows, mean_squared(goal - g.detach()))
        self.steps += 1
        action = gate_command(self.a, p.dt, p.min_command)
        return AgentStep(mu=self.mu.clone(), action=action, visual_error=visual_error, goal_error=goal_error,
                         failed=self.failed.clone())

    @property
    def far_from_goal(self) -> torch.Tensor | None:
        """(B,) bool: the trials still driving to reset's goal_mu in joint space; None without it."""
        return None if self._far is None else self._far.clone()

    def _arrive(self, rows, mu: torch.Tensor) -> None:
        """Trials whose belief mu (b, n) is now within goal_mu_tol of goal_mu act on the goal image
        from the next step on, their trust window restarting (it held the joint-space drive's steps)."""
        ids = torch.arange(self._far.shape[0], device=mu.device) if rows is None else rows
        arrived = ids[self._far[ids] & ((mu - self.goal_mu[ids]).abs().amax(dim=1) <= self.goal_mu_tol)]
        if arrived.numel():
            self._far = self._far.clone()
            self._far[arrived] = False
            self._restart_window(arrived)

    def _hold_at_limits(self, mu, drive, jac, grad, ridge) -> torch.Tensor:
        """The action's Newton displacement (b, n) with the joints that it would push past a limit
        their belief is within action_limit_tol of held out of the solve (one active-set pass)."""
        lower, upper = self._bounds
        # the command is -drive (action_derivative): drive > 0 lowers the joint, drive < 0 raises it
        held = ((mu <= lower + self.action_limit_tol) & (drive > 0)) | ((mu >= upper - self.action_limit_tol) & (drive < 0))
        if not bool(held.any()):
            return drive
        free = (~held).to(drive.dtype)
        return solve_metric(jac * free[:, None, :], grad * free, ridge=ridge)

    def _reperceive(self, x_all: torch.Tensor) -> None:
        """The trials still for reperceive_when_still steps in a row (or a multiple of it) get
        their belief re-estimated from this frame by perceptual inference alone (perceive, Newton,
        from their belief). A trial whose re-estimate diverges keeps its belief."""
        still = self._still
        due = ((still > 0) & (still % self.reperceive_when_still == 0) & ~self.failed).nonzero().flatten()
        if due.numel() == 0:
            return
        try:
            res = perceive(self.model, x_all[due], self.mu[due], self.params, REPERCEIVE_STEPS, early_exit=True,
                           method="newton", error_blur=self.reperceive_blur, clamp_to_limits=self.clamp_to_limits)
        except DivergenceError:  # a single trial's re-estimate diverged: it keeps its belief
            return
        mu = self.mu.clone()
        mu[due] = torch.where(res.failed[:, None], mu[due], res.mu.to(mu.dtype))
        self.mu = mu

    def _count_still(self, rows, sent: torch.Tensor, err: torch.Tensor) -> None:
        """Count each live trial's steps in a row with no command sent (sent (b, n)); a trial still
        for action_blur_when_still steps whose unblurred error to the goal err (b,) is at least
        action_blur_above acts on the blurred error from its next step on, and its trust window
        restarts (the window would mix the two errors). err None: count only (reperceive_when_still
        without the blur switch)."""
        ids = torch.arange(self._still.shape[0], device=sent.device) if rows is None else rows
        still = torch.where((sent == 0).all(dim=1), self._still[ids] + 1, torch.zeros_like(self._still[ids]))
        self._still[ids] = still
        if err is None:
            return
        switch = ids[(still >= self.action_blur_when_still) & (err >= self.action_blur_above) & ~self._blurred[ids]]
        self._blurred[switch] = True
        self._restart_window(switch)

    def _restart_window(self, ids: torch.Tensor) -> None:
        """The trust windows of trials `ids` start afresh at their next judgement (the window
        would otherwise mix two kinds of action)."""
        self._window_error[ids] = math.nan

    @property
    def blurred(self) -> torch.Tensor:
        """(B,) bool: the trials that act on the blurred error (all of them with action_blur and
        action_blur_when_still 0; with action_blur_when_still, those that have been still that long)."""
        self._check_reset("blurred")
        if not self.action_blur_when_still:
            return torch.full_like(self._blurred, bool(self.action_blur))
        return self._blurred.clone()

    def _trust_ridge(self, rows, err: torch.Tensor) -> torch.Tensor:
        """The live trials' action ridge for this step, judging the window that ends here (see
        action_trust_window); err (b,) is this frame's mean squared error to the goal."""
        def live(v):
            return v if rows is None else v[rows]

        if self.steps % self.action_trust_window == 0:
            if self.steps > 0:
                self._put(self._ridge, rows, adapt_action_ridge(
                    live(self._ridge), live(self._window_error) - err, live(self._window_fall),
                    floor=self.action_trust_floor, base=self.action_ridge, start=TRUST_RIDGE_START,
                    largest=TRUST_RIDGE_MAX))
            self._put(self._window_error, rows, err)
            self._put(self._window_fall, rows, torch.zeros_like(err))
        return live(self._ridge)

    def _metric_jacobian(self, mu: torch.Tensor, rows) -> torch.Tensor:
        """The metric's J (b, P, n) for the live rows, taken afresh where stale (see jacobian_tol)."""
        if self._jac is None:
            self._jac, self._jac_at = jacobian_forward(self._engine, mu)[1], mu.detach().clone()
            return self._jac
        ids = torch.arange(mu.shape[0], device=mu.device) if rows is None else rows
        stale = (mu.detach() - self._jac_at[ids]).abs().amax(dim=1) > self.jacobian_tol
        if bool(stale.any()):
            self._jac, self._jac_at = self._jac.clone(), self._jac_at.clone()
            self._jac[ids[stale]] = jacobian_forward(self._engine, mu[stale])[1]
            self._jac_at[ids[stale]] = mu[stale].detach()
        return self._jac[ids]

    def keep(self, rows) -> None:
        """Go on with only the trials `rows`: indices into the current batch (in that order), or a
        (B,) bool mask of the trials to keep.

        Benchmarks drop finished trials so that later steps cost less; messages keep their old
        trial numbers.
        """
        self._check_reset("keep()")
        rows = torch.as_tensor(rows, device=self.mu.device)
        if rows.numel() == 0:
            rows = rows.long()  # torch.as_tensor([]) is float
        batch = len(self.mu)
        if rows.dtype == torch.bool:
            if rows.shape != (batch,):
                raise ValueError(f"Expected a bool mask of shape ({batch},); got {tuple(rows.shape)}")
            rows = rows.nonzero().flatten()
        if rows.is_floating_point() or rows.is_complex() or rows.ndim != 1:
            raise ValueError(f"Expected rows a 1-D tensor of int indices or a bool mask; got {rows.dtype} of shape "
                             f"{tuple(rows.shape)}")
        rows = rows.long()
        if len(rows) and (int(rows.min()) < 0 or int(rows.max()) >= batch):
            raise ValueError(f"Expected row indices in [0, {batch}); got {rows.tolist()}")
        for name in ("mu", "a", "goal", "goal_mu", "_far", "sigma_v", "adapted", "failed", "_jac", "_jac_at", "_ridge",
                     "_window_error", "_window_fall", "_blurred", "_still"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, value[rows])

    @staticmethod
    def _put(full: torch.Tensor, rows, values: torch.Tensor) -> None:
        if rows is None:
            full.copy_(values)
        else:
            full[rows] = values

    def _store(self, rows, mu, a, sigma, adapted, bad) -> None:
        if rows is None:
            self.mu, self.a, self.sigma_v, self.adapted = mu, a, sigma, adapted
            self.failed = self.failed | bad
        else:
            for name, value in (("mu", mu), ("a", a), ("sigma_v", sigma), ("adapted", adapted)):
                full = getattr(self, name).clone()
                full[rows] = value
                setattr(self, name, full)
            self.failed = self.failed.clone()
            self.failed[rows] = bad


# -- closed loop ---------------------------------------------------------------------------------
@dataclass
class ClosedLoopLog:
    """What `run_closed_loop` records, numpy arrays; T steps, B trials, n joints.

    q, mu: (T + 1, B, n) joint angles of the worlds and beliefs (rad), row 0 the start.
    action: (T, B, n) velocity commands sent (rad/s).
    visual_error: (T, B) mean squared error x - g(mu) at each step.
    goal_error: (T + 1, B, n) |q - q_goal| (rad); NaN when the goal was given as an image.
    goal_image_error: (T + 1, B) mean squared error between the observation and the goal image.
    failed: (B,) bool; messages: what failed, with trial and step.
    """

    q: np.ndarray
    mu: np.ndarray
    action: np.ndarray
    visual_error: np.ndarray
    goal_error: np.ndarray
    goal_image_error: np.ndarray
    failed: np.ndarray
    messages: list[str]


def _batch_array(value, batch: int, width: int, name: str) -> np.ndarray:
    v = np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value, dtype=np.float64)
    if v.ndim == 1:
        v = v[None]
    if v.shape != (batch, width):
        raise ValueError(f"Expected {name} of shape ({batch}, {width}) (or ({width},) for one world); got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"Expected finite {name}; got {v}")
    return v


def run_closed_loop(agent: ActiveInferenceAgent, worlds, q0, goal, steps: int, *,
                    mu0: torch.Tensor | None = None, goal_mu: torch.Tensor | None = None) -> ClosedLoopLog:
    """Drive one world or a list of B worlds with `agent` for `steps` steps of agent.params.dt.

    worlds: objects with reset(q) -> obs (1, H, W), step(velocity, dt) -> obs and joint_angles
        (e.g. renderers.NaoWorld).
    q0: (B, n) or (n,) start angles (rad). goal: (B, n) / (n,) goal angles (rad; the goal image is
        each world's observation there, as in the paper), (B, 1, H, W) / (1, H, W) goal images, or None.
    mu0: (B, n) initial belief (tensor; sets device and dtype); None: q0 (the paper), on the
        model's device in the default dtype.
    goal_mu: (B, n) rad, the agent's estimate of the goal's angles (ActiveInferenceAgent.reset).
    """
    worlds = list(worlds) if isinstance(worlds, (list, tuple)) else [worlds]
    if not is_int(steps) or steps < 1:
        raise ValueError(f"Expected steps as an int >= 1; got {steps!r}")
    batch, n = len(worlds), len(agent.model.joint_names)
    for world in worlds:  # a world that names its joints (NaoWorld does) must name the model's, in its order
        names = getattr(world, "joint_names", None)
        if names is not None and tuple(names) != tuple(agent.model.joint_names):
            raise ValueError(f"Expected worlds with the model's joints {tuple(agent.model.joint_names)}; got "
                             f"{type(world).__name__} with {tuple(names)}")
    q0 = _batch_array(q0, batch, n, "q0")
    goal_q, goal_images = None, None
    if goal is not None:
        shape = tuple(goal.shape) if hasattr(goal, "shape") else np.shape(goal)
        if len(shape) in (1, 2):
            goal_q = _batch_array(goal, batch, n, "goal")
            goal_images = np.stack([w.reset(q) for w, q in zip(worlds, goal_q)])
        else:
            goal_images = np.asarray(goal.detach().cpu() if isinstance(goal, torch.Tensor) else goal)
            goal_images = goal_images[None] if goal_images.ndim == 3 else goal_images
    if mu0 is not None and isinstance(mu0, torch.Tensor) and (mu0.ndim != 2 or mu0.shape[0] != batch):
        raise ValueError(f"Expected mu0 of shape (B={batch}, {n}), one belief per world; got shape {tuple(mu0.shape)}")
    obs = np.stack([w.reset(q) for w, q in zip(worlds, q0)])
    if mu0 is None:
        device = getattr(agent.model, "device", torch.device("cpu"))
        mu0 = torch.as_tensor(q0, dtype=torch.get_default_dtype(), device=device)
    agent.reset(mu0, None if goal_images is None else torch.as_tensor(goal_images), goal_mu=goal_mu)
    dt = agent.params.dt

    qs, mus = [np.stack([w.joint_angles for w in worlds])], [agent.mu.detach().cpu().numpy()]
    actions, vis_errors = [], []
    goal_img_err = [] if goal_images is None else [((obs - goal_images) ** 2).reshape(batch, -1).mean(1)]
    for _ in range(steps):
        out = agent.step(torch.as_tensor(obs, dtype=agent.mu.dtype, device=agent.mu.device))
        act = out.action.detach().cpu().numpy().astype(np.float64)
        failed = out.failed.cpu().numpy()
        obs = np.stack([o if f else w.step(a, dt) for w, a, o, f in zip(worlds, act, obs, failed)])
        qs.append(np.stack([w.joint_angles for w in worlds]))
        mus.append(out.mu.detach().cpu().numpy())
        actions.append(act)
        vis_errors.append(out.visual_error.detach().cpu().numpy())
        if goal_images is not None:
            goal_img_err.append(((obs - goal_images) ** 2).reshape(batch, -1).mean(1))
        if failed.all():
            break
    q = np.stack(qs)
    goal_error = np.abs(q - goal_q[None]) if goal_q is not None else np.full(q.shape, np.nan)
    goal_image_error = np.stack(goal_img_err) if goal_img_err else np.full(q.shape[:2], np.nan)
    return ClosedLoopLog(q=q, mu=np.stack(mus), action=np.stack(actions), visual_error=np.stack(vis_errors),
                         goal_error=goal_error, goal_image_error=goal_image_error,
                         failed=agent.failed.cpu().numpy(), messages=list(agent.messages))
