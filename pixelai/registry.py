"""Forward models by name: built-ins plus the entry-point group ``pixelai.forward_models``.

Entries are "module:attr" strings, imported only when the model is loaded. ``attr`` is a
ForwardModel subclass or a factory; it is called with the options given to load_forward_model.
"""

from __future__ import annotations

import importlib
from importlib import metadata

from .forward_model import ForwardModel

ENTRY_POINT_GROUP = "pixelai.forward_models"

BUILTIN_MODELS = {
    "decoder": "pixelai.conv_decoder:load_shipped_decoder",
    "silhouette": "renderers.silhouette_model:SilhouetteModel",
    "fusion": "pixelai.fused_model:load_fusion",
    "ensemble": "pixelai.ensemble_model:load_ensemble",
    "shaded": "renderers.learned_shading:load_shipped_shaded",
}


def _entry_points() -> dict[str, str]:
    found = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep.value)
    return found


def _all() -> dict[str, str]:
    models = dict(_entry_points())
    models.update(BUILTIN_MODELS)  # a plugin cannot shadow a built-in
    return models


def available_forward_models() -> list[str]:
    """Names accepted by load_forward_model, sorted."""
    return sorted(_all())


def _resolve(target: str):
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise ValueError(f"Expected an entry of the form 'module:attr'; got {target!r}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ImportError(
            f"Forward model entry {target!r} could not be imported ({exc}). "
            "Install its package (for the built-ins: `pip install -e .` in the PixelAI checkout)."
        ) from exc
    obj = module
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def load_forward_model(name: str, **options) -> ForwardModel:
    """Build the forward model registered under `name` with keyword `options`."""
    models = _all()
    if name not in models:
        raise ValueError(f"Expected a forward model name in {sorted(models)}; got {name!r}")
    model = _resolve(models[name])(**options)
    if not isinstance(model, ForwardModel):
        raise TypeError(
            f"Expected {models[name]!r} to produce a pixelai.ForwardModel; got {type(model).__name__}"
        )
    return model
