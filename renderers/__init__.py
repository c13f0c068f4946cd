"""The simulated NAO (PyBullet) and the analytic forward model (pytorch-kinematics).

Names are imported lazily so that importing one part does not pull in the other's dependencies.
"""

_LAZY = {
    "NaoWorld": "renderers.nao_world:NaoWorld",
    "STANDARD_RESOLUTION": "renderers.nao_world:STANDARD_RESOLUTION",
    "CameraSpec": "renderers.camera:CameraSpec",
    "urdf_path": "renderers.assets:urdf_path",
    "SilhouetteModel": "renderers.silhouette_model:SilhouetteModel",
    "ShadedSilhouetteModel": "renderers.learned_shading:ShadedSilhouetteModel",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name not in _LAZY:
        raise AttributeError(f"module 'renderers' has no attribute {name!r}")
    import importlib

    module_name, attr = _LAZY[name].split(":")
    return getattr(importlib.import_module(module_name), attr)
