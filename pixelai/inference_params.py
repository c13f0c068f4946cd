"""InferenceParams: every constant of the free-energy update (paper sections 3 and 4.3, Table 1).

Gradient space. The released experiments took dg/dmu with respect to the decoder's
*normalised* input (mu_n = (mu - min) * s - 1, s = 2 / (max - min) per joint) and applied it
directly to the raw angles. `gradient_space="normalized"` reproduces that: the engine divides the
radian gradient by the model's `input_scale` s. The `paper` presets carry
`gradient_space="normalized"`, so a decoder loaded with `ConvDecoder.from_reference` (or any model
trained on the authors' normalisation and exposing `input_scale`) runs exactly as it ran for the
authors. Models that take plain radians and have no `input_scale` (e.g. the silhouette model) use
`gradient_space="radians"` and the `tuned` presets.

The `tuned` presets are the paper values carried over to the radian gradient by a chain factor
c = max_j s_j: Sigma_v * c and beta / c. The authors' step matrix is dt K S^-1/2 J^T J S^-1/2 / Sigma_v
(S = diag(s), J = dg/dmu in rad); with c >= max s the radian one, dt K J^T J / (c Sigma_v), has no
larger eigenvalue, so every setting that was stable for them stays stable (joints with a wider
range, s_j < c, converge up to c / s_j times slower). The default c is CHAIN_FACTOR (1.32, from the
joint limits, which the authors' uniform samples span); pass the model's own max input_scale to
`tuned` when it has one. These presets are derived, not yet measured: re-tune them against the
shipped decoder (benchmark issue).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from .constants import JOINT_LIMITS, JOINT_NAMES
from .number_checks import is_real

GRADIENT_SPACES = ("radians", "normalized")
TASKS = ("perception", "action")
LEVELS = (1, 2, 3)

CHAIN_FACTOR = max(2.0 / (JOINT_LIMITS[n][1] - JOINT_LIMITS[n][0]) for n in JOINT_NAMES)
"""max_j 2 / (upper_j - lower_j) over JOINT_NAMES: d(normalised input)/d(rad) of the stiffest joint."""

# Table 1 and facts.md ("Algorithm constants in the released experiments").
_PAPER = {
    ("perception", 1): dict(sigma_v=2e4, dt=0.1, k=1.0),
    ("perception", 2): dict(sigma_v=2e4, dt=0.1, k=1.0),
    ("perception", 3): dict(sigma_v=2e3, dt=0.1, k=1.0, gamma=10.0, error_threshold=0.01),
    ("action", 1): dict(sigma_v=6e2, beta=2e-5, dt=0.065, k=1e-3, sigma_mu=1.0),
    ("action", 2): dict(sigma_v=2e2, beta=5e-5, dt=0.065, k=1e-3, sigma_mu=1.0),
    ("action", 3): dict(sigma_v=20.0, beta=5e-4, dt=0.065, k=1e-3, sigma_mu=1.0),
}


@dataclass(frozen=True)
class InferenceParams:
    """Constants of one inference run; validated on construction (ValueError otherwise).

    sigma_v: visual variance Sigma_v (per pixel, [0, 1] grey scale squared), > 0.
    k: gain K_Sigma_v on the belief update (Algorithm 1, line 7), > 0.
    beta: attractor gain (Eq. attractor), >= 0; used only when a goal image is given.
    sigma_mu: variance Sigma_mu of the belief dynamics, > 0 (the paper keeps it at 1).
    gamma: factor applied once to sigma_v, the first step the mean squared visual error is
        <= error_threshold (level-3 perception), > 0.
    error_threshold: that threshold (mean squared error on the [0, 1] scale), or None: never.
    dt: Euler time step (s), > 0.
    action_clip: largest joint change per step (rad), |a| <= action_clip / dt; default 2 deg.
    min_command: smallest joint change sent (rad); components with |a * dt| below it are 0.
    action_damping: lambda (1/s), a_dot = -(dg^T e_v / Sigma_v) dt - lambda * (velocity sent).
        0 is the paper. The paper's a integrates the error twice (a, then q): an undamped
        spring between q and mu. Gazebo's joint controllers damped it; a kinematic world does
        not, so the project's tuned action presets set lambda > 0.
    gradient_space: "normalized" (divide dg/dmu^T e by the model's input_scale, as the authors)
        or "radians" (use it as it is).
    Change a field with `dataclasses.replace(params, field=value)` (validated again).
    """

    sigma_v: float
    k: float = 1.0
    beta: float = 0.0
    sigma_mu: float = 1.0
    gamma: float = 1.0
    error_threshold: float | None = None
    dt: float = 0.1
    action_clip: float = math.radians(2.0)
    min_command: float = 0.002
    action_damping: float = 0.0
    gradient_space: str = "radians"

    def __post_init__(self):
        rules = {"sigma_v": "> 0", "k": "> 0", "beta": ">= 0", "sigma_mu": "> 0", "gamma": "> 0",
                 "error_threshold": ">= 0", "dt": "> 0", "action_clip": "> 0", "min_command": ">= 0",
                 "action_damping": ">= 0"}
        for f in fields(self):
            if f.name not in rules or (f.name == "error_threshold" and self.error_threshold is None):
                continue
            value = getattr(self, f.name)
            ok = is_real(value) and math.isfinite(value)
            if ok:
                ok = value > 0 if rules[f.name] == "> 0" else value >= 0
            if not ok:
                raise ValueError(f"Expected {f.name} finite and {rules[f.name]}; got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.gradient_space not in GRADIENT_SPACES:
            raise ValueError(f"Expected gradient_space in {GRADIENT_SPACES}; got {self.gradient_space!r}")

    @classmethod
    def paper(cls, task: str = "perception", level: int = 1) -> "InferenceParams":
        """Table 1 and the released constants for `task` ("perception" | "action") and `level`.

        gradient_space="normalized": meant for a decoder trained on the authors' normalisation
        (one with `input_scale`), e.g. `ConvDecoder.from_reference`.
        """
        _check_task_level(task, level)
        return cls(**_PAPER[(task, level)], gradient_space="normalized")

    @classmethod
    def tuned(cls, task: str = "perception", level: int = 1, *,
              chain_factor: float = CHAIN_FACTOR) -> "InferenceParams":
        """The paper preset carried to gradient_space="radians": sigma_v * c, beta / c.

        For the project's models (any ForwardModel in radians, with or without input_scale).
        c defaults to CHAIN_FACTOR (joint limits); for a decoder, float(model.input_scale.max())
        is its own value (the shipped decoder's data range gives about 1.64, LShoulderRoll).
        Derived by the chain factor, not yet measured against the shipped decoder.
        """
        if not is_real(chain_factor) \
                or not (math.isfinite(chain_factor) and chain_factor > 0):
            raise ValueError(f"Expected chain_factor finite and > 0; got {chain_factor!r}")
        p = cls.paper(task, level)
        return replace(p, sigma_v=p.sigma_v * chain_factor, beta=p.beta / chain_factor, gradient_space="radians")


def _check_task_level(task, level) -> None:
    if task not in TASKS:
        raise ValueError(f"Expected task in {TASKS}; got {task!r}")
    if level not in LEVELS or isinstance(level, bool):
        raise ValueError(f"Expected level in {LEVELS}; got {level!r}")
