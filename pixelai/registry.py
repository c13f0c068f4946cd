"""Forward models by name: built-ins plus the entry-point group ``pixelai.forward_models``.

Entries are "module:attr" strings, imported only when the model is loaded. ``attr`` is a
ForwardModel subclass or a factory; it is called with the options given to load_forward_model.
"""

from __future__ import annotations

import importlib
import inspect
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
    if not isinstance(name, str) or name not in models:
        raise ValueError(f"Expected a forward model name in {sorted(models)}; got {name!r}")
    factory = _resolve(models[name])
    _check_options(name, factory, options)
    model = factory(**options)
    if not isinstance(model, ForwardModel):
        raise TypeError(
            f"Expected {models[name]!r} to produce a pixelai.ForwardModel; got {type(model).__name__}"
        )
    return model


def _check_options(name: str, factory, options: dict) -> None:
    """ValueError naming the options `factory` takes when `options` holds one it does not."""
    try:
        parameters = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):  # no signature to read (e.g. a builtin): the factory checks itself
        return
    if any(p.kind is p.VAR_KEYWORD for p in parameters):
        return
    known = [p.name for p in parameters if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"Expected options of forward model {name!r} among {known}; got {unknown}")
