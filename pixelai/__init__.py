"""PixelAI: pixel-based deep active inference for body perception and action.

The core (this package) needs torch and numpy only; the simulated NAO and the analytic model
live in the ``renderers`` package (PyBullet, pytorch-kinematics).
"""

from .constants import IMAGE_SHAPE, JOINT_NAMES
from .forward_model import ForwardModel
from .preprocessing import preprocess
from .registry import available_forward_models, load_forward_model

__all__ = [
    "IMAGE_SHAPE",
    "JOINT_NAMES",
    "ForwardModel",
    "available_forward_models",
    "load_forward_model",
    "preprocess",
]
