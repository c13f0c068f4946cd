"""Inference parameters the benchmark uses for each built-in model, task and level.

The paper's presets (`InferenceParams.paper`) are for a decoder trained with the authors'
normalisation and gradient convention. The project's models take radians, so the benchmark
starts from `InferenceParams.tuned` and overrides, per model, the values found by
`experiments/tune_params.py` (a small grid on a tuning trial set with another seed than the
benchmark's; the command and its table are in that script's docstring).
"""

from __future__ import annotations

from dataclasses import replace

from ..inference_params import InferenceParams

TUNED_OVERRIDES: dict[tuple[str, str, int], dict] = {}
"""(model, task, level) -> fields replacing those of InferenceParams.tuned(task, level)."""


def benchmark_params(model: str, task: str, level: int) -> InferenceParams:
    """The parameters the benchmark runs `model` with (third-party models: the tuned preset)."""
    base = InferenceParams.tuned(task, level)
    return replace(base, **TUNED_OVERRIDES.get((model, task, level), {}))
