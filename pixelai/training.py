"""Train the ConvDecoder with the paper's recipe; resumable, deterministic for a seed.

Adam (lr 1e-4), lr x0.95 every 5000 steps, mini-batch 200, MSE, dropout 0.15 before the last
layer, 10 % held out for testing; the checkpoint with the best test error is kept, and training
stops once the test error has not improved for `patience` steps.

`fixed_point_weight` > 0 (an extension) adds to the MSE a penalty on where perception would settle
with the network (pixelai.fixed_point_loss): the shift of its fixed point from the true pose, on
the first `fixed_point_batch` samples of each mini-batch, with the Jacobian taken in eval mode and
held fixed, linearised at the truth or, with `fixed_point_steps` > 0, at the minimum that many
Levenberg-Marquardt steps from the truth reach (fixed_point_loss.settle); the best checkpoint is
then the one with the lowest MSE + weight * penalty on the held-out set.

`coverage_weight_power` p > 0 (an extension) weights each sample's MSE by max(c, 0.04)^-p, c the
share of its image the arm covers, normalised to a mean weight of 1 over the training set: the views
where little of the arm is seen, whose few pixels pin perception the least, count for more; the best
checkpoint is then the one with the lowest weighted held-out MSE.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .atomic_io import atomic_figure, atomic_text
from .conv_decoder import MAX_FOURIER_BANDS, ConvDecoder, atomic_torch_save
from .data import load_datasets
from .fixed_point_loss import fixed_point_penalty, fixed_point_shift, settled_shift
from .image_blur import GaussianBlur
from .number_checks import check_number_fields
from .perception import eval_mode


@dataclass(frozen=True)
class TrainConfig:
    """The paper's recipe by default; `eval_every` and `patience` are in optimiser steps."""

    lr: float = 1e-4
    lr_decay: float = 0.95
    lr_decay_every: int = 5000
    batch_size: int = 200
    test_fraction: float = 0.10
    max_steps: int = 40000
    eval_every: int = 100
    patience: int = 3000
    seed: int = 0
    threads: int | None = None
    dropout: float = 0.15
    width: int = 1
    fourier_bands: int = 0
    fourier_lr_factor: float = 1.0
    fixed_point_weight: float = 0.0
    fixed_point_blur: float = 2.0
    fixed_point_scale_deg: float = 5.0
    fixed_point_batch: int = 50
    fixed_point_steps: int = 0
    coverage_weight_power: float = 0.0
    loss_blur_weight: float = 0.0
    loss_blur: float = 2.0

    def __post_init__(self):
        check_number_fields(self)
        if not (self.lr > 0 and 0 < self.lr_decay <= 1 and self.lr_decay_every > 0 and self.batch_size > 0):
            raise ValueError(f"Expected positive lr, batch_size, lr_decay_every and lr_decay in (0, 1]; got {self}")
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"Expected test_fraction in (0, 1); got {self.test_fraction}")
        if not (self.max_steps > 0 and self.eval_every > 0 and self.patience > 0):
            raise ValueError(f"Expected positive max_steps, eval_every and patience; got {self}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"Expected dropout in [0, 1); got {self.dropout}")
        if isinstance(self.width, bool) or not isinstance(self.width, int) or self.width < 1:
            raise ValueError(f"Expected width an int >= 1 (ConvDecoder); got {self.width!r}")
        bands = self.fourier_bands
        if isinstance(bands, bool) or not isinstance(bands, int) or not 0 <= bands <= MAX_FOURIER_BANDS:
            raise ValueError(f"Expected fourier_bands an int in [0, {MAX_FOURIER_BANDS}] (ConvDecoder); got {bands!r}")
        if not (math.isfinite(self.fourier_lr_factor) and self.fourier_lr_factor > 0):
            raise ValueError(f"Expected a finite fourier_lr_factor > 0; got {self.fourier_lr_factor!r}")
        for name, low, unit in (("fixed_point_weight", 0.0, ""), ("fixed_point_blur", 0.0, " (pixels)"),
                                ("coverage_weight_power", 0.0, ""), ("loss_blur_weight", 0.0, "")):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= low):
                raise ValueError(f"Expected a finite {name} >= {low}{unit}; got {value!r}")
        if not (math.isfinite(self.loss_blur) and self.loss_blur > 0):
            raise ValueError(f"Expected a finite loss_blur > 0 (pixels); got {self.loss_blur!r}")
        if not (math.isfinite(self.fixed_point_scale_deg) and self.fixed_point_scale_deg > 0):
            raise ValueError(f"Expected a finite fixed_point_scale_deg > 0 (deg); got {self.fixed_point_scale_deg!r}")
        batch = self.fixed_point_batch
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"Expected fixed_point_batch an int >= 1; got {batch!r}")
        steps = self.fixed_point_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"Expected fixed_point_steps an int >= 0; got {steps!r}")
        if self.fixed_point_weight > 0 and self.fixed_point_batch > self.batch_size:
            raise ValueError(f"Expected fixed_point_batch <= batch_size ({self.batch_size}) with the fixed-point "
                             f"penalty on; got {self.fixed_point_batch}")


RESUME_MAY_CHANGE = ("max_steps", "threads")  # a resumed run may go further, on other threads


def _run_identity(config: dict) -> dict:
    config = {"dropout": 0.15, "width": 1, "fourier_bands": 0, "fourier_lr_factor": 1.0,
              "fixed_point_weight": 0.0, "fixed_point_blur": 2.0,
              "fixed_point_scale_deg": 5.0, "fixed_point_batch": 50, "fixed_point_steps": 0,
              "coverage_weight_power": 0.0,
              "loss_blur_weight": 0.0, "loss_blur": 2.0, **config}  # states written before these were settings
    return {k: v for k, v in config.items() if k not in RESUME_MAY_CHANGE}


def split_indices(n: int, test_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A seeded permutation split into (train, test) indices."""
    perm = np.random.default_rng(seed).permutation(n)
    n_test = max(1, round(n * test_fraction))
    return np.sort(perm[n_test:]), np.sort(perm[:n_test])


ARM_PIXEL_BELOW = 0.55
"""An observation's pixel shows the arm when darker than this: the world's background is 155/255
(0.61) and no arm pixel is brighter than about 135/255."""

COVERAGE_FLOOR = 0.04
"""The least coverage a weight is computed from: the benchmark's and the datasets' filter."""


def coverage_weights(images: torch.Tensor, power: float) -> torch.Tensor:
    """max(c, COVERAGE_FLOOR)^-power (N,) of images (N, 1, 56, 80) in [0, 1], c the share of each
    image's pixels that show the arm; all ones for power 0."""
    coverage = (images < ARM_PIXEL_BELOW).flatten(1).float().mean(1)
    return coverage.clamp_min(COVERAGE_FLOOR) ** -power


def _per_sample_mse(pred: torch.Tensor, images: torch.Tensor, blur: GaussianBlur | None = None,
                    blur_weight: float = 0.0) -> torch.Tensor:
    """(B,) mean of (pred - images)^2 per pixel, plus blur_weight x that of B (pred - images)
    with blur B (TrainConfig.loss_blur_weight)."""
    residual = pred - images
    err = residual.square().flatten(1).mean(1)
    if blur is not None and blur_weight > 0:
        err = err + blur_weight * blur(residual).square().flatten(1).mean(1)
    return err


def loss_blur_of(cfg: TrainConfig) -> GaussianBlur | None:
    """The blur of the training loss's second term, None when that term is off."""
    return GaussianBlur(cfg.loss_blur) if cfg.loss_blur_weight > 0 else None


@torch.no_grad()
def evaluate(model: ConvDecoder, angles: torch.Tensor, images: torch.Tensor, batch: int = 500,
             weights: torch.Tensor | None = None, blur: GaussianBlur | None = None,
             blur_weight: float = 0.0) -> float:
    """Mean squared error per pixel, in eval mode; with weights (N,), the weighted mean of the
    samples' errors; with blur and blur_weight, each sample's error is _per_sample_mse's (the MSE
    plus blur_weight x the blurred residual's)."""
    return evaluate_terms(model, angles, images, batch, weights, blur, blur_weight)[1]


@torch.no_grad()
def evaluate_terms(model: ConvDecoder, angles: torch.Tensor, images: torch.Tensor, batch: int = 500,
                   weights: torch.Tensor | None = None, blur: GaussianBlur | None = None,
                   blur_weight: float = 0.0) -> tuple[float, float]:
    """(plain MSE, evaluate's error with these options), from one pass over the samples."""
    was_training = model.training
    model.eval()
    plain, total = 0.0, 0.0
    for i in range(0, len(angles), batch):
        pred, target = model(angles[i:i + batch]), images[i:i + batch]
        mse = _per_sample_mse(pred, target)
        err = mse if blur is None or blur_weight == 0 else _per_sample_mse(pred, target, blur, blur_weight)
        plain += mse.sum().item()
        total += (err if weights is None else err * weights[i:i + batch]).sum().item()
    model.train(was_training)
    return plain / len(angles), total / (len(angles) if weights is None else weights.sum().item())


def _fixed_point_loss(model: ConvDecoder, angles: torch.Tensor, images: torch.Tensor, cfg: TrainConfig,
                      pred: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(penalty (rad^2), delta (B, n) rad) of fixed_point_loss on angles (B, n) rad and images
    (B, 1, 56, 80), the Jacobian and (unless given) the prediction taken in eval mode, the
    prediction with its graph, at the truth or at the minimum settle reaches with
    cfg.fixed_point_steps. pred: the network's output at the truth, when it is the eval-mode one
    (no dropout)."""
    with eval_mode(model):
        if cfg.fixed_point_steps or pred is None:
            delta = settled_shift(model.jacobian, model, angles, images, steps=cfg.fixed_point_steps,
                                  blur=cfg.fixed_point_blur)
        else:
            with torch.no_grad():
                jac = model.jacobian(angles)[1]
            delta = fixed_point_shift(jac, images - pred, blur=cfg.fixed_point_blur)
    return fixed_point_penalty(delta, math.radians(cfg.fixed_point_scale_deg)), delta


@torch.no_grad()
def evaluate_fixed_point(model: ConvDecoder, angles: torch.Tensor, images: torch.Tensor, cfg: TrainConfig,
                         batch: int = 250) -> tuple[float, list[float]]:
    """(mean penalty (rad^2), per-joint mean |delta| (deg)) of fixed_point_loss on angles (N, n)
    rad and images (N, 1, 56, 80), in eval mode."""
    pens, deltas = [], []
    for i in range(0, len(angles), batch):
        pen, delta = _fixed_point_loss(model, angles[i:i + batch], images[i:i + batch], cfg)
        pens.append(pen.item() * len(delta))
        deltas.append(delta.abs())
    return sum(pens) / len(angles), torch.rad2deg(torch.cat(deltas).mean(0)).tolist()


def plot_loss_curve(history: dict, path: Path, *, target: float | None = 0.0015) -> None:
    """history's train and test errors over the steps as a PNG at path (written atomically);
    target: a dotted line at that error (None: none)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    objective = "training objective" if history.get("test_objective") else "MSE"
    ax.semilogy(history["step"], history["train"], label=f"train, {objective} (running mean)")
    ax.semilogy(history["step"], history["test"], label="test, MSE")
    if history.get("test_objective"):
        ax.semilogy(history["step"], history["test_objective"], label="test, training objective")
    if target is not None:
        ax.axhline(target, color="grey", ls=":", label=f"target {target}")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("MSE per pixel" + (" / training objective" if history.get("test_objective") else ""))
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    if history.get("test_shift_deg"):
        right = ax.twinx()
        right.plot(history["step"], np.mean(history["test_shift_deg"], axis=1), color="C3", ls="--")
        right.set_ylabel("test fixed-point shift, mean over joints (deg)", color="C3")
    fig.tight_layout()
    atomic_figure(fig, path, dpi=120)
    plt.close(fig)


TRAIN_MEMORY_FORMAT = torch.channels_last
"""The layout of the decoder's weights in training: CPU convolutions and their backward passes run
faster channels-last (benchmarks/train_speed.py: 1.2-1.3x per step at width 1, 1.0-1.5x at width 2
on this project's 2-core CPU); the function is the same up to float rounding, and the checkpoints
load into a model of either layout."""

WIDEN_NOISE = 0.01
"""With --init of a narrower checkpoint: the relative noise on the copied units' incoming weights
(ConvDecoder.widened); on the shipped decoder it moves the output by a mean squared 1e-5, about 1 %
of its test error."""


def train(dataset_path, out_dir, cfg: TrainConfig = TrainConfig(), *, device=None, show_progress: bool = True,
          max_seconds: float | None = None, init=None) -> dict:
    """Train (or resume) in `out_dir`: last.pt (resume state), best.pt (best test checkpoint),
    history.json and loss_curve.png. `dataset_path`: one dataset, or a list of them trained on as
    one (concatenated in that order, then split). Returns the summary. `max_seconds` stops cleanly early
    (resumable). `init`: a ConvDecoder checkpoint to start from (fine-tuning; its joint
    normalisation is kept) instead of a fresh seeded initialisation; one of a smaller width whose
    multiple cfg.width is starts widened (ConvDecoder.widened), and one without Fourier bands given
    cfg.fourier_bands > 0 starts with them added (ConvDecoder.with_fourier_bands), either way
    computing the same function."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    paths = [dataset_path] if isinstance(dataset_path, (str, Path)) else list(dataset_path)
    data = load_datasets(paths)
    dataset_key = str(paths[0]) if len(paths) == 1 else [str(p) for p in paths]  # one path as before
    angles = torch.as_tensor(data["angles"])
    images = torch.as_tensor(data["images"])
    train_idx, test_idx = split_indices(len(angles), cfg.test_fraction, cfg.seed)
    xa, ya = angles[train_idx].to(device), images[train_idx].to(device)
    xt, yt = angles[test_idx].to(device), images[test_idx].to(device)

    torch.manual_seed(cfg.seed)
    if init is None:
        jmin, jmax = angles[train_idx].min(0).values, angles[train_idx].max(0).values
        model = ConvDecoder(jmin.numpy(), jmax.numpy(), dropout=cfg.dropout, width=cfg.width,
                            fourier_bands=cfg.fourier_bands).to(device)
    else:
        model = ConvDecoder.from_checkpoint(init)
        if cfg.width % model.width:
            raise ValueError(f"Expected a width that is a multiple of the init checkpoint's {init} ({model.width}); "
                             f"got width {cfg.width} (pass --width {model.width} or a multiple)")
        if cfg.width != model.width:  # the same function in a wider network, the copies told apart by noise
            model = model.widened(cfg.width // model.width, noise=WIDEN_NOISE, seed=cfg.seed)
        if cfg.fourier_bands != model.fourier_bands:
            if model.fourier_bands:
                raise ValueError(f"Expected fourier_bands {model.fourier_bands} as in the init checkpoint {init}; "
                                 f"got {cfg.fourier_bands} (a decoder's bands can be added, not changed)")
            model = model.with_fourier_bands(cfg.fourier_bands)  # the same function; the new weights start at zero
        model = model.to(device)
        model.conv_layers[8].p = cfg.dropout
    model = model.to(memory_format=TRAIN_MEMORY_FORMAT)
    init = None if init is None else str(init)
    fourier = [] if model.fourier is None else list(model.fourier.parameters())
    rest = [p for p in model.parameters() if all(p is not q for q in fourier)]
    groups = [{"params": rest}] + ([{"params": fourier, "lr": cfg.lr * cfg.fourier_lr_factor}] if fourier else [])
    opt = torch.optim.Adam(groups, lr=cfg.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_decay_every, gamma=cfg.lr_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    step, best, best_step, best_mse, elapsed = 0, float("inf"), 0, float("inf"), 0.0
    history = {"step": [], "train": [], "test": []}
    fixed_point = cfg.fixed_point_weight > 0
    weighted = cfg.coverage_weight_power > 0
    blur = loss_blur_of(cfg)
    blurred = blur is not None
    if weighted:  # the batches' weights have mean 1 over the training set; the held-out error is a weighted mean
        wa = coverage_weights(ya, cfg.coverage_weight_power)
        wa = wa / wa.mean()
        wt = coverage_weights(yt, cfg.coverage_weight_power)
    if weighted or fixed_point or blurred:
        history.update(test_objective=[])
    if fixed_point:  # the held-out penalty on up to 1000 test samples spread over the datasets
        history.update(test_shift_deg=[])
        fp_rows = torch.linspace(0, len(xt) - 1, min(1000, len(xt))).long().to(device)
    last = out / "last.pt"
    if last.is_file():
        state = torch.load(last, map_location=device, weights_only=True)
        if (_run_identity(state["config"]) != _run_identity(asdict(cfg))
                or state["dataset"] != dataset_key or state.get("init") != init):
            raise ValueError(f"Expected to resume {last} with the same config (up to {RESUME_MAY_CHANGE}), "
                             f"dataset and init; got {state['config']} / {state['dataset']} / {state.get('init')} "
                             f"there, {asdict(cfg)} / {dataset_key} / {init} now")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        gen.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        step, best, best_step, elapsed = state["step"], state["best"], state["best_step"], state["elapsed"]
        best_mse = state.get("best_mse", best)  # states written before the penalty: best was the MSE
        history = json.loads(state["history"])
        order, pos = state["order"], state["pos"]
    else:
        order, pos = torch.randperm(len(xa), generator=gen), 0

    provenance = data["provenance"] if len(paths) > 1 else data["provenance"][0]
    seeds = [p["config"]["seed"] for p in data["provenance"]]
    meta = {"dataset": dataset_key, "dataset_provenance": provenance, "train_config": asdict(cfg),
            "data_seed": seeds if len(paths) > 1 else seeds[0], "init": init}

    def save_state():
        atomic_torch_save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                           "generator": gen.get_state(), "torch_rng": torch.get_rng_state(), "step": step,
                           "best": best, "best_step": best_step, "best_mse": best_mse, "elapsed": elapsed, "config": asdict(cfg),
                           "dataset": dataset_key, "init": init, "history": json.dumps(history),
                           "order": order, "pos": pos}, last)
        atomic_text(out / "history.json", json.dumps(history))
        plot_loss_curve(history, out / "loss_curve.png")

    model.train()
    t_start = time.perf_counter() - elapsed
    running = []
    bar = tqdm(total=cfg.max_steps, initial=step, desc="training decoder", disable=not show_progress)
    stop_reason = "max_steps"
    try:
        while step < cfg.max_steps:
            if pos + cfg.batch_size > len(order):
                order, pos = torch.randperm(len(xa), generator=gen), 0
            idx = order[pos:pos + cfg.batch_size].to(device)
            pos += cfg.batch_size
            pred = model(xa[idx])
            if weighted or blurred:
                err = _per_sample_mse(pred, ya[idx], blur, cfg.loss_blur_weight)
                loss = (err * wa[idx]).mean() if weighted else err.mean()
            else:
                loss = torch.nn.functional.mse_loss(pred, ya[idx])
            if fixed_point:
                sub = idx[:cfg.fixed_point_batch]
                same = pred[:cfg.fixed_point_batch] if model.conv_layers[8].p == 0 else None  # else re-run, no dropout
                loss = loss + cfg.fixed_point_weight * _fixed_point_loss(model, xa[sub], ya[sub], cfg, same)[0]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            running.append(loss.item())
            bar.update()
            if step % cfg.eval_every == 0:
                test, objective = evaluate_terms(model, xt, yt, weights=wt if weighted else None, blur=blur,
                                                 blur_weight=cfg.loss_blur_weight)
                history["step"].append(step)
                history["train"].append(float(np.mean(running)))
                history["test"].append(test)
                running = []
                extra = {}
                if fixed_point:
                    penalty, shift = evaluate_fixed_point(model, xt[fp_rows], yt[fp_rows], cfg)
                    objective = objective + cfg.fixed_point_weight * penalty
                    history["test_shift_deg"].append(shift)
                    extra = {"test_shift_deg": shift}
                if weighted or fixed_point or blurred:
                    history["test_objective"].append(objective)
                    extra["test_objective"] = objective
                if objective < best:
                    best, best_step, best_mse = objective, step, test
                    model.save(out / "best.pt", test_mse=test, step=step, **extra, **meta)
                bar.set_postfix(test=f"{test:.5f}", best=f"{best:.5f}")
                elapsed = time.perf_counter() - t_start
                save_state()
                if step - best_step >= cfg.patience:
                    stop_reason = "test error stopped improving"
                    break
                if max_seconds is not None and elapsed >= max_seconds:
                    stop_reason = "time budget"
                    break
    finally:
        bar.close()
    elapsed = time.perf_counter() - t_start
    summary = {"best_test_mse": best_mse, **({"best_test_objective": best} if fixed_point or weighted or blurred else {}),
               "best_step": best_step, "steps": step, "seconds": elapsed,
               "stop_reason": stop_reason, "device": str(device), "threads": torch.get_num_threads()}
    atomic_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary
