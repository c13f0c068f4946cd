"""Camera image -> observation, exactly as the released PixelAI code did it (facts.md).

Simulation: colour -> grayscale -> resize to 80x60 (OpenCV's default bilinear) -> [0, 1]
-> drop 2 rows at the top and 2 at the bottom -> (56, 80).
Real robot, first: median blur (kernel 11), then the green backdrop (HSV [56,100,100] ..
[88,255,255]) is replaced by BGR (49, 51, 53), then the simulation steps.
"""

from __future__ import annotations

import numpy as np

from .constants import IMAGE_SHAPE

RESIZED_WH = (80, 60)
CROP_ROWS = 2
REAL_MEDIAN_KERNEL = 11
REAL_GREEN_HSV_LOW = (56, 100, 100)
REAL_GREEN_HSV_HIGH = (88, 255, 255)
REAL_BACKDROP_BGR = (49, 51, 53)
SOURCES = ("sim", "real")


def _as_uint8(image: np.ndarray) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    if np.issubdtype(image.dtype, np.floating):
        if not np.all(np.isfinite(image)):
            raise ValueError("Expected a finite image; got NaN or inf values")
        lo, hi = float(image.min()), float(image.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"Expected a float image in [0, 1]; got values in [{lo:.4g}, {hi:.4g}]")
        return np.round(image * 255.0).astype(np.uint8)
    raise ValueError(f"Expected a uint8 image, or a float image in [0, 1]; got dtype {image.dtype}")


def _check(image) -> np.ndarray:
    image = np.asarray(image)
    if image.size == 0:
        raise ValueError(f"Expected a non-empty image; got shape {image.shape}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.shape[:2] == IMAGE_SHAPE or (image.ndim == 3 and image.shape[1:] == IMAGE_SHAPE):
        raise ValueError(f"Expected a camera frame (H, W[, 3|4]) to preprocess; got shape {image.shape}, the "
                         "shape of an observation (already preprocessed: pass it to the engine as it is)")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4))):
        raise ValueError(
            f"Expected an image of shape (H, W) grayscale or (H, W, 3|4) RGB[A]; got shape {image.shape}"
        )
    return np.ascontiguousarray(_as_uint8(image))


def preprocess(image, source: str = "sim") -> np.ndarray:
    """Turn a camera image into the (56, 80) float32 observation in [0, 1].

    image: (H, W, 3) RGB or (H, W, 4) RGBA or (H, W) grayscale, uint8, or float in [0, 1].
    source: "sim" (the simulation pipeline) or "real" (the real-robot pipeline, colour only).
    """
    import cv2

    if source not in SOURCES:
        raise ValueError(f"Expected source in {SOURCES}; got {source!r}")
    img = _check(image)
    if img.ndim == 3 and img.shape[2] == 4:
        img = np.ascontiguousarray(img[:, :, :3])
    if source == "real":
        if img.ndim != 3:
            raise ValueError(
                "Expected a colour (H, W, 3) image for source='real' (the backdrop is found by its "
                f"colour); got shape {img.shape}"
            )
        # The released code worked on OpenCV's BGR frames; do the same steps in that space.
        bgr = cv2.medianBlur(cv2.cvtColor(img, cv2.COLOR_RGB2BGR), REAL_MEDIAN_KERNEL)
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        mask = cv2.inRange(hsv, np.array(REAL_GREEN_HSV_LOW, np.uint8), np.array(REAL_GREEN_HSV_HIGH, np.uint8))
        bgr[mask > 0] = REAL_BACKDROP_BGR
        gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    else:
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    small = cv2.resize(gray, RESIZED_WH)
    out = (small.astype(np.float32) / 255.0)[CROP_ROWS:RESIZED_WH[1] - CROP_ROWS]
    assert out.shape == IMAGE_SHAPE
    return out
