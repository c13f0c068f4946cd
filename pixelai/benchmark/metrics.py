"""Benchmark metrics: the paper's Table 2 layout, success rates, convergence, curves."""

from __future__ import annotations

import numpy as np

from ..constants import JOINT_NAMES

PAPER_TABLE2 = {  # perception, simulated NAO, mean absolute error (deg): (mean, std) per joint
    1: ((0.259, 0.343), (0.333, 0.408), (0.848, 0.956), (0.940, 1.061)),
    2: ((0.387, 0.711), (0.617, 0.978), (1.185, 1.475), (1.567, 2.184)),
    3: ((5.316, 11.057), (5.609, 7.679), (17.64, 26.08), (12.25, 15.41)),
}
SUCCESS_DEG = 2.0
"""An action trial succeeds when every joint ends within this many degrees of the goal."""


def abs_error_deg(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 4) absolute joint errors in degrees; NaN rows for failed trials stay NaN."""
    return np.degrees(np.abs(np.asarray(estimate) - np.asarray(truth)))


def per_joint(err_deg: np.ndarray) -> dict:
    ok = ~np.isnan(err_deg).any(axis=1)
    e = err_deg[ok]
    return {name: {"mean": float(e[:, j].mean()) if len(e) else float("nan"),
                   "std": float(e[:, j].std()) if len(e) else float("nan")} for j, name in enumerate(JOINT_NAMES)}


def curve_stats(curves: np.ndarray) -> dict:
    """(T, N) -> mean, 25th and 75th percentile per step (lists), over trials that did not fail."""
    c = curves[:, ~np.isnan(curves).any(axis=0)] if curves.size else curves
    if c.shape[1] == 0:
        return {"mean": [], "p25": [], "p75": []}
    return {"mean": c.mean(1).tolist(), "p25": np.percentile(c, 25, axis=1).tolist(),
            "p75": np.percentile(c, 75, axis=1).tolist()}


def summarise_perception(mu: np.ndarray, truth: np.ndarray, steps: np.ndarray, failed: np.ndarray) -> dict:
    err = abs_error_deg(mu, truth)
    return {"trials": int(len(mu)), "failed": int(failed.sum()), "mae_deg": per_joint(err),
            "mean_mae_deg": float(np.nanmean(err)),
            "within_1deg": float(np.mean(np.all(err < 1.0, axis=1))),
            "steps_median": float(np.median(steps)), "steps_mean": float(np.mean(steps))}


def trial_success(q: np.ndarray, goal: np.ndarray, failed: np.ndarray) -> np.ndarray:
    """(N,) bool: the arm ended with every joint within SUCCESS_DEG of the goal, the trial not failed."""
    return np.all(abs_error_deg(q, goal) < SUCCESS_DEG, axis=1) & ~np.asarray(failed, dtype=bool)


def summarise_action(q: np.ndarray, mu: np.ndarray, goal: np.ndarray, steps: np.ndarray, failed: np.ndarray) -> dict:
    q_err = abs_error_deg(q, goal)
    success = trial_success(q, goal, failed)
    return {"trials": int(len(q)), "failed": int(failed.sum()), "goal_error_deg": per_joint(q_err),
            "belief_error_deg": per_joint(abs_error_deg(mu, goal)),
            "mean_goal_error_deg": float(np.nanmean(q_err)),
            "success_rate": float(success.mean()), "steps_median": float(np.median(steps)),
            "steps_mean": float(np.mean(steps))}


GOAL_NEAR_DEG = 5.0
"""An inferred goal is near when every joint of it lies within this many degrees of the true goal."""


def summarise_goal_inference(goal_mu: np.ndarray, q: np.ndarray, goal: np.ndarray, failed: np.ndarray) -> dict:
    """How the action's inferred goal (N, 4) rad bears on its success: the trials whose estimate is
    near (GOAL_NEAR_DEG), how many of them succeed, and how many failures had an estimate farther off."""
    near = np.all(abs_error_deg(goal_mu, goal) <= GOAL_NEAR_DEG, axis=1)
    success = trial_success(q, goal, failed)
    return {"near_deg": GOAL_NEAR_DEG, "near": int(near.sum()), "near_succeeded": int((near & success).sum()),
            "failures": int((~success).sum()), "failures_far_estimate": int((~success & ~near).sum())}
