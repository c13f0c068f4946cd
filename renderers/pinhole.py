"""The rays of the observation grid: NAO's bottom camera as the world renders it, resized and cropped.

The world (PyBullet) projects with the vertical field of view and the frame's aspect ratio, so
the horizontal half-angle is atan(tan(fov_v / 2) * width / height) (60.9 deg for 4:3, as in
CameraSpec). A camera pixel at normalised frame coordinates (u, v) in [0, 1] (from the top-left
corner) looks along

    d = (1, -(2u - 1) tan_h, (1 - 2v) tan_v)   in the CameraBottom frame (+x forward, +z up,
                                               image right = -y),

normalised to unit length. Preprocessing resizes the frame to 80x60 (OpenCV's bilinear, whose
output pixel centres sit at ((j + 0.5) / 80, (i + 0.5) / 60) of the frame) and keeps rows 2..57,
so observation pixel (i, j) looks along the ray through ((j + 0.5) / 80, (i + 2.5) / 60), up to
the rasteriser's sample position: PyBullet's TinyRenderer samples frame pixel (u, v) at
(u / W, (v + 1) / H), half a frame pixel left of and below its centre (integer raster
coordinates, rows counted from the bottom; measured with the exact mesh ellipsoid of the hand,
see tests/test_silhouette.py). PixelGrid.sample_shift carries that half pixel, so the default
grid samples observation pixel (i, j) at ((j + 0.5) / 80 - 0.5 / 160, (i + 2.5) / 60 + 0.5 / 120)
for the world's standard 160x120 frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from pixelai.preprocessing import CROP_ROWS, RESIZED_WH

from .camera import CameraSpec
from .nao_world import STANDARD_RESOLUTION


@dataclass(frozen=True)
class PixelGrid:
    """Sample points laid on the camera frame: a width x height grid, rows [row_start, row_stop).

    frame: (width, height) of the raw frame the grid is resampled from.
    sample_shift: (right, down) offset of the rasteriser's samples from the frame's pixel
        centres, in frame pixels ((-0.5, 0.5) for PyBullet's TinyRenderer).
    The default is the observation of the world's standard frame: the 80x60 resize of the
    160x120 frame with 2 rows cropped at top and bottom.
    """

    width: int = RESIZED_WH[0]
    height: int = RESIZED_WH[1]
    row_start: int = CROP_ROWS
    row_stop: int = RESIZED_WH[1] - CROP_ROWS
    frame: tuple[int, int] = STANDARD_RESOLUTION
    sample_shift: tuple[float, float] = (-0.5, 0.5)

    def __post_init__(self):
        if not (self.width > 0 and self.height > 0 and 0 <= self.row_start < self.row_stop <= self.height):
            raise ValueError(f"Expected width, height > 0 and 0 <= row_start < row_stop <= height; got {self}")
        if not (len(self.frame) == 2 and min(self.frame) > 0):
            raise ValueError(f"Expected frame (width, height) > 0; got {self.frame}")

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the grid's image."""
        return self.row_stop - self.row_start, self.width


class PinholeCamera(torch.nn.Module):
    """Unit ray directions through the grid's pixel centres, in the camera frame.

    spec: the camera (field of view, near plane); grid: the pixel grid (default: observation).
    Buffers: `rays` (H, W, 3) unit vectors. Attributes: `image_shape` (H, W), `near` (m) and
    `pixel_angle`, the angle (rad) one grid pixel subtends at the image centre (horizontally).
    """

    def __init__(self, spec: CameraSpec | None = None, *, grid: PixelGrid | None = None):
        super().__init__()
        self.spec = spec or CameraSpec()
        self.grid = grid or PixelGrid()
        g = self.grid
        tan_v = self.spec.tan_half_v
        tan_h = tan_v * g.frame[0] / g.frame[1]  # the world's projection: vertical fov and frame aspect
        shift_u, shift_v = (g.sample_shift[0] / g.frame[0], g.sample_shift[1] / g.frame[1])
        u = (torch.arange(g.width, dtype=torch.float64) + 0.5) / g.width + shift_u
        v = (torch.arange(g.row_start, g.row_stop, dtype=torch.float64) + 0.5) / g.height + shift_v
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        rays = torch.stack([torch.ones_like(uu), -(2 * uu - 1) * tan_h, (1 - 2 * vv) * tan_v], dim=-1)
        self.register_buffer("rays", (rays / rays.norm(dim=-1, keepdim=True)).float())
        self.image_shape = g.shape
        self.near = self.spec.near
        self.pixel_angle = math.atan(2 * tan_h / g.width)

    def extra_repr(self) -> str:
        return f"image_shape={self.image_shape}, spec={self.spec}"
