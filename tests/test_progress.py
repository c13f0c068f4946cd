"""The benchmark's progress bars open when their run's first chunk starts."""

import pytest

from pixelai.benchmark.progress import RunBars

A, B, C = ("decoder", "perception", 1), ("decoder", "perception", 2), ("decoder", "action", 1)


def test_one_slot_opens_a_bar_when_its_run_starts():
    bars = RunBars([A, B, C], [A, A, B, C], 4, {A: 4, B: 2, C: 2}, slots=1, show=False)
    assert list(bars.bars) == [A]
    bars.finished(A, 2)
    assert list(bars.bars) == [A]
    bars.finished(A, 2)
    assert list(bars.bars) == [A, B]
    bars.finished(B, 2)
    assert list(bars.bars) == [A, B, C]
    bars.finished(C, 2)
    assert bars.done == {A: 4, B: 4, C: 4}
    assert all(bar.disable or bar.n == 4 for bar in bars.bars.values())
    bars.close()


def test_slots_start_chunks_first_in_first_out():
    bars = RunBars([A, B, C], [C, A, B], 4, {A: 4, B: 4, C: 4}, slots=2, show=False)
    assert set(bars.bars) == {C, A}
    bars.finished(A, 4)  # either running chunk may finish first; the next queued one starts
    assert set(bars.bars) == {A, B, C}
    bars.close()


def test_a_finished_run_shows_full_and_counts_from_where_it_stood():
    bars = RunBars([A, B], [B], 10, {A: 0, B: 4}, slots=1, show=False)
    assert bars.done == {A: 10, B: 6}
    bars.finished(B, 4)
    assert bars.done[B] == 10
    bars.close()


@pytest.mark.parametrize("slots", [1, 3])
def test_nothing_queued_opens_only_finished_runs(slots):
    bars = RunBars([A], [], 5, {A: 0}, slots=slots, show=False)
    assert list(bars.bars) == [A]
    bars.close()


def test_a_bar_counts_its_own_trials_and_closes_when_complete(capsys):
    bars = RunBars([A, B], [A, B], 2, {A: 2, B: 2}, slots=1, show=True)
    bars.finished(A, 2)
    assert bars.bars[A].n == 2 and bars.bars[A].disable  # a closed tqdm is disabled
    assert not bars.bars[B].disable
    bars.close()
    assert "decoder perception level 1" in capsys.readouterr().err
