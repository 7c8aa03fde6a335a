"""RateLimitedLog: one line per topic per interval, the rest counted and reported."""

from __future__ import annotations

import logging

import pytest

from darhp.util.ratelog import RateLimitedLog


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_one_line_per_topic_per_interval_with_the_held_back_count(caplog):
    clock = Clock()
    rl = RateLimitedLog(logging.getLogger("t.ratelog"), 5.0, clock=clock)
    with caplog.at_level(logging.INFO, logger="t.ratelog"):
        for _ in range(3604):  # issue 12: one warning, 3604 times in 7 s
            rl.warning("pose:cdr", "rejected %s", "pose")
            clock.t += 7.0 / 3604
        assert rl.info("map:new", "new map")  # another topic is not held back
        clock.t += 5.0
        rl.warning("pose:cdr", "rejected %s", "pose")
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs[0] == "rejected pose" and msgs[-1].startswith("rejected pose (")
    assert len([m for m in msgs if m.startswith("rejected")]) == 3  # at 0 s, ~5 s, 12 s
    held = sum(int(m.split("(")[1].split()[0]) for m in msgs if "(" in m)
    assert held + 3 == 3605 and rl.written == 4 and rl.suppressed == held


def test_topics_are_bounded_and_the_interval_must_be_positive():
    clock = Clock()
    rl = RateLimitedLog(logging.getLogger("t.ratelog2"), 1.0, clock=clock, max_topics=4)
    for i in range(100):
        assert rl.warning(f"t{i}", "x")  # each new topic writes once
    assert len(rl._last) == 4
    with pytest.raises(ValueError, match="interval_s"):
        RateLimitedLog(logging.getLogger("t"), 0.0)
