"""Steps: each step logged as it starts, timed when it ends."""

from __future__ import annotations

import logging

import pytest

from egoloc.stages.steps import Steps


def test_steps_are_logged_in_order_and_timed(caplog):
    steps = Steps(("a", "b"), logging.getLogger("egoloc.test"), prefix="clip c: ")
    with caplog.at_level(logging.INFO, logger="egoloc.test"):
        with steps("b"):
            pass
        with steps("a"):
            pass
    told = [r.getMessage() for r in caplog.records]
    assert told == ["clip c: step 2/2: b", "clip c: step 1/2: a"]
    assert list(steps.timings) == ["b", "a"] and all(t >= 0 for t in steps.timings.values())


def test_a_step_that_fails_is_not_timed():
    steps = Steps(("a",), logging.getLogger("egoloc.test"))
    with pytest.raises(RuntimeError), steps("a"):
        raise RuntimeError("no")
    assert steps.timings == {}
