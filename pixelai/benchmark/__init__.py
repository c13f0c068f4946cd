"""The paper's benchmark: trial sets, perception and action runs, metrics, reports."""

from .metrics import PAPER_TABLE2, SUCCESS_DEG
from .params import benchmark_params
from .run import BenchmarkConfig, load_results, run_benchmark, summarise
from .trials import TrialConfig, TrialSet, build_trial_set, load_or_build

__all__ = ["PAPER_TABLE2", "SUCCESS_DEG", "BenchmarkConfig", "TrialConfig", "TrialSet", "benchmark_params",
           "build_trial_set", "load_or_build", "load_results", "run_benchmark", "summarise"]
