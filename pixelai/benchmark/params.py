"""Inference parameters the benchmark uses for each model, task, level and update method.

"gradient" (the paper's Algorithm 1): the project's models take radians, so the start is
`InferenceParams.tuned` (the paper's values carried over by the chain factor), with the action
damped (`action_damping`, see InferenceParams) and the attractor strengthened, as measured by
`experiments/tune_params.py --method gradient`.

"newton" (the Laplace-Newton extension): the terms are displacements in radians, so the
values have other units: Sigma_v is the stiffness (s^2) of the spring between the arm and the
belief, beta the attractor's rate (1/s), action_damping its damping (1/s, critical for
Sigma_v = 0.012: 2 sqrt(dt / Sigma_v) = 4.6). Found by

    python experiments/tune_params.py --model silhouette --task action --level 1 \
        --method newton --sigma-v 0.012 0.03 --beta 2 --damping 4.6 --steps 400 --cores 4 --tests-per-core 2 \
        --action-error prediction

on the tuning set (seed 1): goal error 0.14 deg, 100 % success at Sigma_v 0.012 (0.25 deg, 88 %
at 0.03), with the paper's action error; the benchmark's action error x - rho keeps them (README:
the decoder's tuning-set success with it, and beta and K screened around them). For perception
the Newton step does not use Sigma_v, dt or K.
"""

from __future__ import annotations

from dataclasses import replace

from ..inference_params import InferenceParams

METHODS = ("gradient", "newton")

OVERRIDES: dict[tuple[str, str], dict] = {
    ("gradient", "perception"): dict(sigma_v=1500.0),
    ("gradient", "action"): dict(sigma_v=80.0, beta=5e-4, action_damping=3.0),
    ("newton", "action"): dict(sigma_v=0.012, beta=2.0, k=1e-3, action_damping=4.6),
}
"""(method, task) -> fields replacing those of InferenceParams.tuned(task, level)."""


def benchmark_params(model: str, task: str, level: int, method: str = "newton") -> InferenceParams:
    """The parameters the benchmark runs `model` with (the same for every model: the values
    were tuned on the built-ins and carry over to models of the same image scale)."""
    if method not in METHODS:
        raise ValueError(f"Expected method in {METHODS}; got {method!r}")
    base = InferenceParams.tuned(task, level)
    change = dict(OVERRIDES.get((method, task), {}))
    if task == "perception" and level == 3 and "sigma_v" in change:
        change["sigma_v"] /= 10.0  # level 3 keeps the paper's ratio: Sigma_v / 10, then x gamma = 10
    return replace(base, **change)
