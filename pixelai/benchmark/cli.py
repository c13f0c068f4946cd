"""Command line of the benchmark: `pixelai benchmark` and `python experiments/compare_models.py`."""

from __future__ import annotations

import argparse
import os
import re
import time
from pathlib import Path

QUICK = dict(cores=4, tests_per_core=2, perception_steps=400, action_steps=300)


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--quick", action="store_true",
                    help=f"a short run ({QUICK['cores']} cores x {QUICK['tests_per_core']} tests, "
                         f"{QUICK['perception_steps']} perception / {QUICK['action_steps']} action steps) "
                         "unless those options are given")
    ap.add_argument("--out", type=Path, default=None,
                    help="results directory; rerun with the same one to resume (default: results/<date-time>)")
    ap.add_argument("--models", nargs="+", default=["decoder", "silhouette"],
                    help="forward models by registry name (default: %(default)s)")
    ap.add_argument("--tasks", nargs="+", default=["perception", "action"], choices=["perception", "action"],
                    help="what to run (default: both)")
    ap.add_argument("--levels", nargs="+", type=int, default=[1, 2, 3], choices=[1, 2, 3],
                    help="benchmark levels (default: all)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the trial set and of the camera noise (default: %(default)s)")
    ap.add_argument("--cores", type=int, default=None, help="number of cores (default 50; --quick: 4)")
    ap.add_argument("--tests-per-core", type=int, default=None, help="tests per core and level (default 10; --quick: 2)")
    ap.add_argument("--perception-steps", type=int, default=None, help="perception steps (default 5000; --quick: 400)")
    ap.add_argument("--action-steps", type=int, default=None, help="action steps (default 1500; --quick: 300)")
    ap.add_argument("--method", choices=["newton", "gradient"], default="newton",
                    help="belief and action updates: the project's Laplace-Newton steps (default) or the "
                         "paper's gradient steps (Algorithm 1)")
    ap.add_argument("--jacobian-tol", type=float, default=0.0,
                    help="action with --method newton: reuse a trial's Jacobian until its belief has moved "
                         "this far (rad, max over joints); 0: a fresh Jacobian every step (default: %(default)s)")
    ap.add_argument("--action-error", choices=("goal", "prediction"), default="goal",
                    help="what the action descends: the observation's error to the goal image (the project's "
                         "default) or the paper's prediction error x - g(mu) (see ActiveInferenceAgent)")
    ap.add_argument("--action-ridge", type=float, default=0.0,
                    help="action with --method newton: ridge on the action's Newton metric, a fraction of its "
                         "mean diagonal (see ActiveInferenceAgent; default: %(default)s)")
    ap.add_argument("--action-trust-window", type=int, default=None,
                    help="action with --method newton and --action-error goal: adapt each trial's action ridge "
                         "every this many steps to how well the observed error to the goal fell against the "
                         "model's prediction (see ActiveInferenceAgent); 0: off (default: 10 with newton and "
                         "goal, else 0)")
    ap.add_argument("--action-blur", type=float, default=0.0,
                    help="action with --action-error goal: the std (pixels) of the Gaussian low-pass through "
                         "which the action sees its error to the goal (see ActiveInferenceAgent); 0: off "
                         "(default: %(default)s)")
    ap.add_argument("--action-blur-when-still", type=int, default=0,
                    help="with --action-blur: a trial acts on the unblurred error until it has sent no command for "
                         "this many steps in a row, then on the blurred one (see ActiveInferenceAgent); 0: "
                         "blurred throughout (default: %(default)s)")
    ap.add_argument("--action-blur-above", type=float, default=0.0,
                    help="with --action-blur-when-still: only a still trial whose observed error to the goal (mean "
                         "squared, unblurred) is at least this switches (default: %(default)s)")
    ap.add_argument("--action-limit-tol", type=float, default=None,
                    help="action with --method newton and --action-error goal: hold out of the action's Newton "
                         "solve each joint within this (rad) of a joint limit that it would push past it (see "
                         "ActiveInferenceAgent); 0: off (default: 0.002 with newton and goal, else 0)")
    ap.add_argument("--efference-copy", choices=("on", "off"), default=None,
                    help="action: the belief also moves by the velocity command sent (the paper's first-order "
                         "belief dynamics, mu' = the command; see ActiveInferenceAgent) (default: on with "
                         "--method newton and --action-error goal, else off: the paper's mu' = 0; only with "
                         "--action-error goal)")
    ap.add_argument("--action-reperceive", type=int, default=None, metavar="STEPS",
                    help="action: a trial whose agent has sent no command for this many steps re-estimates its "
                         "belief from the current frame by perception alone (Newton, with the model's perception "
                         "blur; see ActiveInferenceAgent's reperceive_when_still); below --action-patience; 0: off "
                         "(default: two thirds of --action-patience, 20 steps, with --method newton and "
                         "--action-error goal, else 0)")
    ap.add_argument("--perception-blur", nargs="+", default=None, metavar="PIXELS|MODEL=PIXELS",
                    help="the std (pixels) of the Gaussian low-pass through which perception sees its prediction "
                         "error (see pixelai.perceive's error_blur): one value for every model, or MODEL=PIXELS "
                         "pairs (0: off; default: decoder=2 and ensemble=2, the others off)")
    ap.add_argument("--perception-coarse-blur", nargs="+", default=None, metavar="PIXELS|MODEL=PIXELS",
                    help="coarse to fine: perception first settles through a low-pass of this std (pixels), then "
                         "through --perception-blur's; one value for every model or MODEL=PIXELS pairs (0: off; "
                         "default: shaded=2, the others off)")
    ap.add_argument("--perception-robust-scale", nargs="+", default=None, metavar="C|MODEL=C",
                    help="perception's Cauchy pixel likelihood (an extension, pixelai.robust_likelihood; --method "
                         "newton): pixels whose prediction error is well above C (image intensity, e.g. 0.3) stop "
                         "pulling the belief (a fusion: of its weighted channels); one value for every model or "
                         "MODEL=C pairs (0: off; default: off, the paper's Gaussian)")
    ap.add_argument("--perception-starts", type=per_level_count, default=1, metavar="K",
                    help="multi-start perception (an extension, pixelai.multi_start): each trial also starts from "
                         "K - 1 poses screened from --perception-candidates poses of the authors' Gaussian, and "
                         "keeps the start of lowest final visual error; 1: the test pose alone, the paper; "
                         "K1,K2,K3: one K per level, e.g. 1,1,4 (default: %(default)s)")
    ap.add_argument("--perception-candidates", type=int, default=1000, metavar="C",
                    help="with --perception-starts: the poses screened, drawn from a stream of --seed "
                         "(default: %(default)s)")
    ap.add_argument("--perception-start-separation", type=float, default=0.2, metavar="RAD",
                    help="with --perception-starts: the least distance (rad, max over the joints) of each extra "
                         "start from the test pose and from the others (default: %(default)s)")
    ap.add_argument("--perception-start-spread", type=float, default=0.0, metavar="RAD",
                    help="with --perception-starts: draw the --perception-candidates poses around each trial's own "
                         "start, N(start, RAD^2), instead of from the authors' Gaussian: a local search for levels "
                         "1 and 2 (default: 0, the Gaussian)")
    ap.add_argument("--action-goal-inference", type=per_level_count, default=0, metavar="K",
                    help="action (an extension): each trial first infers the goal's joint angles from the goal image "
                         "by perception with K starts (multi-start when K > 1, as --perception-starts) and drives "
                         "the arm there in joint space until its belief is within --action-goal-tol, then on the "
                         "goal image's error; 0: off; K1,K2,K3: one K per level, e.g. 1,1,4 (default: %(default)s)")
    ap.add_argument("--action-goal-tol", type=float, default=0.05, metavar="RAD",
                    help="with --action-goal-inference: how near (rad, max over the joints) the belief comes to the "
                         "inferred goal before the goal image's error takes over (default: %(default)s)")
    ap.add_argument("--action-patience", type=int, default=30,
                    help="stop an action trial once its arm has been still this many steps (default: %(default)s)")
    ap.add_argument("--action-stall-window", type=int, default=0,
                    help="also stop an action trial once its observed error to the goal has not fallen by "
                         "--action-stall-tol for this many steps (see pixelai.benchmark.stopping); 0: off "
                         "(default: %(default)s)")
    ap.add_argument("--action-stall-tol", type=float, default=0.02,
                    help="the relative fall of the goal error that counts for --action-stall-window "
                         "(default: %(default)s)")
    ap.add_argument("--noise-streams", choices=("trial", "chunk"), default="trial",
                    help="the action's camera noise: a stream per trial (default) or per chunk (as runs recorded "
                         "before per-trial streams)")
    ap.add_argument("--no-early-exit", action="store_true", help="run every step of every trial")
    ap.add_argument("--chunk", type=int, default=100, help="trials per resumable chunk (default: %(default)s)")
    ap.add_argument("--min-start-coverage", type=float, default=0.025,
                    help="a level-1 or level-2 test whose start shows the arm on less than this share of the view "
                         "is drawn again, as the authors' released experiments restarted such trials; 0: off, the "
                         "trial sets of runs before this option (default: %(default)s)")
    ap.add_argument("--noise-std", type=float, default=0.007, help="camera pixel noise std on [0, 1] (default: %(default)s)")
    ap.add_argument("--device", default="cpu", help="torch device for the models, e.g. cpu or cuda (default: %(default)s)")
    ap.add_argument("--model-option", action="append", default=[], metavar="MODEL:KEY=VALUE",
                    help="a string option for load_forward_model of one model, repeatable, e.g. "
                         "decoder:path=runs/mine/best.pt to benchmark another decoder checkpoint")
    ap.add_argument("--workers", type=int, default=1,
                    help="processes the chunks run in, side by side (e.g. the number of CPU cores); the "
                         "results do not depend on it (default: %(default)s)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")


def per_level_count(text: str) -> int | tuple[int, ...]:
    """An argparse type: "K" (every level) or "K1,K2,K3" (one per level) as an int or a tuple."""
    if not re.fullmatch(r"-?\d+(,-?\d+)*", text):
        raise argparse.ArgumentTypeError(f"Expected K or K1,K2,K3 (ints, one per level); got {text!r}")
    values = tuple(int(part) for part in text.split(","))
    return values[0] if len(values) == 1 else values


def parse_model_options(texts, models) -> list[tuple[str, str, str]]:
    """(model, key, value) of each --model-option text MODEL:KEY=VALUE, MODEL among `models`."""
    options = []
    for text in texts:
        model, sep, rest = text.partition(":")
        key, eq, value = rest.partition("=")
        if not (sep and eq and key) or model not in models:
            raise SystemExit(f"Expected --model-option MODEL:KEY=VALUE with MODEL among {list(models)}; got {text!r}")
        options.append((model, key, value))
    return options


def config_from_args(args):
    from ..registry import available_forward_models
    from .run import BenchmarkConfig
    from .trials import TrialConfig

    unknown = sorted(set(args.models) - set(available_forward_models()))
    if unknown:
        raise SystemExit(f"Expected model names from {available_forward_models()}; got {unknown}")

    options = parse_model_options(args.model_option, args.models)

    def per_model(values, flag, unit="PIXELS"):
        if values is None:
            return None
        try:
            if len(values) == 1 and "=" not in values[0]:
                return float(values[0])
            if all("=" in text for text in values):
                return tuple((m, float(v)) for m, v in (text.split("=", 1) for text in values))
        except ValueError:
            pass
        raise SystemExit(f"Expected {flag} {unit} or MODEL={unit} pairs; got {values}")

    blur = per_model(args.perception_blur, "--perception-blur")
    coarse = per_model(args.perception_coarse_blur, "--perception-coarse-blur")
    robust = per_model(args.perception_robust_scale, "--perception-robust-scale", "C")

    def pick(value, key, full):
        return value if value is not None else (QUICK[key] if args.quick else full)

    trials = TrialConfig(n_cores=pick(args.cores, "cores", 50), tests_per_core=pick(args.tests_per_core, "tests_per_core", 10),
                         seed=args.seed, noise_std=args.noise_std, min_start_coverage=args.min_start_coverage)
    return BenchmarkConfig(models=tuple(args.models), tasks=tuple(args.tasks), levels=tuple(args.levels), trials=trials,
                           perception_steps=pick(args.perception_steps, "perception_steps", 5000),
                           action_steps=pick(args.action_steps, "action_steps", 1500),
                           early_exit=not args.no_early_exit, method=args.method,
                           chunk=args.chunk, device=args.device, jacobian_tol=args.jacobian_tol,
                           action_error=args.action_error, action_ridge=args.action_ridge,
                           action_trust_window=args.action_trust_window, action_blur=args.action_blur,
                           action_blur_when_still=args.action_blur_when_still, action_blur_above=args.action_blur_above,
                           action_limit_tol=args.action_limit_tol,
                           efference_copy=None if args.efference_copy is None else args.efference_copy == "on",
                           action_reperceive=args.action_reperceive,
                           perception_blur=blur, perception_coarse_blur=coarse, perception_robust_scale=robust,
                           perception_starts=args.perception_starts, perception_candidates=args.perception_candidates,
                           perception_start_separation=args.perception_start_separation,
                           perception_start_spread=args.perception_start_spread,
                           action_goal_inference=args.action_goal_inference, action_goal_tol=args.action_goal_tol,
                           action_patience=args.action_patience,
                           action_stall_window=args.action_stall_window, action_stall_tol=args.action_stall_tol,
                           noise_streams=args.noise_streams,
                           model_options=tuple(options))


def run_from_args(args) -> int:
    from .run import run_benchmark

    try:
        cfg = config_from_args(args)
    except ValueError as err:  # a setting out of range: its message, not a traceback
        raise SystemExit(f"error: {err}") from None
    out = args.out or Path("results") / time.strftime("%Y%m%d-%H%M%S")
    if args.workers < 1:
        raise SystemExit(f"Expected --workers >= 1; got {args.workers}")
    t0 = time.perf_counter()
    try:
        run_benchmark(out, cfg, show_progress=not args.quiet, workers=args.workers)
    except ValueError as err:  # a model that does not load, a resume of another configuration
        if os.environ.get("PIXELAI_TRACEBACK") == "1":
            raise
        raise SystemExit(f"error: {err}") from None
    print((out / "summary.md").read_text())
    print(f"results in {out} (summary.md, summary.json, trials.csv, plots/); this run took "
          f"{(time.perf_counter() - t0) / 60:.1f} min with {args.workers} worker(s)")
    return 0


def add_benchmark_parser(sub) -> None:
    b = sub.add_parser("benchmark", help="run the paper's benchmark for one or more forward models",
                       description="The paper's benchmark (3 levels, perception and action) for the chosen models "
                                   "on the same trials; writes a results directory with tables and plots.")
    add_arguments(b)
    b.set_defaults(func=run_from_args)
