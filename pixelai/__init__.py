"""PixelAI: pixel-based deep active inference for body perception and action.

The core (this package) needs torch and numpy only; the simulated NAO and the analytic model
live in the ``renderers`` package (PyBullet, pytorch-kinematics).
"""

from .agent import ActiveInferenceAgent, AgentStep, ClosedLoopLog, run_closed_loop
from .constants import IMAGE_SHAPE, JOINT_NAMES
from .conv_decoder import ConvDecoder
from .ensemble_model import EnsembleModel
from .forward_model import ForwardModel
from .fused_model import FusedModel
from .inference_params import InferenceParams
from .perception import DivergenceError, PerceptionResult, perceive
from .preprocessing import preprocess
from .registry import available_forward_models, load_forward_model

__all__ = [
    "IMAGE_SHAPE",
    "ConvDecoder",
    "EnsembleModel",
    "JOINT_NAMES",
    "ForwardModel",
    "FusedModel",
    "available_forward_models",
    "load_forward_model",
    "preprocess",
    "ActiveInferenceAgent",
    "AgentStep",
    "ClosedLoopLog",
    "DivergenceError",
    "InferenceParams",
    "PerceptionResult",
    "perceive",
    "run_closed_loop",
]
