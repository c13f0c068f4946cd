"""NAO's bottom camera: field of view and clipping planes, shared by the world and the analytic model."""

from __future__ import annotations

import math
from dataclasses import dataclass

from pixelai.number_checks import check_number_fields

CAMERA_LINK = "CameraBottom_frame"


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera looking along its frame's +x, with +z up (NAO's CameraBottom frame).

    fov_h_deg, fov_v_deg: full fields of view in degrees (NAO V5: 60.9 x 47.6).
    near, far: clipping distances in metres.
    """

    fov_h_deg: float = 60.9
    fov_v_deg: float = 47.6
    near: float = 0.01
    far: float = 5.0

    def __post_init__(self):
        check_number_fields(self)
        if not (0 < self.fov_h_deg < 180 and 0 < self.fov_v_deg < 180):
            raise ValueError(f"Expected fields of view in (0, 180) deg; got {self.fov_h_deg}, {self.fov_v_deg}")
        if not (0 < self.near < self.far):
            raise ValueError(f"Expected 0 < near < far; got near={self.near}, far={self.far}")

    @property
    def tan_half_h(self) -> float:
        """tan(fov_h / 2), dimensionless."""
        return math.tan(math.radians(self.fov_h_deg) / 2)

    @property
    def tan_half_v(self) -> float:
        """tan(fov_v / 2), dimensionless."""
        return math.tan(math.radians(self.fov_v_deg) / 2)
