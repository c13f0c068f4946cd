"""The paper's benchmark trials: cores from the authors' Gaussian and 10 tests per core and level.

Level 1: one random joint perturbed by +-U[5, 10] deg; level 2: all four joints, each
+-U[5, 10] deg; the sign flips where the perturbed angle would cross a limit. Level 3: the
start is another core. Cores are kept only if the arm covers > 4 % of the image in the world,
and, as in the authors' released experiments, a level-1 or level-2 test whose start shows the
arm on < 2.5 % of the image is drawn again (the released code restarted such a trial when its
first predicted image showed so little of the arm; here the world's view at the start decides, so
that every model gets the same trials). A trial set is generated once per seed and saved, so every
model sees the same trials.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..atomic_io import atomic_path
from ..constants import JOINT_LIMITS, JOINT_NAMES, NAO_GAUSSIAN_COV, NAO_GAUSSIAN_MEAN
from ..number_checks import check_number_fields

LEVELS = (1, 2, 3)
_LOWER = np.array([JOINT_LIMITS[n][0] for n in JOINT_NAMES])
_UPPER = np.array([JOINT_LIMITS[n][1] for n in JOINT_NAMES])
ADDED_TRIAL_SETTINGS = {"min_start_coverage": 0.0}
"""TrialConfig fields added after trial sets were first saved, with the value those sets had."""


@dataclass(frozen=True)
class TrialConfig:
    """How many trials, from which seed; perturbations in degrees."""

    n_cores: int = 50
    tests_per_core: int = 10
    seed: int = 0
    min_coverage: float = 0.04
    min_start_coverage: float = 0.025
    perturbation_deg: tuple[float, float] = (5.0, 10.0)
    noise_std: float = 0.007

    def __post_init__(self):
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"Expected seed an int >= 0; got {self.seed!r}")
        if not (isinstance(self.noise_std, (int, float)) and 0 <= self.noise_std < 1):
            raise ValueError(f"Expected noise_std in [0, 1) (the pixel noise's std, images in [0, 1]); "
                             f"got {self.noise_std!r}")
        check_number_fields(self)
        if self.n_cores < 2 or self.tests_per_core < 1:
            raise ValueError(f"Expected n_cores >= 2 and tests_per_core >= 1; got {self.n_cores}, {self.tests_per_core}")
        lo, hi = self.perturbation_deg
        if not 0 < lo <= hi:
            raise ValueError(f"Expected 0 < perturbation_deg[0] <= perturbation_deg[1]; got {self.perturbation_deg}")
        if not 0 <= self.min_start_coverage <= self.min_coverage:
            raise ValueError(f"Expected 0 <= min_start_coverage <= min_coverage ({self.min_coverage}); "
                             f"got {self.min_start_coverage}")


@dataclass
class TrialSet:
    """cores (C, 4) rad; starts[level] (C, T, 4) rad; core_images (C, 1, 56, 80) float32 —
    the observation of each core in the world (pixel noise from the trial seed)."""

    config: TrialConfig
    cores: np.ndarray
    starts: dict[int, np.ndarray]
    core_images: np.ndarray
    start_core: np.ndarray  # (C, T) index of the core a level-3 start comes from

    def trials(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        """Flattened (target core index (N,), start angles (N, 4)) of one level, N = C * T."""
        if level not in LEVELS:
            raise ValueError(f"Expected level in {LEVELS}; got {level!r}")
        c, t = self.starts[level].shape[:2]
        return np.repeat(np.arange(c), t), self.starts[level].reshape(c * t, -1)

    def save(self, path) -> Path:
        """Write the trial set (cores, starts, core images and config) to an .npz, atomically."""
        path = Path(path)
        with atomic_path(path, suffix=".tmp.npz") as tmp:
            np.savez_compressed(tmp, cores=self.cores, core_images=self.core_images, start_core=self.start_core,
                                config=np.array(json.dumps(asdict(self.config))),
                                **{f"starts_{k}": v for k, v in self.starts.items()})
        return path

    @classmethod
    def load(cls, path) -> "TrialSet":
        """The trial set that `save` wrote to path."""
        with np.load(path, allow_pickle=False) as f:
            cfg = {**ADDED_TRIAL_SETTINGS, **json.loads(str(f["config"]))}
            cfg["perturbation_deg"] = tuple(cfg["perturbation_deg"])
            return cls(TrialConfig(**cfg), f["cores"], {k: f[f"starts_{k}"] for k in LEVELS}, f["core_images"],
                       f["start_core"])


def perturb(core: np.ndarray, joints, rng, lo_deg: float, hi_deg: float) -> np.ndarray:
    """core (4,) with each joint in `joints` moved by +-U[lo, hi] deg; the sign flips at a limit."""
    q = core.copy()
    for j in joints:
        delta = np.radians(rng.uniform(lo_deg, hi_deg)) * rng.choice((-1.0, 1.0))
        if not _LOWER[j] <= q[j] + delta <= _UPPER[j]:
            delta = -delta
        q[j] = np.clip(q[j] + delta, _LOWER[j], _UPPER[j])
    return q


MAX_REDRAWS = 1000


def build_trial_set(cfg: TrialConfig = TrialConfig()) -> TrialSet:
    """Draw cores (kept when in view) and the tests of every level, from cfg.seed.

    A level-1 or level-2 start whose view shows the arm on less than cfg.min_start_coverage is
    drawn again from a stream of its own (seeded by the trial seed, core, test and level), so the
    starts that pass are those the set would have without the rule, and level 3 is unchanged.
    """
    from renderers.nao_world import NaoWorld

    rng = np.random.default_rng(cfg.seed)
    cores, images = [], []
    with NaoWorld(noise_std=cfg.noise_std, seed=cfg.seed) as world:
        while len(cores) < cfg.n_cores:
            q = rng.multivariate_normal(NAO_GAUSSIAN_MEAN, NAO_GAUSSIAN_COV)
            if np.any(q < _LOWER) or np.any(q > _UPPER):
                continue
            obs = world.reset(q)
            if world.arm_coverage() > cfg.min_coverage:
                cores.append(q)
                images.append(obs)
    cores = np.array(cores)
    c, t = cfg.n_cores, cfg.tests_per_core
    lo, hi = cfg.perturbation_deg
    starts = {1: np.empty((c, t, 4)), 2: np.empty((c, t, 4)), 3: np.empty((c, t, 4))}
    start_core = np.empty((c, t), dtype=np.int64)
    for i, core in enumerate(cores):
        others = [j for j in range(c) if j != i]
        start_core[i] = rng.choice(others, size=t, replace=t > len(others))  # different cores where possible
        starts[3][i] = cores[start_core[i]]
        for k in range(t):
            starts[1][i, k] = perturb(core, [rng.integers(4)], rng, lo, hi)
            starts[2][i, k] = perturb(core, range(4), rng, lo, hi)
    if cfg.min_start_coverage > 0:
        with NaoWorld(noise_std=0.0) as world:
            for level, joints in ((1, None), (2, range(4))):
                for i, k in np.ndindex(c, t):
                    starts[level][i, k] = _start_in_view(world, cores[i], starts[level][i, k], joints, cfg, (i, k, level))
    return TrialSet(cfg, cores, starts, np.array(images, dtype=np.float32), start_core)


def _start_in_view(world, core, start, joints, cfg: TrialConfig, key) -> np.ndarray:
    """start if the world shows the arm on >= cfg.min_start_coverage of the view there, else a
    fresh perturbation of core (one random joint when joints is None) that does."""
    redraw = np.random.default_rng([cfg.seed, *key])
    lo, hi = cfg.perturbation_deg
    for _ in range(MAX_REDRAWS):
        world.reset(start)
        if world.arm_coverage() >= cfg.min_start_coverage:
            return start
        start = perturb(core, [redraw.integers(4)] if joints is None else joints, redraw, lo, hi)
    raise RuntimeError(f"Expected a start within {cfg.perturbation_deg} deg of core {np.round(core, 4).tolist()} that "
                       f"shows the arm on >= {cfg.min_start_coverage} of the view; none in {MAX_REDRAWS} draws")


def load_or_build(path, cfg: TrialConfig) -> TrialSet:
    """The saved trial set at `path` if it was built with cfg, else build and save it."""
    path = Path(path)
    if path.is_file():
        ts = TrialSet.load(path)
        if ts.config == cfg:
            return ts
        raise ValueError(f"Expected the trial set in {path} to be built with {cfg}; got {ts.config}. "
                         "Use another results directory or delete the file.")
    ts = build_trial_set(cfg)
    ts.save(path)
    return ts
