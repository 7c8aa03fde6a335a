"""planner.rhp.Stopwatch: laps partition a replan, carved blocks move to their own stage,
tallies overlap, and a block that raises is still booked (on a scripted clock)."""

from __future__ import annotations

import pytest

from darhp.planner.rhp import STAGES, Stopwatch


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_laps_carves_and_tallies_book_their_times():
    clock = Clock()
    w = Stopwatch(clock)
    clock.t = 0.002
    w.lap("predict")  # 2 ms
    with w.tally("clearance_checks"):
        clock.t += 0.001  # 1 ms, also part of the dag lap
    with w.carve("render_score"):
        clock.t += 0.004  # 4 ms, taken out of the dag lap
    clock.t += 0.0005
    w.lap("dag")  # 1 + 0.5 ms
    with pytest.raises(RuntimeError):
        with w.carve("render_score"):
            clock.t += 0.003
            raise RuntimeError("a stage failed")
    w.lap("qp")  # 0 ms: the 3 ms went to render_score
    ms = w.finish()
    assert ms["predict"] == pytest.approx(2.0)
    assert ms["dag"] == pytest.approx(1.5)
    assert ms["render_score"] == pytest.approx(7.0)
    assert ms["qp"] == pytest.approx(0.0, abs=1e-12)
    assert ms["clearance_checks"] == pytest.approx(1.0)
    assert ms["total"] == pytest.approx(10.5)
    assert sum(ms[s] for s in STAGES) == pytest.approx(ms["total"])  # the stages partition it
