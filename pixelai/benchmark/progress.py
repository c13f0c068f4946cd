"""Progress bars of a benchmark run: one per (model, task, level), each opened when its first chunk starts.

Bars opened together at the start would all count their time from it, so that a run that starts
late would show the time of every run before it as its own (a perception level listed at 13 s a
trial that took 0.1 s). Chunks start in the order they are queued, `slots` at a time (the pool's
workers take them first in, first out), so the k-th finished chunk lets the (k + slots)-th start.
"""

from __future__ import annotations

from tqdm import tqdm


class RunBars:
    """runs: every (model, task, level) in display order; order: the queued chunks' runs, in the
    order they start; n: trials per run; left: run -> trials still to compute; slots: chunks
    that run at once. A run with nothing left gets its (full) bar at once. `done`: run -> trials
    finished."""

    def __init__(self, runs: list, order: list, n: int, left: dict, *, slots: int = 1, show: bool = True):
        self._order, self._n, self._show = list(order), n, show
        self.done = {run: n - left[run] for run in runs}
        self._position = {run: k for k, run in enumerate(runs)}
        self.bars: dict = {}
        self._started = 0
        for run in runs:
            if not left[run]:
                self._open(run)
                self.bars[run].close()
        self._start_next(slots)

    def _open(self, run) -> None:
        if run not in self.bars:
            self.bars[run] = tqdm(total=self._n, initial=self.done[run], disable=not self._show,
                                  position=self._position[run], unit="trial", desc=f"{run[0]} {run[1]} level {run[2]}")

    def _start_next(self, count: int) -> None:
        for run in self._order[self._started:self._started + count]:
            self._open(run)
        self._started = min(self._started + count, len(self._order))

    def finished(self, run, trials: int) -> None:
        """A chunk of `run` with `trials` trials is done: count them, close the run's bar when it is
        complete (a bar redrawn later would show the time until then), and open the bar of the
        chunk that starts now."""
        self._open(run)
        self.done[run] += trials
        self.bars[run].update(trials)
        if self.done[run] >= self._n:
            self.bars[run].close()
        self._start_next(1)

    def close(self) -> None:
        """Close every bar still open (closing one twice is harmless)."""
        for bar in self.bars.values():
            bar.close()
