"""Train the ShadingNet of the shaded silhouette model on the world's views; resumable, seeded.

The silhouette model renders every training pose once (its images do not change while the net
trains); then Adam fits the net's correction, image = silhouette + correction, to the views by
mean squared error, with a cosine learning-rate decay over `max_steps`. The held-out views are a
seeded share of the data; the checkpoint with the lowest held-out MSE is best.pt.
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

from pixelai.atomic_io import atomic_text
from pixelai.conv_decoder import atomic_torch_save
from pixelai.data import load_datasets
from pixelai.number_checks import check_number_fields
from pixelai.training import plot_loss_curve, split_indices

from .learned_shading import ShadedSilhouetteModel, ShadingConfig, ShadingNet, default_joint_range
from .silhouette_model import SilhouetteModel


@dataclass(frozen=True)
class ShadingTrainConfig:
    """lr: Adam's at the start, decaying as a cosine to 0 at max_steps; eval_every (steps):
    between held-out evaluations and saves, on up to `eval_views` of the held-out views."""

    lr: float = 1e-3
    batch_size: int = 64
    max_steps: int = 4000
    eval_every: int = 250
    test_fraction: float = 0.05
    eval_views: int = 2000
    seed: int = 0
    threads: int | None = None
    channels: int = 16
    dilations: tuple[int, ...] = (1, 2, 4, 8, 1, 2)

    def __post_init__(self):
        check_number_fields(self)
        object.__setattr__(self, "dilations", tuple(self.dilations))
        for name in ("batch_size", "max_steps", "eval_every", "eval_views"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"Expected {name} an int >= 1; got {value!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"Expected a finite lr > 0; got {self.lr!r}")
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"Expected test_fraction in (0, 1); got {self.test_fraction!r}")
        ShadingConfig(self.channels, self.dilations)  # validates them

    def lr_at(self, step: int) -> float:
        return 0.5 * self.lr * (1.0 + math.cos(math.pi * min(step, self.max_steps) / self.max_steps))


RESUME_MAY_CHANGE = ("threads",)


def _run_identity(config: dict) -> dict:
    """The settings a resumed run must share with the saved one (tuples as the lists torch.load gives)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in config.items() if k not in RESUME_MAY_CHANGE}


@torch.no_grad()
def render_bases(silhouette: SilhouetteModel, angles: torch.Tensor, *, batch: int = 1000,
                 show_progress: bool = False) -> torch.Tensor:
    """The silhouette's images (N, 1, H, W) float32 at angles (N, n) rad."""
    parts = [silhouette(angles[i:i + batch]) for i in
             tqdm(range(0, len(angles), batch), desc="silhouette images", disable=not show_progress)]
    return torch.cat(parts)


@torch.no_grad()
def held_out_mse(net: ShadingNet, bases: torch.Tensor, angles: torch.Tensor, images: torch.Tensor,
                 batch: int = 250) -> float:
    """Mean squared error per pixel of clamp(base + net) against images (N, 1, H, W) in [0, 1]."""
    was = net.training
    net.eval()
    total = 0.0
    for i in range(0, len(angles), batch):
        b = bases[i:i + batch]
        pred = (b + net(b, angles[i:i + batch])).clamp(0.0, 1.0)
        total += (pred - images[i:i + batch]).square().mean((1, 2, 3)).sum().item()
    net.train(was)
    return total / len(angles)


def train_shading(dataset_paths, out_dir, cfg: ShadingTrainConfig = ShadingTrainConfig(), *, device=None,
                  show_progress: bool = True, max_seconds: float | None = None) -> dict:
    """Train (or resume) in `out_dir`: last.pt (resume state), best.pt (the best held-out
    checkpoint, for ShadedSilhouetteModel.from_checkpoint), history.json, loss_curve.png and
    summary.json. `max_seconds` stops cleanly after the evaluation that passes it (resumable)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    paths = [dataset_paths] if isinstance(dataset_paths, (str, Path)) else list(dataset_paths)
    data = load_datasets(paths)
    dataset_key = [str(p) for p in paths]
    silhouette = SilhouetteModel().to(device)
    angles = torch.as_tensor(data["angles"], dtype=torch.float32).to(device)
    images = torch.as_tensor(data["images"]).to(device)
    if images.shape[1:] != (1, *silhouette.image_shape):
        raise ValueError(f"Expected views of shape (1, {silhouette.image_shape}); got {tuple(images.shape[1:])}")
    bases = render_bases(silhouette, angles, show_progress=show_progress)
    train_idx, test_idx = split_indices(len(angles), cfg.test_fraction, cfg.seed)
    test_idx = test_idx[np.linspace(0, len(test_idx) - 1, min(cfg.eval_views, len(test_idx))).round().astype(int)]
    test_idx = torch.as_tensor(test_idx, device=device)
    xt, bt, yt = angles[test_idx], bases[test_idx], images[test_idx]
    train_idx = torch.as_tensor(train_idx)

    torch.manual_seed(cfg.seed)
    net = ShadingNet(*default_joint_range(silhouette.joint_names), joint_names=silhouette.joint_names,
                     config=ShadingConfig(cfg.channels, cfg.dilations)).to(device)
    model = ShadedSilhouetteModel(net, silhouette=silhouette)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    step, best, best_step, elapsed = 0, float("inf"), 0, 0.0
    history = {"step": [], "train": [], "test": []}
    last = out / "last.pt"
    if last.is_file():
        state = torch.load(last, map_location=device, weights_only=True)
        if _run_identity(state["config"]) != _run_identity(asdict(cfg)) or state["dataset"] != dataset_key:
            raise ValueError(f"Expected to resume {last} with the same config (up to {RESUME_MAY_CHANGE}) and datasets; "
                             f"got {state['config']} / {state['dataset']} there, {asdict(cfg)} / {dataset_key} now "
                             "(use another --out for a new run)")
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        step, best, best_step, elapsed = state["step"], state["best"], state["best_step"], state["elapsed"]
        history = json.loads(state["history"])
    else:
        history["step"].append(0)
        history["train"].append(float("nan"))
        history["test"].append(held_out_mse(net, bt, xt, yt))  # the silhouette alone

    meta = {"datasets": dataset_key, "dataset_provenance": data["provenance"], "train_config": asdict(cfg),
            "data_seed": [p["config"]["seed"] for p in data["provenance"]]}

    def save_state():
        atomic_torch_save({"model": net.state_dict(), "optimizer": opt.state_dict(), "generator": gen.get_state(),
                           "step": step, "best": best, "best_step": best_step, "elapsed": elapsed,
                           "config": asdict(cfg), "dataset": dataset_key, "history": json.dumps(history)}, last)
        atomic_text(out / "history.json", json.dumps(history))
        plot_loss_curve(history, out / "loss_curve.png", target=None)

    net.train()
    t_start = time.perf_counter() - elapsed
    running = []
    stop_reason = "max_steps"
    bar = tqdm(total=cfg.max_steps, initial=step, desc="training shading", disable=not show_progress)
    try:
        while step < cfg.max_steps:
            for group in opt.param_groups:
                group["lr"] = cfg.lr_at(step)
            idx = train_idx[torch.randint(len(train_idx), (cfg.batch_size,), generator=gen)].to(device)
            base = bases[idx]
            pred = base + net(base, angles[idx])
            loss = torch.nn.functional.mse_loss(pred, images[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            running.append(loss.item())
            bar.update()
            if step % cfg.eval_every == 0 or step == cfg.max_steps:
                test = held_out_mse(net, bt, xt, yt)
                history["step"].append(step)
                history["train"].append(float(np.mean(running)))
                history["test"].append(test)
                running = []
                if test < best:
                    best, best_step = test, step
                    model.save(out / "best.pt", test_mse=test, step=step, **meta)
                bar.set_postfix(test=f"{test:.6f}", best=f"{best:.6f}")
                elapsed = time.perf_counter() - t_start
                save_state()
                if max_seconds is not None and elapsed >= max_seconds:
                    stop_reason = "time budget"
                    break
    finally:
        bar.close()
    summary = {"best_test_mse": best, "best_step": best_step, "silhouette_test_mse": history["test"][0],
               "steps": step, "seconds": time.perf_counter() - t_start, "stop_reason": stop_reason,
               "device": str(device), "threads": torch.get_num_threads()}
    atomic_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary
