"""The simulated NAO: the project's URDF in PyBullet (DIRECT), seen through CameraBottom."""

from __future__ import annotations

import numpy as np

from pixelai.constants import HEAD_POSE, JOINT_LIMITS, JOINT_NAMES
from pixelai.number_checks import is_int, nonnegative, positive
from pixelai.preprocessing import preprocess

from .assets import urdf_path
from .camera import CAMERA_LINK, CameraSpec

STANDARD_RESOLUTION = (160, 120)
"""(width, height) of the project's internal renders: the dataset of the shipped decoder and the
benchmark both use it. Chosen by `benchmarks/render_resolution.py`: its 80x60 observation differs
from the 640x480 one by a fraction of a grey level on average, at about 1/13 of the cost."""

SUPPORTED_RESOLUTIONS = ((640, 480), (320, 240), (160, 120), (80, 60))
BACKGROUND_GREY = 155
ARM_LINKS = ("LShoulder", "LBicep", "LElbow", "LForeArm", "l_wrist", "l_gripper")
# A light from above and behind the camera gives the Gazebo look: a dark arm with soft shading.
LIGHT_DIRECTION = (-0.3, 0.4, 1.0)

_LOWER = np.array([JOINT_LIMITS[n][0] for n in JOINT_NAMES])
_UPPER = np.array([JOINT_LIMITS[n][1] for n in JOINT_NAMES])


def _vector(value, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (len(JOINT_NAMES),):
        raise ValueError(f"Expected {name} of shape ({len(JOINT_NAMES)},) for {JOINT_NAMES}; got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"Expected finite {name}; got {v}")
    return v


def apply_velocity(q, velocity, dt: float, max_step=None) -> np.ndarray:
    """The joint angles after a velocity command: q + velocity * dt, each change limited to
    +-max_step (rad) when given, clamped to the joint limits. Works on (4,) or (B, 4) arrays."""
    dq = np.asarray(velocity, dtype=np.float64) * dt
    if max_step is not None:
        dq = np.clip(dq, -max_step, max_step)
    return np.clip(np.asarray(q, dtype=np.float64) + dq, _LOWER, _UPPER)


def _resolution(resolution) -> tuple[int, int]:
    """(width, height) from a pair of integers, refused unless one of SUPPORTED_RESOLUTIONS."""
    pair = tuple(resolution) if isinstance(resolution, (tuple, list, np.ndarray)) else None
    if pair is None or len(pair) != 2 or not all(is_int(x) for x in pair):
        raise ValueError(f"Expected resolution as (width, height), one of {SUPPORTED_RESOLUTIONS}; "
                         f"got {resolution!r}")
    pair = (int(pair[0]), int(pair[1]))
    if pair not in SUPPORTED_RESOLUTIONS:
        raise ValueError(f"Expected resolution in {SUPPORTED_RESOLUTIONS}; got {pair}")
    return pair


class NaoWorld:
    """A PyBullet world of NAO's torso, head and left arm; the arm is moved kinematically.

    resolution: (width, height) of the raw frame, one of SUPPORTED_RESOLUTIONS
        (None: STANDARD_RESOLUTION).
    noise_std: std of the Gaussian pixel noise on the [0, 1] scale (the paper: 0.007).
    seed: seed of the noise generator; two worlds with the same seed give the same frames.
    max_step: optional per-step limit on |q_new - q| (rad) for `step`.

    `reset(q)` and `step(velocity, dt)` return the observation, a (1, 56, 80) float32 array in
    [0, 1]. One PyBullet client per world; `close()` frees it.
    """

    joint_names = JOINT_NAMES
    lower = _LOWER
    upper = _UPPER

    def __init__(self, *, resolution=None, noise_std: float = 0.0, seed=None, max_step=None,
                 camera: CameraSpec | None = None):
        import pybullet as p

        resolution = STANDARD_RESOLUTION if resolution is None else _resolution(resolution)
        noise_std = nonnegative(noise_std, "noise_std", "the [0, 1] scale")
        if max_step is not None:
            max_step = positive(max_step, "max_step", "rad, or None")
        self.resolution = resolution
        self.noise_std = noise_std
        self.seed = seed
        self.max_step = max_step
        self.camera = camera or CameraSpec()
        self._rng = np.random.default_rng(seed)
        self._p = p
        self._client = p.connect(p.DIRECT)
        self._robot = p.loadURDF(str(urdf_path()), useFixedBase=True, physicsClientId=self._client)
        self._joint_index, self._link_index = {}, {}
        for i in range(p.getNumJoints(self._robot, physicsClientId=self._client)):
            info = p.getJointInfo(self._robot, i, physicsClientId=self._client)
            self._joint_index[info[1].decode()] = i
            self._link_index[info[12].decode()] = i
        for name, angle in HEAD_POSE.items():
            p.resetJointState(self._robot, self._joint_index[name], angle, physicsClientId=self._client)
        self._arm_ids = np.array([self._link_index[n] for n in ARM_LINKS])
        w, h = resolution
        self._projection = p.computeProjectionMatrixFOV(
            fov=self.camera.fov_v_deg, aspect=w / h, nearVal=self.camera.near, farVal=self.camera.far)
        self._view = self._view_matrix()  # the head never moves
        self._q = np.zeros(len(JOINT_NAMES))
        self._frame = None
        self.reset(np.clip(np.array((0.54229, -0.003462, 0.13411, -0.70217)), _LOWER, _UPPER))

    # -- state ---------------------------------------------------------------------------------
    @property
    def joint_angles(self) -> np.ndarray:
        """Current angles of JOINT_NAMES (rad), shape (4,)."""
        return self._q.copy()

    def _set(self, q: np.ndarray) -> None:
        for name, angle in zip(JOINT_NAMES, q):
            self._p.resetJointState(self._robot, self._joint_index[name], float(angle),
                                    physicsClientId=self._client)
        self._q = q.copy()
        self._frame = None

    def reset(self, q, *, seed=None, rng: np.random.Generator | None = None) -> np.ndarray:
        """Put the arm at q ((4,) rad in JOINT_NAMES order, within the joint limits) and return the
        observation, (1, 56, 80) float32 in [0, 1].

        seed: if given, the pixel-noise generator restarts from it (as Gymnasium's
        ``reset(seed=...)``), so what follows does not depend on what the world rendered before.
        rng: draw this frame's pixel noise from this generator instead of the world's own (a
        runner of many trials in one world gives each trial its own stream, so a trial's frames
        do not depend on the others).
        """
        self._check_open()
        q = _vector(q, "q")
        bad = (q < _LOWER - 1e-9) | (q > _UPPER + 1e-9)
        if bad.any():
            names = [JOINT_NAMES[i] for i in np.flatnonzero(bad)]
            raise ValueError(f"Expected q within the joint limits {JOINT_LIMITS}; got {q} ({names} outside)")
        if seed is not None and rng is not None:
            raise ValueError(f"Expected seed or rng, not both; got seed={seed!r} and rng={rng!r}")
        if seed is not None:
            self.seed, self._rng = seed, np.random.default_rng(seed)
        self._set(np.clip(q, _LOWER, _UPPER))
        if rng is not None:
            self._render(rng)
        return self.observation()

    def step(self, velocity, dt: float) -> np.ndarray:
        """Execute a joint-velocity command ((4,) rad/s) for dt seconds and return the observation,
        (1, 56, 80) float32 in [0, 1].

        The new angles are q + velocity * dt, each change limited to +-max_step when set, then
        clamped to the joint limits.
        """
        self._check_open()
        velocity = _vector(velocity, "velocity")
        dt = positive(dt, "dt", "s")
        self._set(apply_velocity(self._q, velocity, dt, self.max_step))
        return self.observation()

    # -- rendering -----------------------------------------------------------------------------
    def _view_matrix(self):
        p = self._p
        pos, orn = p.getLinkState(self._robot, self._link_index[CAMERA_LINK], computeForwardKinematics=True,
                                  physicsClientId=self._client)[4:6]
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        eye = np.array(pos)
        return p.computeViewMatrix(eye.tolist(), (eye + rot[:, 0]).tolist(), rot[:, 2].tolist())

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation matrix (3, 3) of the CameraBottom frame."""
        self._check_open()
        pos, orn = self._p.getLinkState(self._robot, self._link_index[CAMERA_LINK], computeForwardKinematics=True,
                                        physicsClientId=self._client)[4:6]
        return np.array(pos), np.array(self._p.getMatrixFromQuaternion(orn)).reshape(3, 3)

    def hand_pixel(self) -> np.ndarray:
        """Where the hand (l_gripper frame) projects in the frame, as (x, y) in [0, 1] from the
        top-left corner; values outside [0, 1] (or NaN behind the camera) are out of view."""
        self._check_open()
        pos = np.array(self._p.getLinkState(self._robot, self._link_index["l_gripper"], computeForwardKinematics=True,
                                            physicsClientId=self._client)[4])
        eye, rot = self.camera_pose()
        x, y, z = rot.T @ (pos - eye)
        if x <= 0:
            return np.array([np.nan, np.nan])
        u = 0.5 - 0.5 * (y / x) / self.camera.tan_half_h
        v = 0.5 - 0.5 * (z / x) / self.camera.tan_half_v
        return np.array([u, v])

    def _render(self, rng: np.random.Generator | None = None):
        self._check_open()
        if self._frame is None:
            p = self._p
            w, h = self.resolution
            _, _, rgba, _, seg = p.getCameraImage(
                w, h, self._view, self._projection, renderer=p.ER_TINY_RENDERER, shadow=0,
                lightDirection=LIGHT_DIRECTION, lightAmbientCoeff=0.6, lightDiffuseCoeff=0.5,
                lightSpecularCoeff=0.05, flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
                physicsClientId=self._client)
            seg = np.asarray(seg).reshape(h, w)
            rgb = np.where((seg < 0)[:, :, None], np.uint8(BACKGROUND_GREY),
                           np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3])
            if self.noise_std > 0:  # in place, the same operations as rgb / 255 + noise, clip, x 255, round
                noisy = rgb.astype(np.float64)
                noisy /= 255.0
                noisy += (self._rng if rng is None else rng).normal(0.0, self.noise_std, size=(h, w, 1))
                np.clip(noisy, 0.0, 1.0, out=noisy)
                noisy *= 255.0
                rgb = np.round(noisy, out=noisy).astype(np.uint8)
            self._frame = (rgb, seg)
        return self._frame

    def _arm_mask(self) -> np.ndarray:
        """Pixels of the current frame that show the arm, from the frame's segmentation (H, W) bool."""
        seg = self._render()[1]
        return (seg >= 0) & ((seg & ((1 << 24) - 1)) == self._robot) & np.isin((seg >> 24) - 1, self._arm_ids)

    def camera_image(self) -> np.ndarray:
        """The current raw frame, uint8 RGB (H, W, 3) at the world's resolution."""
        return self._render()[0].copy()

    def segmentation(self) -> np.ndarray:
        """Pixels of the current frame that show the arm, bool (H, W)."""
        return self._arm_mask()

    def observation(self) -> np.ndarray:
        """The preprocessed current frame, float32 (1, 56, 80) in [0, 1]."""
        return preprocess(self._render()[0], source="sim")[None]

    def arm_coverage(self) -> float:
        """Fraction of the frame covered by the arm."""
        return float(self._arm_mask().mean())

    # -- lifetime ------------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect this world's PyBullet client (idempotent)."""
        if getattr(self, "_client", None) is not None:
            try:
                self._p.disconnect(physicsClientId=self._client)
            finally:
                self._client = None

    def _check_open(self) -> None:
        if getattr(self, "_client", None) is None:
            raise RuntimeError("Expected an open NaoWorld; got one that was closed (make a new NaoWorld)")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
