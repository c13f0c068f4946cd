"""The simulated NAO: views, velocity commands, noise, several clients."""

import numpy as np
import pytest

pytest.importorskip("pybullet")

from pixelai.constants import IMAGE_SHAPE  # noqa: E402
from renderers.nao_world import BACKGROUND_GREY, STANDARD_RESOLUTION, NaoWorld  # noqa: E402


def test_observation_shapes_and_appearance(world, in_view_poses):
    obs = world.reset(in_view_poses[0])
    assert obs.shape == (1, *IMAGE_SHAPE) and obs.dtype == np.float32
    assert 0.0 <= obs.min() and obs.max() <= 1.0
    img, mask = world.camera_image(), world.segmentation()
    w, h = STANDARD_RESOLUTION
    assert img.shape == (h, w, 3) and img.dtype == np.uint8 and mask.shape == (h, w) and mask.dtype == bool
    assert 0.04 < mask.mean() < 0.9
    assert np.all(img[~mask] == BACKGROUND_GREY)
    arm = img[mask].mean()
    assert 15 <= arm <= 70, f"the arm should be dark grey, got mean {arm}"


def test_native_resolution():
    with NaoWorld(resolution=(640, 480)) as w:
        assert w.camera_image().shape == (480, 640, 3)
        assert w.observation().shape == (1, *IMAGE_SHAPE)


def test_step_moves_by_velocity_times_dt(world, in_view_poses):
    q0 = in_view_poses[0]
    world.reset(q0)
    v = np.array([0.1, -0.2, 0.3, 0.05])
    world.step(v, 0.1)
    assert np.allclose(world.joint_angles, q0 + v * 0.1)


def test_step_respects_limits_and_max_step(in_view_poses):
    with NaoWorld(max_step=0.01) as w:
        q0 = in_view_poses[0]
        w.reset(q0)
        w.step([1.0, -1.0, 0.05, 0.0], 0.1)
        assert np.allclose(w.joint_angles, q0 + np.array([0.01, -0.01, 0.005, 0.0]))
        for _ in range(200):
            w.step([0.0, 0.0, 0.0, 10.0], 0.1)
        assert w.joint_angles[3] == pytest.approx(w.upper[3])
        assert np.all(w.joint_angles <= w.upper) and np.all(w.joint_angles >= w.lower)


def test_same_seed_same_noisy_images(in_view_poses):
    with NaoWorld(noise_std=0.007, seed=3) as a, NaoWorld(noise_std=0.007, seed=3) as b, \
            NaoWorld(noise_std=0.007, seed=4) as c:
        for q in in_view_poses[:2]:
            oa, ob, oc = a.reset(q), b.reset(q), c.reset(q)
            assert np.array_equal(oa, ob)
            assert not np.array_equal(oa, oc)
        with NaoWorld() as clean:
            clean.reset(in_view_poses[1])
            diff = a.camera_image().astype(float) - clean.camera_image()
        assert 1.2 < diff[~a.segmentation()].std() < 2.4  # std 0.007 * 255 = 1.8 grey levels
        # reset(seed=...) restarts the noise: the frames then do not depend on the world's past.
        first = a.reset(in_view_poses[0], seed=9)
        c.reset(in_view_poses[1])
        assert np.array_equal(c.reset(in_view_poses[0], seed=9), first)
        assert np.array_equal(a.reset(in_view_poses[1]), c.reset(in_view_poses[1]))


def test_a_frame_can_draw_its_noise_from_a_given_stream(in_view_poses):
    """reset(q, rng=g): the frame's noise comes from g and the world's own stream is left as it was."""
    with NaoWorld(noise_std=0.007, seed=5) as a, NaoWorld(noise_std=0.007, seed=5) as b, \
            NaoWorld(noise_std=0.007, seed=6) as c:
        lent = a.reset(in_view_poses[0], rng=np.random.default_rng(21))
        assert np.array_equal(lent, c.reset(in_view_poses[0], rng=np.random.default_rng(21)))
        assert np.array_equal(a.reset(in_view_poses[1]), b.reset(in_view_poses[1]))  # a's stream untouched
        assert not np.array_equal(lent, a.reset(in_view_poses[0]))
        with pytest.raises(ValueError, match="seed or rng"):
            a.reset(in_view_poses[0], seed=1, rng=np.random.default_rng(1))


def test_noise_is_the_seeded_gaussian_on_the_clean_frame(in_view_poses):
    """The noise model, pinned to its formula: round(clip(clean / 255 + N(0, std), 0, 1) * 255),
    one draw per pixel shared by the channels, from numpy's default_rng(seed)."""
    with NaoWorld(noise_std=0.007) as noisy, NaoWorld() as clean:
        noisy.reset(in_view_poses[0], seed=11)
        clean.reset(in_view_poses[0])
        w, h = STANDARD_RESOLUTION
        noise = np.random.default_rng(11).normal(0.0, 0.007, size=(h, w, 1))
        expected = np.round(np.clip(clean.camera_image() / 255.0 + noise, 0.0, 1.0) * 255.0).astype(np.uint8)
        assert np.array_equal(noisy.camera_image(), expected)
        assert np.array_equal(noisy.segmentation(), clean.segmentation())


def test_bad_inputs(world):
    with pytest.raises(ValueError, match="Expected q of shape"):
        world.reset([0.0, 0.0])
    with pytest.raises(ValueError, match="within the joint limits"):
        world.reset([0.0, 0.0, 0.0, 0.5])
    with pytest.raises(ValueError, match="finite"):
        world.step([np.nan, 0, 0, 0], 0.1)
    with pytest.raises(ValueError, match="dt > 0"):
        world.step([0, 0, 0, 0], 0.0)
    for bad in (True, "0.1"):
        with pytest.raises(ValueError, match="dt > 0"):
            world.step([0, 0, 0, 0], bad)
    with pytest.raises(ValueError, match="resolution"):
        NaoWorld(resolution=(100, 100))
    for bad in ("640x480", 640, (640.0, 480.0), (640, 480, 3)):
        with pytest.raises(ValueError, match=r"Expected resolution as \(width, height\)"):
            NaoWorld(resolution=bad)
    for bad in ("0.1", -0.1, float("nan"), True):
        with pytest.raises(ValueError, match="noise_std"):
            NaoWorld(noise_std=bad)
    with pytest.raises(ValueError, match="max_step"):
        NaoWorld(max_step="0.1")


def test_close_frees_the_client():
    import pybullet as p

    w = NaoWorld()
    client = w._client
    w.close()
    assert not p.isConnected(client)
    w.close()  # idempotent
    for use in (lambda: w.reset(np.zeros(4)), lambda: w.step(np.zeros(4), 0.1), w.observation, w.hand_pixel):
        with pytest.raises(RuntimeError, match="closed"):
            use()
