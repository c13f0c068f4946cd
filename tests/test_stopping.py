"""When an action trial stops: the still and stall rules on known sequences, and their replay."""

import numpy as np
import pytest

from pixelai.benchmark.stopping import ActionStop, replay_stops


def run_rule(goal_error, moved, **rule):
    """Feed one trial's per-step sequences to ActionStop; the 1-based step it stops at, or None."""
    stop = ActionStop(1, **rule)
    ids = np.array([0])
    for t, (e, m) in enumerate(zip(goal_error, moved)):
        if stop.update(t, ids, np.array([m]), np.array([e]))[0]:
            return t + 1
    return None


def test_still_rule_counts_steps_without_motion_after_min_steps():
    moved = [True] * 10 + [False] * 5 + [True] + [False] * 100
    falling = 0.5 ** np.arange(len(moved))  # the goal error always falls: the stall rule never fires
    assert run_rule(falling, moved, patience=8, min_steps=0) == 16 + 8
    assert run_rule(falling, [False] * 100, patience=8, min_steps=40) == 40
    assert run_rule(falling, [True] * 100, patience=8, stall_window=5, min_steps=0) is None


def test_stall_rule_fires_when_the_goal_error_stops_falling():
    flat = np.r_[0.5 ** np.arange(20), np.full(200, 0.5 ** 19)]
    assert run_rule(flat, [True] * 220, stall_window=30, min_steps=0) == 20 + 30
    assert run_rule(flat, [True] * 220, stall_window=0, min_steps=0) is None  # off
    # a slow steady fall of 1 % per step crosses the 2 % ratchet every other step: it never stalls
    slow = 0.99 ** np.arange(300)
    assert run_rule(slow, [True] * 300, stall_window=5, stall_tol=0.02, min_steps=0) is None
    assert run_rule(slow, [True] * 300, stall_window=5, stall_tol=0.2, min_steps=0) == 5 + 1
    # noise around a floor: the reference ratchets to the lowest value that fell by the tolerance
    rng = np.random.default_rng(0)
    floor = 1e-4 * (1 + 0.02 * rng.standard_normal(400))
    assert run_rule(floor, [True] * 400, stall_window=100, min_steps=0) < 400


def test_rules_are_validated():
    for bad in (dict(patience=0), dict(stall_window=-1), dict(min_steps=1.5), dict(stall_tol=0.0),
                dict(stall_tol=1.0), dict(stall_tol=float("nan")), dict(patience=True)):
        with pytest.raises(ValueError, match="Expected"):
            ActionStop(2, **bad)


def test_replay_stops_a_recording_where_the_rule_would_have():
    steps = 60
    q0 = np.zeros((3, 4))
    q = np.zeros((steps, 3, 4), np.float32)
    q[:, 0, 0] = np.arange(1, steps + 1)  # trial 0 moves at every step
    q[:10, 1, 0] = np.arange(1, 11)  # trial 1 is still from step 11 on
    q[10:, 1, 0] = 10
    q[:, 2, 0] = np.arange(1, steps + 1)
    err = np.ones((steps, 3), np.float32)
    err[:, 0] = 0.5 ** np.arange(steps)  # falls; trials 1 and 2: flat from the start
    recorded = np.array([60, 40, 60])  # trial 1's recording stopped by its own rule (patience 30)
    got = replay_stops(q, q0, err, recorded, patience=5, stall_window=20, min_steps=0)
    np.testing.assert_array_equal(got, [60, 15, 21])  # step 1 sets the reference; 20 more without a fall
    got = replay_stops(q, q0, err, recorded, patience=30, min_steps=0)
    np.testing.assert_array_equal(got, [60, 40, 60])  # the recording's own rule: its own steps
