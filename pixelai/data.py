"""Training data from the simulated NAO: the paper's three sampling methods (section 4.1).

1. uniform: joint angles uniform within the limits, kept when the arm is in view;
2. operator: smooth trajectories through random waypoints where the hand is near the image
   centre (a simulated operator), sampled at the camera rate (15 Hz);
3. gaussian: samples of a Gaussian fitted by maximum likelihood to the operator set (or, with
   gaussian="authors", of the Gaussian the authors fitted to their operator set, facts.md, which
   the benchmark draws its cores from).

Every kept view passes the same coverage filter: the arm covers more than `min_coverage` of
the frame (facts.md: 4 %, the benchmark's filter for cores) and, when `max_coverage` is below 1,
at most `max_coverage`: a set of the views where little of the arm is seen, in which the decoder's
perception is least accurate (see README, decoder). Needs pybullet (renderers).
"""

from __future__ import annotations

import json
import platform
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .atomic_io import atomic_path
from .constants import IMAGE_SHAPE, JOINT_LIMITS, JOINT_NAMES, NAO_GAUSSIAN_COV, NAO_GAUSSIAN_MEAN
from .number_checks import check_number_fields, is_int

METHODS = ("uniform", "operator", "gaussian")
GAUSSIANS = ("fitted", "authors")  # the third set's Gaussian: fitted to this operator set, or the authors' fit
DATASET_FORMAT = 1
MAX_REJECTED = 20000
"""Draws in a row without a kept view after which a sampler gives up with an error (a coverage band
its views almost never fall in): at one render each, well under a minute."""


@dataclass(frozen=True)
class DatasetConfig:
    """How to build a dataset. Fractions are of `samples` (the rest goes to 'gaussian')."""

    samples: int = 3200
    uniform_fraction: float = 0.25
    operator_fraction: float = 0.20
    seed: int = 0
    min_coverage: float = 0.04
    max_coverage: float = 1.0
    noise_std: float = 0.007
    camera_rate_hz: float = 15.0
    operator_speed: float = 0.6  # rad/s, typical joint-space speed of the operator's hand
    centre_box: float = 0.25  # waypoint hand within +-centre_box of the image centre (fraction)
    resolution: tuple[int, int] | None = None  # None: the world's standard resolution
    gaussian: str = "fitted"  # "fitted" (ML fit to the operator set) or "authors" (facts.md, the benchmark's)
    gaussian_scale: float = 1.0  # the Gaussian's standard deviations times this: > 1 reaches further into its tails
    gaussian_box: tuple[tuple[str, float, float], ...] = ()
    """(joint, low, high) rad: the third set's Gaussian truncated to these ranges (its draws outside
    are redrawn), a set of one region of its poses, e.g. (("LElbowYaw", -2.08, -0.6),), the tail
    where the hand turns its fingers to the camera."""

    def __post_init__(self):
        check_number_fields(self)
        if self.samples < 10:
            raise ValueError(f"Expected samples >= 10; got {self.samples}")
        fr = (self.uniform_fraction, self.operator_fraction)
        if not all(0 <= f < 1 for f in fr) or sum(fr) >= 1:
            raise ValueError(f"Expected fractions in [0, 1) with a sum below 1; got {fr}")
        if self.gaussian == "fitted" and self.counts()["operator"] == 0:
            raise ValueError("Expected operator samples to fit the 'fitted' Gaussian to; got none (samples x "
                             f"operator_fraction = {self.samples * self.operator_fraction:g}); use gaussian='authors' "
                             "for a set without operator samples")
        if not 0 <= self.min_coverage < self.max_coverage <= 1:
            raise ValueError("Expected 0 <= min_coverage < max_coverage <= 1; got "
                             f"min_coverage={self.min_coverage}, max_coverage={self.max_coverage}")
        if not (self.noise_std >= 0 and self.camera_rate_hz > 0 and self.operator_speed > 0 and 0 < self.centre_box <= 0.5):
            raise ValueError("Expected noise_std >= 0, camera_rate_hz > 0, operator_speed > 0, centre_box in (0, 0.5]; got "
                             f"{self.noise_std}, {self.camera_rate_hz}, {self.operator_speed}, {self.centre_box}")
        if self.gaussian not in GAUSSIANS:
            raise ValueError(f"Expected gaussian in {GAUSSIANS}; got {self.gaussian!r}")
        if not 0 < self.gaussian_scale <= 10:
            raise ValueError(f"Expected 0 < gaussian_scale <= 10; got {self.gaussian_scale!r}")
        object.__setattr__(self, "gaussian_box", tuple(_check_box(entry) for entry in self.gaussian_box))
        names = [joint for joint, _, _ in self.gaussian_box]
        if len(set(names)) != len(names):
            raise ValueError(f"Expected each joint at most once in gaussian_box; got {names}")

    def counts(self) -> dict[str, int]:
        n_uniform = round(self.samples * self.uniform_fraction)
        n_operator = round(self.samples * self.operator_fraction)
        return {"uniform": n_uniform, "operator": n_operator, "gaussian": self.samples - n_uniform - n_operator}


_LOWER = np.array([JOINT_LIMITS[n][0] for n in JOINT_NAMES])
_UPPER = np.array([JOINT_LIMITS[n][1] for n in JOINT_NAMES])


REJECTION_REASONS = {
    "band": "outside the coverage band",
    "waypoint": "operator waypoints without the hand near the image centre",
    "limits": "Gaussian draws outside the joint limits",
    "box": "Gaussian draws outside --gaussian-box",
}
"""Why a draw gives no kept view; _Rejections counts each."""


class _Rejections:
    """Counts one sampler's draws since its last kept view, per reason (REJECTION_REASONS); raises
    once there are `limit` in a row, naming the reasons and the setting that governs each."""

    def __init__(self, method: str, cfg: DatasetConfig, limit: int):
        self.method, self.cfg, self.limit = method, cfg, limit
        self.counts = dict.fromkeys(REJECTION_REASONS, 0)

    @property
    def count(self) -> int:
        return sum(self.counts.values())

    def kept(self) -> None:
        self.counts = dict.fromkeys(REJECTION_REASONS, 0)

    def rejected(self, reason: str) -> None:
        self.counts[reason] += 1
        if self.count >= self.limit:
            cfg = self.cfg
            share = (f"--{self.method}-fraction" if self.method != "gaussian"
                     else "the rest of --uniform-fraction and --operator-fraction")
            fixes = {"band": "widen the band (--min-coverage / --max-coverage)",
                     "waypoint": f"widen DatasetConfig.centre_box ({cfg.centre_box:g}) or lower --min-coverage, "
                                 "which a waypoint must also pass",
                     "limits": "choose a Gaussian inside the limits (--gaussian)",
                     "box": "widen --gaussian-box or raise --gaussian-scale to reach it more often"}
            seen = [r for r in REJECTION_REASONS if self.counts[r]]
            advice = "; ".join(fixes[r] for r in seen)
            raise RuntimeError(
                f"Expected the {self.method} sampler to find views the arm covers more than {cfg.min_coverage:g} and "
                f"at most {cfg.max_coverage:g} of; got none in {self.limit} draws in a row ("
                + ", ".join(f"{self.counts[r]} {REJECTION_REASONS[r]}" for r in seen)
                + "). " + advice[0].upper() + advice[1:] + f"; or give this method a smaller share ({share})")


def _check_box(entry) -> tuple[str, float, float]:
    """One gaussian_box entry (joint, low, high) with low < high inside the joint's limits."""
    try:
        joint, low, high = entry
        low, high = float(low), float(high)
    except (TypeError, ValueError):
        raise ValueError(f"Expected gaussian_box entries (joint, low, high) in rad; got {entry!r}") from None
    if joint not in JOINT_LIMITS:
        raise ValueError(f"Expected a gaussian_box joint among {JOINT_NAMES}; got {joint!r}")
    lo_limit, hi_limit = JOINT_LIMITS[joint]
    if not lo_limit <= low < high <= hi_limit:
        raise ValueError(f"Expected {joint}'s gaussian_box low < high within its limits [{lo_limit}, {hi_limit}] rad; "
                         f"got [{low}, {high}]")
    return joint, low, high


def _keep(world, q, cfg) -> np.ndarray | None:
    obs = world.reset(q)
    return obs[0] if cfg.min_coverage < world.arm_coverage() <= cfg.max_coverage else None


def _empty():
    """No samples: angles (0, n) and observations (0, H, W), for concatenation."""
    return np.zeros((0, len(JOINT_NAMES))), np.zeros((0, *IMAGE_SHAPE), np.float32)


def _collect(world, n, draw, cfg, rejections, progress=None):
    """n (angles, observation) pairs from draw() -> q, kept by the coverage filter."""
    if n == 0:
        return _empty()
    angles, images = [], []
    while len(angles) < n:
        q = draw()
        obs = _keep(world, q, cfg)
        if obs is None:
            rejections.rejected("band")
            continue
        rejections.kept()
        angles.append(q)
        images.append(obs)
        progress and progress.update()
    return np.array(angles), np.array(images)


def sample_uniform(world, n, rng, cfg, progress=None, *, max_rejected=MAX_REJECTED):
    rejections = _Rejections("uniform", cfg, max_rejected)
    return _collect(world, n, lambda: rng.uniform(_LOWER, _UPPER), cfg, rejections, progress)


def _centred_waypoint(world, rng, cfg, mean, cov, rejections):
    while True:
        q = np.clip(rng.multivariate_normal(mean, cov), _LOWER, _UPPER)
        world.reset(q)
        u, v = world.hand_pixel()
        if abs(u - 0.5) <= cfg.centre_box and abs(v - 0.5) <= cfg.centre_box and world.arm_coverage() > cfg.min_coverage:
            return q
        rejections.rejected("waypoint")


def sample_operator(world, n, rng, cfg, progress=None, *, max_rejected=MAX_REJECTED):
    """Minimum-jerk moves between hand-centred waypoints, sampled at the camera rate."""
    # The operator's waypoints come from a broad prior around the working area of the arm.
    mean, cov = np.array(NAO_GAUSSIAN_MEAN), 2.0 * np.array(NAO_GAUSSIAN_COV)
    if n == 0:
        return _empty()
    rejections = _Rejections("operator", cfg, max_rejected)
    angles, images = [], []
    q = _centred_waypoint(world, rng, cfg, mean, cov, rejections)
    while len(angles) < n:
        target = _centred_waypoint(world, rng, cfg, mean, cov, rejections)
        duration = max(np.abs(target - q).max() / cfg.operator_speed, 2.0 / cfg.camera_rate_hz)
        for t in np.arange(1, int(np.ceil(duration * cfg.camera_rate_hz)) + 1) / cfg.camera_rate_hz:
            s = min(t / duration, 1.0)
            qt = q + (target - q) * (10 * s**3 - 15 * s**4 + 6 * s**5)
            obs = _keep(world, qt, cfg)
            if obs is None:
                rejections.rejected("band")
            elif len(angles) < n:
                rejections.kept()
                angles.append(qt)
                images.append(obs)
                progress and progress.update()
        q = target
    return np.array(angles), np.array(images)


def fit_gaussian(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-likelihood mean (n,) and covariance (n, n) of angles (N, n)."""
    mean = angles.mean(axis=0)
    centred = angles - mean
    return mean, centred.T @ centred / len(angles)


def sample_gaussian(world, n, rng, cfg, mean, cov, progress=None, *, max_rejected=MAX_REJECTED):
    rejections = _Rejections("gaussian", cfg, max_rejected)
    box = [(JOINT_NAMES.index(joint), low, high) for joint, low, high in cfg.gaussian_box]

    def draw():
        while True:  # samples outside the joint limits or the box are redrawn
            q = rng.multivariate_normal(mean, cov)
            if not (np.all(q >= _LOWER) and np.all(q <= _UPPER)):
                rejections.rejected("limits")
            elif not all(low <= q[j] <= high for j, low, high in box):
                rejections.rejected("box")
            else:
                return q

    return _collect(world, n, draw, cfg, rejections, progress)


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


CODE_PATHS = ("pixelai", "renderers", "urdf", "experiments", "pyproject.toml")
"""What makes a result, for uncommitted_changes (documentation edits do not count)."""


def uncommitted_changes() -> bool | None:
    """Whether the checkout's code (CODE_PATHS: changed tracked files or new ones git does not
    ignore) differs from its commit (None: not a git checkout), so that a result made with
    uncommitted code says so beside its commit."""
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=normal", "--",
                              *(f":(top){path}" for path in CODE_PATHS)], capture_output=True,
                             text=True, timeout=5, cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    return bool(out.stdout.strip()) if out.returncode == 0 else None


def make_dataset(cfg: DatasetConfig = DatasetConfig(), *, show_progress: bool = True,
                 max_rejected: int = MAX_REJECTED) -> dict:
    """Render the dataset; returns a dict of arrays (angles (N, 4) rad, images (N, 56, 80) uint8,
    method (N,) index into METHODS) and the provenance. A sampler that draws `max_rejected` views in
    a row outside the coverage band raises RuntimeError."""
    if not is_int(max_rejected) or max_rejected < 1:
        raise ValueError(f"Expected max_rejected an int >= 1; got {max_rejected!r}")
    from renderers.nao_world import NaoWorld

    counts = cfg.counts()
    rng = np.random.default_rng(cfg.seed)
    bar = tqdm(total=cfg.samples, desc="rendering dataset", disable=not show_progress)
    with NaoWorld(resolution=cfg.resolution, noise_std=cfg.noise_std, seed=cfg.seed) as world:
        qu, iu = sample_uniform(world, counts["uniform"], rng, cfg, bar, max_rejected=max_rejected)
        qo, io = sample_operator(world, counts["operator"], rng, cfg, bar, max_rejected=max_rejected)
        fitted = fit_gaussian(qo) if len(qo) else None
        mean, cov = (np.array(NAO_GAUSSIAN_MEAN), np.array(NAO_GAUSSIAN_COV)) if cfg.gaussian == "authors" else fitted
        qg, ig = sample_gaussian(world, counts["gaussian"], rng, cfg, mean, cfg.gaussian_scale ** 2 * cov, bar,
                                 max_rejected=max_rejected)
        resolution = world.resolution
    bar.close()
    angles = np.concatenate([qu, qo, qg]).astype(np.float32)
    images = np.round(np.concatenate([iu, io, ig]) * 255.0).astype(np.uint8)
    method = np.concatenate([np.full(len(a), i, np.int8) for i, a in enumerate((qu, qo, qg))])
    provenance = {
        "format": DATASET_FORMAT, "config": {**asdict(cfg), "resolution": list(resolution)},
        "counts": counts, "joint_names": list(JOINT_NAMES), "methods": list(METHODS),
        "operator_gaussian": None if fitted is None else {"mean": fitted[0].tolist(), "cov": fitted[1].tolist()},
        "commit": git_commit(), "machine": platform.platform(),
    }
    return {"angles": angles, "images": images, "method": method, "provenance": provenance}


def save_dataset(data: dict, path) -> Path:
    """One compressed .npz (angles, images, method, provenance JSON), written atomically."""
    path = Path(path)
    with atomic_path(path, suffix=".tmp.npz") as tmp:
        np.savez_compressed(tmp, angles=data["angles"], images=data["images"], method=data["method"],
                            provenance=np.array(json.dumps(data["provenance"])))
    return path


def load_dataset(path) -> dict:
    """Inverse of save_dataset; images come back as float32 (N, 1, 56, 80) in [0, 1]."""
    with np.load(path, allow_pickle=False) as f:
        missing = {"angles", "images", "method", "provenance"} - set(f.files)
        if missing:
            raise ValueError(f"Expected a PixelAI dataset with angles, images, method, provenance in {path}; "
                             f"got {sorted(f.files)}")
        return {"angles": f["angles"].astype(np.float32),
                "images": (f["images"].astype(np.float32) / 255.0)[:, None],
                "method": f["method"], "provenance": json.loads(str(f["provenance"]))}


def load_datasets(paths) -> dict:
    """Several datasets as one, in the order given (angles, images and method concatenated;
    provenance a list). They must come from the same camera resolution (`make-dataset
    --resolution`), or their images would not be the same observation."""
    parts = [load_dataset(p) for p in paths]
    if not parts:
        raise ValueError("Expected at least one dataset path; got none")
    resolutions = [p["provenance"].get("config", {}).get("resolution") for p in parts]
    if any(r != resolutions[0] for r in resolutions):
        raise ValueError(f"Expected datasets rendered at one resolution; got {dict(zip(map(str, paths), resolutions))}")
    return {"angles": np.concatenate([p["angles"] for p in parts]),
            "images": np.concatenate([p["images"] for p in parts]),
            "method": np.concatenate([p["method"] for p in parts]),
            "provenance": [p["provenance"] for p in parts]}
