"""Run the benchmark for several models into one results directory, resumably.

Layout of a results directory:
    config.json        configuration, seeds, commit, machine, versions
    trials.npz         the trial set (cores, starts, core images), shared by every model
    chunks/*.npz       finished chunks (model, task, level, chunk), written atomically
    trials.csv         one row per trial and model
    summary.json/.md   metrics per model, task and level, beside the paper's Table 2
    plots/*.png        error curves and example trials
Rerunning with the same directory and configuration skips every finished chunk.
"""

from __future__ import annotations

import json
import math
import os
import platform
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..atomic_io import atomic_path, atomic_text
from ..data import git_commit, uncommitted_changes
from ..robust_likelihood import check_robust_scale
from ..inference_params import LEVELS
from ..number_checks import nonnegative, nonnegative_int
from ..multi_start import local_candidates, prior_candidates
from ..registry import load_forward_model
from .metrics import abs_error_deg, per_joint, summarise_action, summarise_goal_inference, summarise_perception
from .params import benchmark_params
from .progress import RunBars
from .runner import run_action, run_perception
from .stopping import ActionStop
from .trials import ADDED_TRIAL_SETTINGS, TrialConfig, load_or_build

TASKS = ("perception", "action")
DEFAULT_TRUST_WINDOW = 10  # steps; measured on the tuning set and the full benchmark (README)
DEFAULT_PERCEPTION_BLUR = {"decoder": 2.0, "ensemble": 2.0}  # pixels, per model; the tuning set and the full benchmark (README)
DEFAULT_COARSE_BLUR = {"shaded": 2.0}  # pixels, per model: its level-2 search (docs/shaded_silhouette.md)
DEFAULT_LIMIT_TOL = 0.002  # rad, the action's hold at joint limits with method "newton" and action_error "goal" (README)


@dataclass(frozen=True)
class BenchmarkConfig:
    """What to run. Defaults: the paper's full benchmark (50 cores x 10 tests x 3 levels).

    method: "newton" (the project's Laplace-Newton updates of perception and action, tens to
    hundreds of steps) or "gradient" (the paper's Algorithm 1, thousands of steps).
    jacobian_tol: the action's Jacobian reuse with method "newton" (rad, ActiveInferenceAgent);
    0 takes the Jacobian at every step.
    action_error: what the action descends (ActiveInferenceAgent): "goal" (the observation's
    error to the goal image, the project's default) or "prediction" (the paper's x - g(mu)).
    action_ridge: the ridge on the action's Newton metric (method "newton", ActiveInferenceAgent).
    action_trust_window: steps between the action ridge's adaptations to the gain ratio (method
    "newton", action_error "goal", ActiveInferenceAgent); 0: off; None (default): 10 with method
    "newton" and action_error "goal", else 0 (the value is recorded resolved).
    action_blur: the std (pixels) of the Gaussian low-pass through which the action sees its
    error to the goal (action_error "goal", ActiveInferenceAgent); 0 (default): off (2 px gained on
    the tuning set, not on the full benchmark: README). action_blur_when_still (steps) and
    action_blur_above (mean squared error): with action_blur, a trial acts on the unblurred error
    until it has sent no command for that many steps in a row with its error above that, then on
    the blurred one (ActiveInferenceAgent); 0 (default): blurred throughout.
    action_limit_tol: the action's Newton solve holds out each joint whose belief lies within this
    (rad) of a joint limit and that it would push past it (method "newton", action_error "goal",
    ActiveInferenceAgent); None (default): 0.002 with method "newton" and action_error "goal",
    else 0 (off; recorded resolved).
    efference_copy: the action's belief also moves by the velocity command it sends (the paper's
    first-order belief dynamics with mu' = the command, ActiveInferenceAgent); None (default): on
    with method "newton" and action_error "goal", else off (the paper's mu' = 0; recorded resolved);
    only with action_error "goal".
    action_reperceive: a trial whose agent has sent no command for this many steps re-estimates its
    belief from the current frame by perception alone, through the model's perception_blur
    (ActiveInferenceAgent's reperceive_when_still); below action_patience, or the trial stops first;
    None (default): two thirds of action_patience (20 steps with its default) with method "newton"
    and action_error "goal", else 0 (off; recorded resolved).
    perception_blur: the std (pixels) of the Gaussian low-pass through which each model's
    perception sees its prediction error (pixelai.perceive's error_blur): a float for every model,
    or (model, pixels) pairs; None (default): DEFAULT_PERCEPTION_BLUR, 2 px for the decoder and
    off for the others. Recorded resolved, as the pairs of the run's models with a blur.
    perception_coarse_blur: coarse to fine: each perception trial first settles with this blur
    (pixels), then with the model's perception_blur (run_perception's coarse_blur; the action's
    re-perception does not use it); as perception_blur, a float or (model, pixels) pairs; None
    (default): DEFAULT_COARSE_BLUR, 2 px for the shaded silhouette and off for the others.
    perception_robust_scale: the scale c (image intensity units, e.g. 0.3) of each model's Cauchy
    pixel likelihood in perception (pixelai.robust_likelihood, an extension; pixelai.perceive's
    robust_scale, method "newton" only; the goal's inference uses it too, the action's
    re-perception does not); a float for every model or (model, c) pairs, 0: off; None (default):
    off for every model, the paper's Gaussian (for a fusion, c meets its likelihood's weighted
    channels: pixelai.robust_likelihood). Recorded resolved, as the pairs of the run's models with
    a scale.
    perception_starts: multi-start perception (pixelai.multi_start, an extension): each perception
    trial starts from its test pose and from perception_starts - 1 more poses, screened from
    perception_candidates poses of the authors' Gaussian (drawn from a stream of the trial seed, the
    same for every chunk and level) and at least perception_start_separation rad apart (max over
    the joints); it keeps the start whose final belief has the lowest visual error. 1 (default):
    the test pose alone, the paper's perception. The action's re-perception does not use it. An
    int for every level, or three ints, one per level (1, 2, 3): (1, 1, 4) keeps the paper's
    perception at levels 1 and 2, where the nearest minimum is the one sought, and searches at 3.
    Three ints that agree at the levels run are kept as that one int (with levels (3,), (1, 1, 4)
    is 4), so equal settings record and resume alike.
    perception_start_spread: with s > 0 (rad) the multi-start's candidates are instead
    perception_candidates poses drawn around each trial's own start, N(start, s^2 I)
    (pixelai.multi_start.local_candidates, from a stream of the trial seed, level and trial): a
    local search for a start already near the truth, as at levels 1 and 2. 0 (default): the prior's.
    action_goal_inference: an extension for the action: with K >= 1 each action trial first infers
    the goal's joint angles from the goal image by the model's perception (as the perception task
    runs it, from the trial's start, K starts: multi-start when K > 1, perception_candidates and
    perception_start_separation as for perception), and its agent drives the arm the joint
    space's way there until its belief is within action_goal_tol rad (max over the joints), then on
    the goal image's error (ActiveInferenceAgent's goal_mu). 0 (default): off, the image alone.
    As perception_starts, an int or one per level.
    action_patience, action_stall_window, action_stall_tol: when an action trial stops early
    (stopping.ActionStop): its arm still for action_patience steps, or (action_stall_window > 0)
    its observed error to the goal not falling by action_stall_tol for that many steps.
    noise_streams: how the action's camera noise is drawn: "trial" (default: each trial has its
    own stream, seeded by the trial seed, level and trial, so its result does not depend on the
    chunking or on when the other trials stop) or "chunk" (one stream per chunk of trials, as runs
    recorded before the per-trial streams had).
    model_options: (model, key, value) string options for load_forward_model, e.g.
    (("decoder", "path", "runs/mine/best.pt"),) to benchmark another decoder checkpoint.
    """

    models: tuple[str, ...] = ("decoder", "silhouette")
    tasks: tuple[str, ...] = TASKS
    levels: tuple[int, ...] = (1, 2, 3)
    trials: TrialConfig = field(default_factory=TrialConfig)
    perception_steps: int = 5000
    action_steps: int = 1500
    early_exit: bool = True
    method: str = "newton"
    chunk: int = 100
    device: str = "cpu"
    jacobian_tol: float = 0.0
    action_error: str = "goal"
    action_ridge: float = 0.0
    action_trust_window: int | None = None
    action_blur: float = 0.0
    action_blur_when_still: int = 0
    action_blur_above: float = 0.0
    action_limit_tol: float | None = None
    efference_copy: bool | None = None
    action_reperceive: int | None = None
    perception_blur: float | tuple[tuple[str, float], ...] | None = None
    perception_coarse_blur: float | tuple[tuple[str, float], ...] | None = None
    perception_robust_scale: float | tuple[tuple[str, float], ...] | None = None
    perception_starts: int | tuple[int, int, int] = 1
    perception_candidates: int = 1000
    perception_start_separation: float = 0.2
    perception_start_spread: float = 0.0
    action_goal_inference: int | tuple[int, int, int] = 0
    action_goal_tol: float = 0.05
    action_patience: int = 30
    action_stall_window: int = 0
    action_stall_tol: float = 0.02
    noise_streams: str = "trial"
    model_options: tuple[tuple[str, str, str], ...] = ()

    def __post_init__(self):
        bad_tasks = set(self.tasks) - set(TASKS)
        if bad_tasks or not self.tasks:
            raise ValueError(f"Expected tasks among {TASKS}; got {self.tasks}")
        if not self.levels or set(self.levels) - {1, 2, 3}:
            raise ValueError(f"Expected levels among (1, 2, 3); got {self.levels}")
        for name, values in (("models", self.models), ("tasks", self.tasks), ("levels", self.levels)):
            if len(set(values)) != len(values):
                raise ValueError(f"Expected each of the {name} once; got {tuple(values)}")
        if self.method not in ("gradient", "newton"):
            raise ValueError(f"Expected method 'gradient' or 'newton'; got {self.method!r}")
        if not self.jacobian_tol >= 0:
            raise ValueError(f"Expected jacobian_tol >= 0 (rad); got {self.jacobian_tol}")
        if self.jacobian_tol > 0 and self.method != "newton":
            raise ValueError(f"Expected jacobian_tol only with method 'newton' (it reuses the Newton metric's "
                             f"Jacobian); got jacobian_tol={self.jacobian_tol} with method {self.method!r}")
        if self.action_error not in ("prediction", "goal"):
            raise ValueError(f"Expected action_error 'prediction' or 'goal'; got {self.action_error!r}")
        if not (math.isfinite(self.action_ridge) and self.action_ridge >= 0):
            raise ValueError(f"Expected action_ridge >= 0; got {self.action_ridge}")
        if self.action_ridge > 0 and self.method != "newton":
            raise ValueError(f"Expected action_ridge only with method 'newton' (it regularises the Newton metric); "
                             f"got action_ridge={self.action_ridge} with method {self.method!r}")
        newton_goal = self.method == "newton" and self.action_error == "goal"
        if self.action_trust_window is None:
            object.__setattr__(self, "action_trust_window", DEFAULT_TRUST_WINDOW if newton_goal else 0)
        object.__setattr__(self, "action_trust_window", nonnegative_int(self.action_trust_window, "action_trust_window", "steps"))
        if self.action_trust_window and (self.method != "newton" or self.action_error != "goal"):
            raise ValueError("Expected action_trust_window only with method 'newton' and action_error 'goal'; got "
                             f"method {self.method!r}, action_error {self.action_error!r}")
        if self.action_limit_tol is None:
            object.__setattr__(self, "action_limit_tol", DEFAULT_LIMIT_TOL if newton_goal else 0.0)
        if self.efference_copy is None:
            object.__setattr__(self, "efference_copy", newton_goal)
        if not isinstance(self.efference_copy, bool):
            raise ValueError(f"Expected efference_copy a bool (or None: the default); got {self.efference_copy!r}")
        if self.efference_copy and self.action_error != "goal":
            raise ValueError(f"Expected efference_copy only with action_error 'goal'; got action_error "
                             f"{self.action_error!r}")
        for name, unit in (("action_blur", "pixels"), ("action_blur_above", "mean squared error"),
                           ("action_limit_tol", "rad")):
            object.__setattr__(self, name, nonnegative(getattr(self, name), name, unit))
        if self.action_blur and self.action_error != "goal":
            raise ValueError(f"Expected action_blur only with action_error 'goal'; got action_blur={self.action_blur} "
                             f"with action_error {self.action_error!r}")
        object.__setattr__(self, "action_blur_when_still", nonnegative_int(self.action_blur_when_still, "action_blur_when_still", "steps"))
        if self.action_blur_when_still and not self.action_blur:
            raise ValueError(f"Expected action_blur_when_still only with action_blur > 0; got action_blur_when_still="
                             f"{self.action_blur_when_still} with action_blur {self.action_blur}")
        if self.action_blur_above and not self.action_blur_when_still:
            raise ValueError(f"Expected action_blur_above only with action_blur_when_still > 0; got action_blur_above="
                             f"{self.action_blur_above} with action_blur_when_still {self.action_blur_when_still}")
        if self.action_limit_tol and not newton_goal:
            raise ValueError("Expected action_limit_tol only with method 'newton' and action_error 'goal'; got "
                             f"method {self.method!r}, action_error {self.action_error!r}")
        ActionStop(0, patience=self.action_patience, stall_window=self.action_stall_window,
                   stall_tol=self.action_stall_tol)  # validates them
        if self.action_reperceive is None:
            object.__setattr__(self, "action_reperceive", self.action_patience * 2 // 3 if newton_goal else 0)
        object.__setattr__(self, "action_reperceive", nonnegative_int(self.action_reperceive, "action_reperceive", "steps"))
        if self.action_reperceive >= self.action_patience:
            raise ValueError(f"Expected action_reperceive below action_patience ({self.action_patience} steps: a "
                             f"trial still that long stops); got {self.action_reperceive}")
        if self.noise_streams not in ("trial", "chunk"):
            raise ValueError(f"Expected noise_streams 'trial' or 'chunk'; got {self.noise_streams!r}")
        object.__setattr__(self, "perception_blur", self._resolve_per_model("perception_blur", DEFAULT_PERCEPTION_BLUR))
        object.__setattr__(self, "perception_coarse_blur",
                           self._resolve_per_model("perception_coarse_blur", DEFAULT_COARSE_BLUR))
        object.__setattr__(self, "perception_robust_scale",
                           self._resolve_per_model("perception_robust_scale", {}, unit="intensity"))
        for _, scale in self.perception_robust_scale:
            check_robust_scale(scale)
        if self.perception_robust_scale and self.method != "newton":
            raise ValueError(f"Expected perception_robust_scale only with method 'newton'; got method {self.method!r}")
        if isinstance(self.perception_candidates, bool) or not isinstance(self.perception_candidates, int) \
                or self.perception_candidates < 1:
            raise ValueError(f"Expected perception_candidates an int >= 1 (poses); got {self.perception_candidates!r}")
        self._resolve_per_level("perception_starts", 1)
        object.__setattr__(self, "perception_start_separation",
                           nonnegative(self.perception_start_separation, "perception_start_separation", "rad"))
        object.__setattr__(self, "perception_start_spread",
                           nonnegative(self.perception_start_spread, "perception_start_spread", "rad"))
        self._resolve_per_level("action_goal_inference", 0)
        if any(self.goal_inference_for(level) for level in LEVELS) and not newton_goal:
            raise ValueError("Expected action_goal_inference only with method 'newton' and action_error 'goal'; got "
                             f"method {self.method!r}, action_error {self.action_error!r}")
        object.__setattr__(self, "action_goal_tol", nonnegative(self.action_goal_tol, "action_goal_tol", "rad"))
        if self.action_goal_tol == 0:
            raise ValueError("Expected action_goal_tol > 0 (rad: a belief within it of the inferred goal turns to the "
                             "goal image; at 0 no noisy belief ever would); got 0.0")
        if self.perception_steps < 1 or self.action_steps < 1 or self.chunk < 1:
            raise ValueError("Expected perception_steps, action_steps and chunk >= 1; got "
                             f"{self.perception_steps}, {self.action_steps}, {self.chunk}")
        for option in self.model_options:
            if len(option) != 3 or option[0] not in self.models:
                raise ValueError(f"Expected model options (model, key, value) for models {self.models}; got {option}")

    def _resolve_per_model(self, name: str, defaults: dict, unit: str = "pixels") -> tuple[tuple[str, float], ...]:
        """A per-model setting in `unit`, 0: off (a float, (model, value) pairs or None for
        `defaults`), as the pairs of the run's models with a value above 0."""
        setting = getattr(self, name)
        if setting is None:
            pairs = [(m, defaults[m]) for m in self.models if m in defaults]
        elif isinstance(setting, (int, float)) and not isinstance(setting, bool):
            pairs = [(m, setting) for m in self.models]
        elif isinstance(setting, bool) or not isinstance(setting, (tuple, list)):
            raise ValueError(f"Expected {name} >= 0 ({unit}) or (model, {unit}) pairs; got {setting!r}")
        else:
            pairs = [tuple(pair) for pair in setting]
            if any(len(pair) != 2 or pair[0] not in self.models for pair in pairs):
                raise ValueError(f"Expected {name} pairs (model, {unit}) for models {self.models}; got {setting!r}")
        for _, value in pairs:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
                raise ValueError(f"Expected {name} >= 0 ({unit}); got {setting!r}")
        values = dict(pairs)
        return tuple((m, float(values[m])) for m in self.models if values.get(m, 0) > 0)

    def _resolve_per_level(self, name: str, least: int) -> None:
        """Checks a count of starts (an int for every level or one per level) against [least,
        perception_candidates + 1]; one per level is kept as a tuple unless it agrees at the levels run."""
        value, most = getattr(self, name), self.perception_candidates + 1
        per_level = isinstance(value, (tuple, list))
        values = tuple(value) if per_level else (value,)
        if len(values) != (len(LEVELS) if per_level else 1) or any(isinstance(v, bool) or not isinstance(v, int)
                                                       or not least <= v <= most for v in values):
            raise ValueError(f"Expected {name} an int in [{least}, perception_candidates + 1 = {most}], or "
                             f"{len(LEVELS)} such ints, one per level; got {value!r}")
        if per_level:
            object.__setattr__(self, name, _canonical_per_level(values, self.levels))

    def _per_level(self, name: str, level: int) -> int:
        if level not in LEVELS:
            raise ValueError(f"Expected a level in {LEVELS}; got {level!r}")
        value = getattr(self, name)
        return value[LEVELS.index(level)] if isinstance(value, tuple) else value

    def starts_for(self, level: int) -> int:
        """The perception starts at one level (perception_starts)."""
        return self._per_level("perception_starts", level)

    def goal_inference_for(self, level: int) -> int:
        """The starts of the action's goal inference at one level; 0: off (action_goal_inference)."""
        return self._per_level("action_goal_inference", level)

    def perception_blur_for(self, model: str) -> float:
        """The perception blur (pixels) of one model; 0: off."""
        return dict(self.perception_blur).get(model, 0.0)

    def coarse_blur_for(self, model: str) -> float:
        """The coarse stage's perception blur (pixels) of one model; 0: no coarse stage."""
        return dict(self.perception_coarse_blur).get(model, 0.0)

    def robust_scale_for(self, model: str) -> float | None:
        """The scale of one model's Cauchy pixel likelihood in perception; None: the Gaussian."""
        return dict(self.perception_robust_scale).get(model)

    def options_for(self, model: str) -> dict[str, str]:
        """The load_forward_model options of one model."""
        return {key: value for name, key, value in self.model_options if name == model}

    def to_json(self) -> dict:
        """The configuration as plain JSON values (tuples become lists), comparable with a saved one."""
        return json.loads(json.dumps(asdict(self)))


def _canonical_per_level(value, levels) -> int | tuple[int, ...]:
    """A per-level count (an int, or one per level in LEVELS' order) as one int where its values
    at `levels` agree, else as the tuple."""
    if not isinstance(value, (tuple, list)):
        return value
    used = {value[LEVELS.index(level)] for level in levels}
    return used.pop() if len(used) == 1 else tuple(value)


def _atomic_npz(path: Path, **arrays) -> None:
    with atomic_path(path, suffix=".tmp.npz") as tmp:
        np.savez_compressed(tmp, **arrays)


def _provenance(cfg: BenchmarkConfig) -> dict:
    return {"config": cfg.to_json(), "seed": cfg.trials.seed, "commit": git_commit(),
            "uncommitted_changes": uncommitted_changes(), "machine": platform.platform(),
            "processor": platform.processor(), "cpu_count": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "cuda": torch.cuda.is_available()}


ADDED_SETTINGS = {"action_ridge": 0.0, "action_trust_window": 0, "action_blur": 0.0, "action_blur_when_still": 0,
                  "action_blur_above": 0.0, "action_limit_tol": 0.0, "efference_copy": False, "action_reperceive": 0,
                  "noise_streams": "chunk",
                  "action_patience": 30, "action_stall_window": 0, "action_stall_tol": 0.02, "perception_blur": [],
                  "perception_coarse_blur": [], "perception_robust_scale": [], "perception_starts": 1,
                  "perception_candidates": 1000, "perception_start_separation": 0.2, "perception_start_spread": 0.0,
                  "action_goal_inference": 0,
                  "action_goal_tol": 0.05}
"""BenchmarkConfig fields added after results were first recorded, with the value those runs had."""


PER_LEVEL_SETTINGS = ("perception_starts", "action_goal_inference")


def _check_config(out: Path, cfg: BenchmarkConfig) -> None:
    """Refuses to resume into `out` a run recorded there with another configuration, naming the
    settings that differ."""
    path = out / "config.json"
    if not path.is_file():
        return
    old = {**ADDED_SETTINGS, **json.loads(path.read_text())["config"]}
    old["trials"] = {**ADDED_TRIAL_SETTINGS, **old["trials"]}
    for name in PER_LEVEL_SETTINGS:  # recorded before equal per-level values were kept as one int
        old[name] = _canonical_per_level(old[name], old["levels"])
    old = json.loads(json.dumps(old))
    new = cfg.to_json()
    if old != new:
        keys = sorted(set(old) | set(new))
        differ = [f"{k}: {old.get(k)!r} there, {new.get(k)!r} now" for k in keys if old.get(k) != new.get(k)]
        raise ValueError(f"Expected {out} to hold a run of the same configuration to resume; got "
                         + "; ".join(differ) + ". Use another --out.")


def _record_provenance(out: Path, cfg: BenchmarkConfig, workers: int, computes: bool) -> None:
    """config.json: the configuration and where the run began (commit, machine, torch, workers).
    A resumed run that computes chunks keeps that and adds its own record to `resumes` (its
    commit to `resumed_commits` where it differs); one that only writes the report changes nothing."""
    path = out / "config.json"
    provenance = {**_provenance(cfg), "workers": workers}
    if workers > 1:
        provenance["torch_threads"] = _worker_threads(workers)
    if path.is_file():
        if not computes:
            return
        recorded = json.loads(path.read_text())
        resume = {k: provenance[k] for k in ("commit", "uncommitted_changes", "machine", "torch", "torch_threads",
                                             "cuda", "workers")}
        resumed = recorded.get("resumed_commits", [])
        if resume["commit"] != recorded.get("commit", resume["commit"]) and resume["commit"] not in resumed:
            resumed = [*resumed, resume["commit"]]
        provenance = {**provenance, "uncommitted_changes": None, **recorded, "config": provenance["config"],
                      "resumes": [*recorded.get("resumes", []), resume]}  # what it recorded where it began wins
        if resumed:
            provenance["resumed_commits"] = resumed
    atomic_text(path, json.dumps(provenance, indent=2))


def _worker_threads(workers: int) -> int:
    """This process's torch threads shared among the workers."""
    return max(1, torch.get_num_threads() // workers)


def _noise_seed(cfg: BenchmarkConfig, level: int, chunk: int, rows: np.ndarray):
    """The pixel-noise seeds of one action chunk, from the trial seed, level and chunk (or
    trial) only, so a result does not depend on the order chunks run in (workers, resumes):
    one per trial (noise_streams "trial") or one for the chunk ("chunk")."""
    if cfg.noise_streams == "chunk":
        return int(np.random.SeedSequence([cfg.trials.seed + 1, level, chunk]).generate_state(1)[0])
    return [int(np.random.SeedSequence([cfg.trials.seed + 1, level, int(row)], spawn_key=(1,)).generate_state(1)[0])
            for row in rows]


def candidate_seed(cfg: BenchmarkConfig) -> int:
    """The seed of the multi-start's candidate poses, from the trial seed only (a stream apart from
    the trial set's and the camera noise's)."""
    return int(np.random.SeedSequence([cfg.trials.seed], spawn_key=(2,)).generate_state(1)[0])


def start_candidates(cfg: BenchmarkConfig, level: int, rows, starts: np.ndarray) -> torch.Tensor:
    """The multi-start's candidates for a chunk's trials (rows, their starts (B, n) rad): the
    prior's (C, n), or with perception_start_spread each trial's own (B, C, n) around its start,
    from a stream of the trial seed, level and trial."""
    if not cfg.perception_start_spread:
        return prior_candidates(cfg.perception_candidates, seed=candidate_seed(cfg))
    seeds = [int(np.random.SeedSequence([cfg.trials.seed, level, int(row)], spawn_key=(3,)).generate_state(1)[0])
             for row in rows]
    return local_candidates(torch.as_tensor(starts, dtype=torch.float32), cfg.perception_candidates,
                            spread=cfg.perception_start_spread, seeds=seeds)


def _run_chunk(model, name, task, level, cfg, trials, chunk, rows, world):
    target, starts = trials.trials(level)
    target, starts = target[rows], starts[rows]
    truth = trials.cores[target]
    images = trials.core_images[target]
    params = benchmark_params(name, task, level, cfg.method)
    t0 = time.perf_counter()

    def perceive_images(count):
        return run_perception(model, images, starts, truth, benchmark_params(name, "perception", level, cfg.method),
                              cfg.perception_steps, early_exit=cfg.early_exit, method=cfg.method,
                              error_blur=cfg.perception_blur_for(name), coarse_blur=cfg.coarse_blur_for(name),
                              robust_scale=cfg.robust_scale_for(name), starts=count,
                              candidates=start_candidates(cfg, level, rows, starts) if count > 1 else None,
                              separation=cfg.perception_start_separation, device=cfg.device)

    goal_mu = None
    if task == "perception":
        res = perceive_images(cfg.starts_for(level))
    else:
        if cfg.goal_inference_for(level):
            goal_mu = perceive_images(cfg.goal_inference_for(level))["mu"]
        res = run_action(model, world, images, truth, starts, params, cfg.action_steps, early_exit=cfg.early_exit,
                         device=cfg.device, method=cfg.method, jacobian_tol=cfg.jacobian_tol,
                         action_error=cfg.action_error, action_ridge=cfg.action_ridge,
                         action_trust_window=cfg.action_trust_window, action_blur=cfg.action_blur,
                         action_blur_when_still=cfg.action_blur_when_still, action_blur_above=cfg.action_blur_above,
                         action_limit_tol=cfg.action_limit_tol, efference_copy=cfg.efference_copy,
                         reperceive_when_still=cfg.action_reperceive, reperceive_blur=cfg.perception_blur_for(name),
                         patience=cfg.action_patience, stall_window=cfg.action_stall_window,
                         stall_tol=cfg.action_stall_tol, noise_seed=_noise_seed(cfg, level, chunk, rows),
                         goal_mu=goal_mu, goal_mu_tol=cfg.action_goal_tol)
        if goal_mu is not None:
            res["goal_mu"] = goal_mu
    res["seconds"] = time.perf_counter() - t0
    res["rows"], res["target"], res["start"], res["truth"] = rows, target, starts, truth
    res["params"] = json.dumps(asdict(params))
    return res


def _chunk_path(out: Path, name: str, task: str, level: int, chunk: int) -> Path:
    return out / "chunks" / f"{name}_{task}_L{level}_{chunk:03d}.npz"


class _ChunkRunner:
    """Runs chunks of one results directory, loading each model and the world once (one per
    process when the chunks are spread over worker processes)."""

    def __init__(self, out: Path, cfg: BenchmarkConfig, threads: int | None = None, trials=None, models=None):
        self.out, self.cfg = out, cfg
        if threads is not None:
            torch.set_num_threads(threads)
        self.trials = load_or_build(out / "trials.npz", cfg.trials) if trials is None else trials
        self.models, self.world = dict(models or {}), None

    def __call__(self, name: str, task: str, level: int, chunk: int, rows: np.ndarray) -> int:
        cfg = self.cfg
        if name not in self.models:
            self.models.update(_load_models(cfg, [name]))
        if task == "action" and self.world is None:
            from renderers.nao_world import NaoWorld

            self.world = NaoWorld(noise_std=cfg.trials.noise_std)
        res = _run_chunk(self.models[name], name, task, level, cfg, self.trials, chunk, rows, self.world)
        _atomic_npz(_chunk_path(self.out, name, task, level, chunk),
                    **{k: (np.array(v) if not isinstance(v, list) else np.array(v, dtype=str)) for k, v in res.items()})
        return len(rows)

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None


def _load_models(cfg: BenchmarkConfig, names) -> dict:
    """Each named model with its options, on cfg.device, in eval mode. Called before a run does any
    work too, so that a bad option, checkpoint path or device stops it at once with its message
    (ValueError) rather than hours in, at the first chunk of that model."""
    models = {}
    for name in names:
        try:
            device = torch.device(cfg.device)
            models[name] = load_forward_model(name, **cfg.options_for(name)).to(device).eval()
        except (TypeError, ValueError, RuntimeError, OSError) as err:
            options = " ".join(f"{name}:{k}={v}" for k, v in cfg.options_for(name).items())
            raise ValueError(f"Expected model {name!r} to load with options [{options}] on device "
                             f"{cfg.device!r}; got {type(err).__name__}: {err}") from err
    return models


def _run_complete(out: Path, cfg: BenchmarkConfig, name: str) -> bool:
    """Whether every chunk of model `name` in cfg is already in `out` (a resumed run need not load it)."""
    n = cfg.trials.n_cores * cfg.trials.tests_per_core
    return all(_chunk_path(out, name, task, level, i).is_file()
               for task in cfg.tasks for level in cfg.levels for i in range(-(-n // cfg.chunk)))


_WORKER: _ChunkRunner | None = None


def _worker_init(out: Path, cfg: BenchmarkConfig, threads: int, parent: int) -> None:
    global _WORKER
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()
    _WORKER = _ChunkRunner(out, cfg, threads)


def _exit_with_parent(parent: int, poll: float = 1.0) -> None:
    """Stop this worker once its parent (pid `parent`, passed in: it may be gone before this starts)
    is gone. A parent killed outright (SIGTERM, SIGKILL; Ctrl-C reaches the workers themselves)
    cannot stop its pool, whose workers would go on with the chunks already queued to them; a
    chunk is written atomically, so nothing is left half-written."""
    while os.getppid() == parent:
        time.sleep(poll)
    os._exit(1)


def _worker_run(job) -> tuple:
    return job[:3], _WORKER(*job)


def run_benchmark(out_dir, cfg: BenchmarkConfig = BenchmarkConfig(), *, show_progress: bool = True,
                  workers: int = 1) -> dict:
    """Run (or resume) every (model, task, level) of cfg into out_dir; returns the summary.

    workers: processes the chunks are spread over (sharing this process's torch threads);
    the results do not depend on it, since every chunk is computed on its own (its own batch,
    its own noise seed)."""
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"Expected workers an int >= 1; got {workers!r}")
    out = Path(out_dir)
    _check_config(out, cfg)
    runs = [(name, task, level) for name in cfg.models for task in cfg.tasks for level in cfg.levels]
    models = _load_models(cfg, [name for name in cfg.models if not _run_complete(out, cfg, name)])
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    trials = load_or_build(out / "trials.npz", cfg.trials)
    n = trials.cores.shape[0] * trials.starts[1].shape[1]
    chunks = [np.arange(i, min(i + cfg.chunk, n)) for i in range(0, n, cfg.chunk)]
    jobs = [(*run, i, rows) for run in runs for i, rows in enumerate(chunks)
            if not _chunk_path(out, *run, i).is_file()]
    _record_provenance(out, cfg, workers, computes=bool(jobs))
    left = {run: sum(len(job[4]) for job in jobs if job[:3] == run) for run in runs}
    if workers > 1:
        jobs = _longest_first(jobs)
    bars = RunBars(runs, [job[:3] for job in jobs], n, left, slots=workers, show=show_progress)
    try:
        if workers == 1:
            runner = _ChunkRunner(out, cfg, trials=trials, models=models)
            try:
                for job in jobs:
                    bars.finished(job[:3], runner(*job))
            finally:
                runner.close()
        else:
            _run_in_workers(out, cfg, jobs, bars, workers)
    finally:
        bars.close()
    from .report import write_report

    return write_report(out, cfg, trials)


def _longest_first(jobs: list) -> list:
    """Jobs in the order of their expected cost (action before perception, level 3 first; a stable
    sort keeps the chunks' order), so that the workers do not end on one long chunk while the
    others idle: in the full action run one level-3 chunk ran alone for its last 5 minutes."""
    return sorted(jobs, key=lambda job: (job[1] == "action", job[2]), reverse=True)


def _run_in_workers(out: Path, cfg: BenchmarkConfig, jobs: list, bars: RunBars, workers: int) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
                             initargs=(out, cfg, _worker_threads(workers), os.getpid())) as pool:
        futures = [pool.submit(_worker_run, job) for job in jobs]
        try:
            for future in as_completed(futures):
                bars.finished(*future.result())
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def load_results(out: Path, name: str, task: str, level: int) -> dict | None:
    """Concatenate the chunks of one (model, task, level); None when none has run."""
    files = sorted((out / "chunks").glob(f"{name}_{task}_L{level}_*.npz"))
    if not files:
        return None
    parts = [dict(np.load(f, allow_pickle=False)) for f in files]
    merged = {}
    for key in [k for k in parts[0] if all(k in p for p in parts)]:  # chunks recorded before a curve existed lack it
        if parts[0][key].ndim == 0:
            merged[key] = [p[key] for p in parts]
        elif key in ("visual_error", "goal_error", "joint_error", "belief_error", "action_ridge", "q_history"):
            merged[key] = np.concatenate([p[key] for p in parts], axis=1)
        else:
            merged[key] = np.concatenate([p[key] for p in parts], axis=0)
    return merged


def iter_results(out: Path, cfg: BenchmarkConfig):
    """(model, task, level, results) for every combination of cfg that has finished chunks."""
    for name in cfg.models:
        for task in cfg.tasks:
            for level in cfg.levels:
                r = load_results(out, name, task, level)
                if r is not None:
                    yield name, task, level, r


def summarise(out: Path, cfg: BenchmarkConfig) -> dict:
    """{"provenance": config.json's record, "results": {model: {task: {"level": summary}}}} over the
    finished (model, task, level)s in out: joint errors in deg (mean, std per joint), steps, for
    action the success rate, and each run's seconds and inference parameters."""
    summary = {"provenance": json.loads((out / "config.json").read_text()), "results": {}}
    for name, task, level, r in iter_results(out, cfg):
        if task == "perception":
            s = summarise_perception(r["mu"], r["truth"], r["steps"], r["failed"])
            if "start_index" in r:
                s["multi_start"] = {"starts": cfg.starts_for(level),
                                    "kept_another_start": float(np.mean(r["start_index"] > 0)),
                                    "steps_all_median": float(np.median(r["steps_all"]))}
        else:
            s = summarise_action(r["q"], r["mu"], r["truth"], r["steps"], r["failed"])
            if "goal_mu" in r:
                s["goal_inference_error_deg"] = per_joint(abs_error_deg(r["goal_mu"], r["truth"]))
                s["goal_inference"] = {"starts": cfg.goal_inference_for(level),
                                       **summarise_goal_inference(r["goal_mu"], r["q"], r["truth"], r["failed"])}
        s["seconds"] = float(np.sum(r["seconds"]))
        s["params"] = json.loads(str(r["params"][0]))
        summary["results"].setdefault(name, {}).setdefault(task, {})[str(level)] = s
    return summary

