"""The released code's two preprocessing pipelines."""

import numpy as np
import pytest

from pixelai import IMAGE_SHAPE, preprocess


def test_sim_pipeline_shape_range_and_values():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    out = preprocess(img)
    assert out.shape == IMAGE_SHAPE and out.dtype == np.float32
    assert 0.0 <= out.min() and out.max() <= 1.0
    flat = np.full((240, 320, 3), 155, np.uint8)
    assert np.allclose(preprocess(flat), 155 / 255)


def test_crop_drops_two_rows_each_side():
    import cv2

    img = np.zeros((60, 80), np.uint8)
    img[:2], img[-2:] = 255, 255
    assert preprocess(img).max() == 0.0
    gray = np.arange(60 * 80, dtype=np.uint32).reshape(60, 80) % 256
    expected = cv2.resize(gray.astype(np.uint8), (80, 60))[2:58] / 255.0
    assert np.allclose(preprocess(gray.astype(np.uint8)), expected)


def test_grayscale_rgba_and_float_inputs_agree():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, size=(120, 160, 3), dtype=np.uint8)
    rgba = np.concatenate([rgb, np.full((120, 160, 1), 255, np.uint8)], axis=2)
    assert np.array_equal(preprocess(rgb), preprocess(rgba))
    assert np.allclose(preprocess(rgb), preprocess(rgb / 255.0))
    gray = rgb[:, :, 0]
    assert preprocess(gray).shape == IMAGE_SHAPE


@pytest.mark.parametrize("bad, match", [
    (np.zeros((0, 10, 3), np.uint8), "non-empty"),
    (np.zeros((10,), np.uint8), "shape"),
    (np.zeros((4, 10, 10, 3), np.uint8), "shape"),
    (np.full((10, 10, 3), 1.5), r"\[0, 1\]"),
    (np.full((10, 10, 3), np.nan), "finite"),
    (np.zeros((10, 10, 3), np.int64), "dtype"),
    (np.zeros((56, 80), np.float32), "already preprocessed"),
    (np.zeros((1, 56, 80), np.float32), "already preprocessed"),
])
def test_bad_inputs_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        preprocess(bad)


def test_unknown_source_and_gray_real():
    with pytest.raises(ValueError, match="source"):
        preprocess(np.zeros((10, 10, 3), np.uint8), source="gazebo")
    with pytest.raises(ValueError, match="colour"):
        preprocess(np.zeros((10, 10), np.uint8), source="real")


def test_real_pipeline_replaces_green_backdrop():
    green = np.zeros((240, 320, 3), np.uint8)
    green[:] = (40, 180, 60)  # RGB green inside the HSV range
    out = preprocess(green, source="real")
    import cv2

    expected = cv2.cvtColor(np.array([[[49, 51, 53]]], np.uint8), cv2.COLOR_BGR2GRAY)[0, 0] / 255.0
    assert np.allclose(out, expected, atol=1 / 255)


def test_real_cores(shared_dir):
    import cv2

    for path in sorted((shared_dir / "reference" / "real_cores").glob("core*.png")):
        rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        out = preprocess(rgb, source="real")
        assert out.shape == IMAGE_SHAPE
        backdrop = cv2.cvtColor(np.array([[[49, 51, 53]]], np.uint8), cv2.COLOR_BGR2GRAY)[0, 0] / 255.0
        # Most of the frame is backdrop and turns into the released code's dark grey.
        share = np.mean(np.abs(out - backdrop) < 2 / 255)
        assert share > 0.3, f"{path.name}: only {share:.0%} of the frame became the dark backdrop"
        sim = preprocess(rgb, source="sim")
        assert np.abs(sim - out).mean() > 0.05
