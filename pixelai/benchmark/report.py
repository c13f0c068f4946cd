"""Write a results directory's per-trial CSV, summary (JSON + Markdown) and plots."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from ..constants import JOINT_NAMES
from .metrics import PAPER_TABLE2, SUCCESS_DEG, abs_error_deg, curve_stats, trial_success
from ..atomic_io import atomic_figure, atomic_text
from .run import BenchmarkConfig, iter_results, load_results, summarise
from .trials import TrialConfig

SHORT = ("ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll")


def _csv(out: Path, cfg: BenchmarkConfig) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["model", "task", "level", "trial", "core", *[f"start_{j}" for j in JOINT_NAMES],
                *[f"true_{j}" for j in JOINT_NAMES], *[f"mu_{j}" for j in JOINT_NAMES],
                *[f"q_{j}" for j in JOINT_NAMES], *[f"abs_err_deg_{j}" for j in JOINT_NAMES],
                "steps", "failed", "success"])
    for name, task, level, r in iter_results(out, cfg):
        final = r["mu"] if task == "perception" else r["q"]
        err = abs_error_deg(final, r["truth"])
        q = r.get("q", np.full_like(r["mu"], np.nan))
        success = trial_success(final, r["truth"], r["failed"]) if task == "action" else None
        for i in range(len(r["rows"])):
            w.writerow([name, task, level, int(r["rows"][i]), int(r["target"][i]),
                        *np.round(r["start"][i], 6), *np.round(r["truth"][i], 6), *np.round(r["mu"][i], 6),
                        *np.round(q[i], 6), *np.round(err[i], 4), int(r["steps"][i]), int(r["failed"][i]),
                        "" if success is None else int(success[i])])
    atomic_text(out / "trials.csv", buf.getvalue())


def _fmt(stat) -> str:
    return f"{stat['mean']:.3f} ± {stat['std']:.3f}"


def _reduced(config: dict) -> str:
    """How a run's configuration falls short of the full benchmark ('' when it does not)."""
    parts = [f"{config['trials'][key]} {label} (full: {getattr(TrialConfig, key)})"
             for key, label in (("n_cores", "cores"), ("tests_per_core", "tests per core"))
             if config["trials"][key] < getattr(TrialConfig, key)]
    parts += [f"at most {config[key]} {key.split('_')[0]} steps (full: {getattr(BenchmarkConfig, key)})"
              for key in ("perception_steps", "action_steps") if config[key] < getattr(BenchmarkConfig, key)]
    return ", ".join(parts)


def markdown(summary: dict) -> str:
    lines = ["# PixelAI benchmark", ""]
    prov = summary["provenance"]
    resumed = "".join(f", resumed at `{c[:12]}`" for c in prov.get("resumed_commits", []))
    dirty = " with uncommitted changes" if prov.get("uncommitted_changes") else ""
    if not dirty and any(r.get("uncommitted_changes") for r in prov.get("resumes", [])):
        dirty = ", resumed with uncommitted changes"
    lines += [f"commit `{prov['commit'][:12]}`{dirty}{resumed}, seed {prov['seed']}, {prov['machine']}, "
              f"{prov['cpu_count']} CPUs, torch {prov['torch']}", ""]
    reduced = _reduced(prov["config"])
    if reduced:
        lines += [f"**A reduced run** ({reduced}): its figures are not comparable with the paper's or the "
                  "full benchmark's.", ""]
    res = summary["results"]
    perception = [(m, lvl, s) for m, t in res.items() for lvl, s in t.get("perception", {}).items()]
    if perception:
        lines += ["## Perception: mean absolute joint error after inference (deg)", "",
                  "| model | level | " + " | ".join(SHORT) + " | trials | median steps | time (s) |",
                  "|---|---|" + "---|" * len(SHORT) + "---|---|---|"]
        for lvl in sorted({int(lvl) for _, lvl, _ in perception}):
            paper = PAPER_TABLE2[lvl]
            lines.append(f"| paper (Gazebo) | {lvl} | " + " | ".join(f"{m:.3f} ± {s:.3f}" for m, s in paper)
                         + " | 500 | | |")
            for m, l2, s in perception:
                if int(l2) == lvl:
                    cells = " | ".join(_fmt(s["mae_deg"][j]) for j in JOINT_NAMES)
                    lines.append(f"| {m} | {lvl} | {cells} | {s['trials']} | {s['steps_median']:.0f} | "
                                 f"{s['seconds']:.0f} |")
        lines.append("")
        lines += [f"- {m}, level {lvl}: multi-start perception, {s['multi_start']['starts']} starts; "
                  f"{s['multi_start']['kept_another_start']:.1%} of the trials kept another start than the test "
                  f"pose; median steps of all the starts {s['multi_start']['steps_all_median']:.0f}"
                  for m, lvl, s in perception if "multi_start" in s]
        lines += [""] if any("multi_start" in s for _, _, s in perception) else []
    action = [(m, lvl, s) for m, t in res.items() for lvl, s in t.get("action", {}).items()]
    if action:
        lines += [f"## Action: final joint error to the goal (deg) and success (all joints within {SUCCESS_DEG:g} deg)", "",
                  "| model | level | " + " | ".join(SHORT) + " | success | trials | median steps | time (s) |",
                  "|---|---|" + "---|" * len(SHORT) + "---|---|---|---|"]
        for m, lvl, s in sorted(action, key=lambda x: (int(x[1]), x[0])):
            cells = " | ".join(_fmt(s["goal_error_deg"][j]) for j in JOINT_NAMES)
            lines.append(f"| {m} | {lvl} | {cells} | {s['success_rate']:.1%} | {s['trials']} | "
                         f"{s['steps_median']:.0f} | {s['seconds']:.0f} |")
        lines.append("")
        inferred = [(m, lvl, s) for m, lvl, s in action if "goal_inference_error_deg" in s]
        lines += [f"- {m}, level {lvl}: the goal inferred from the goal image by perception first"
                  + _goal_starts(s.get("goal_inference")) + ", its mean "
                  "absolute error " + " / ".join(f"{s['goal_inference_error_deg'][j]['mean']:.3f}" for j in JOINT_NAMES)
                  + " deg" + _goal_breakdown(s.get("goal_inference")) for m, lvl, s in inferred]
        lines += [""] if inferred else []
    return "\n".join(lines)


def _goal_starts(g: dict | None) -> str:
    if g is None or "starts" not in g:  # summaries written before they recorded it
        return ""
    return f" ({g['starts']} start{'s' if g['starts'] > 1 else ''})"


def _goal_breakdown(g: dict | None) -> str:
    if g is None:  # summaries written before it existed
        return ""
    return (f"; {g['near']} trials had an estimate within {g['near_deg']:g} deg of the goal on every joint, "
            f"{g['near_succeeded']} of them succeed; {g['failures_far_estimate']} of the {g['failures']} failures "
            "had one farther off")


def _plots(out: Path, cfg: BenchmarkConfig, trials) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    colours = {1: "tab:blue", 2: "tab:orange", 3: "tab:green"}
    for task in cfg.tasks:
        keys = ["visual_error", "joint_error"]
        titles = ["visual prediction error (MSE)", "L2 norm of joint error (deg)"]
        if task == "action":  # what the action descends (chunks recorded before it lack it: an empty panel)
            keys.insert(1, "goal_error")
            titles.insert(1, "observed error to the goal (MSE)")
        fig, axes = plt.subplots(len(cfg.models), len(keys), figsize=(5.5 * len(keys), 3.6 * len(cfg.models)),
                                 squeeze=False)
        for row, name in enumerate(cfg.models):
            for col, (key, title) in enumerate(zip(keys, titles)):
                ax = axes[row, col]
                for level in cfg.levels:
                    r = load_results(out, name, task, level)
                    if r is None or key not in r:
                        continue
                    st = curve_stats(r[key])
                    if not st["mean"]:
                        continue
                    t = np.arange(1, len(st["mean"]) + 1)
                    ax.plot(t, st["mean"], color=colours[level], label=f"level {level}")
                    ax.fill_between(t, st["p25"], st["p75"], color=colours[level], alpha=0.2)
                ax.set_xscale("log")
                ax.set_yscale("log")
                ax.set_xlabel("step")
                ax.set_title(f"{name}, {task}: {title}", fontsize=10)
                ax.grid(alpha=0.3)
                if ax.lines:
                    ax.legend(fontsize=8)
        fig.tight_layout()
        atomic_figure(fig, plots / f"{task}_curves.png", dpi=100)
        plt.close(fig)
    _examples(out, cfg, trials, plots, plt)


def _examples(out, cfg, trials, plots, plt) -> None:
    """Observed image, prediction at the start and at the end, for a few perception trials."""
    import torch

    from ..registry import load_forward_model

    if "perception" not in cfg.tasks:
        return
    picks = [(lvl, 0) for lvl in cfg.levels]
    fig, axes = plt.subplots(len(picks) * len(cfg.models), 3, figsize=(7.5, 1.9 * len(picks) * len(cfg.models)),
                             squeeze=False)
    row = 0
    for name in cfg.models:
        model = load_forward_model(name, **cfg.options_for(name)).eval()
        for lvl, i in picks:
            r = load_results(out, name, "perception", lvl)
            if r is None:
                continue
            with torch.no_grad():
                start = model(torch.as_tensor(r["start"][i:i + 1], dtype=torch.float32))[0, 0].numpy()
                end = model(torch.as_tensor(np.nan_to_num(r["mu"][i:i + 1]), dtype=torch.float32))[0, 0].numpy()
            err = abs_error_deg(r["mu"][i], r["truth"][i])
            for col, (img, title) in enumerate([(trials.core_images[r["target"][i], 0], "observed"),
                                                (start, "g(mu) at start"),
                                                (end, f"g(mu) at end, max err {np.nanmax(err):.2f} deg")]):
                ax = axes[row, col]
                ax.imshow(img, cmap="gray", vmin=0, vmax=1)
                ax.set_xticks([])
                ax.set_yticks([])
                ax.set_title(f"{name} L{lvl}: {title}" if col == 0 else title, fontsize=7)
            row += 1
    fig.tight_layout()
    atomic_figure(fig, plots / "perception_examples.png", dpi=100)
    plt.close(fig)


def write_report(out: Path, cfg: BenchmarkConfig, trials) -> dict:
    summary = summarise(out, cfg)
    atomic_text(out / "summary.json", json.dumps(summary, indent=2))
    atomic_text(out / "summary.md", markdown(summary))
    _csv(out, cfg)
    _plots(out, cfg, trials)
    return summary
