"""When a closed-loop action trial stops before its last step: from what the agent sees.

Two rules, either of which stops a trial once it has run `min_steps`:
- still: the arm has not moved for `patience` steps (every command below the minimum command);
- stall: the observed error to the goal image, mean((x - rho)^2), has not fallen by a fraction
  `stall_tol` below its reference for `stall_window` steps. The reference is the error at the
  last fall that counted (a ratchet), so a slow steady descent keeps a trial going while the
  frame-to-frame noise of the error (about 2 % of it at the camera's noise floor) rarely does.
Neither uses the goal's joint angles, which the agent does not know.
"""

from __future__ import annotations

import math

import numpy as np

from ..number_checks import is_int


class ActionStop:
    """Per-trial stop state of B trials; `update` is called once per step with the trials still running."""

    def __init__(self, batch: int, *, patience: int = 30, stall_window: int = 0, stall_tol: float = 0.02,
                 min_steps: int = 50):
        for name, value, low in (("patience", patience, 1), ("stall_window", stall_window, 0),
                                 ("min_steps", min_steps, 0)):
            if not is_int(value) or value < low:
                raise ValueError(f"Expected {name} an int >= {low} (steps); got {value!r}")
        if not (math.isfinite(stall_tol) and 0 < stall_tol < 1):
            raise ValueError(f"Expected 0 < stall_tol < 1 (a relative fall of the goal error); got {stall_tol!r}")
        self.patience, self.stall_window, self.stall_tol, self.min_steps = patience, stall_window, stall_tol, min_steps
        self.still = np.zeros(batch, dtype=np.int64)
        self.since_fall = np.zeros(batch, dtype=np.int64)
        self.reference = np.full(batch, np.inf)

    def update(self, t: int, ids: np.ndarray, moved: np.ndarray, goal_error: np.ndarray) -> np.ndarray:
        """Step t (0-based) of the trials ids: moved (len(ids),) bool, whether the arm moved;
        goal_error (len(ids),) the observation's mean squared error to the goal image.
        Returns (len(ids),) bool: which of them stop after this step."""
        self.still[ids] = np.where(moved, 0, self.still[ids] + 1)
        fell = goal_error < self.reference[ids] * (1.0 - self.stall_tol)
        self.reference[ids] = np.where(fell, goal_error, self.reference[ids])
        self.since_fall[ids] = np.where(fell, 0, self.since_fall[ids] + 1)
        stop = self.still[ids] >= self.patience
        if self.stall_window:
            stop |= self.since_fall[ids] >= self.stall_window
        return stop & (t + 1 >= self.min_steps)


def replay_stops(q_history: np.ndarray, q0: np.ndarray, goal_error: np.ndarray, steps: np.ndarray,
                 **rule) -> np.ndarray:
    """The step (1-based) each trial of a recorded run would have stopped at under `rule` (ActionStop's
    options): q_history (T, B, 4) q after each step, q0 (B, 4) the start, goal_error (T, B), steps (B,)
    the steps the run recorded (a rule can only stop a trial earlier than its recording ends)."""
    batch = len(q0)
    stop = ActionStop(batch, **rule)
    out = np.asarray(steps).copy()
    ids = np.arange(batch)
    prev = np.asarray(q0, dtype=q_history.dtype)
    for t in range(int(np.max(steps, initial=0))):
        ids = ids[t < out[ids]]
        if not len(ids):
            break
        done = stop.update(t, ids, np.any(q_history[t, ids] != prev[ids], axis=1), goal_error[t, ids])
        prev = q_history[t]
        out[ids[done]] = t + 1
        ids = ids[~done]
    return out
