"""The one timer and step log of the stage chains: each named step is logged as it starts and
timed when it ends.

    steps = Steps(("poses", "retrieval", "localization"), log, prefix="clip c1: ")
    with steps("poses"):            # logs "clip c1: step 1/3: poses"
        poses = pose_clip(...)
    steps.timings                   # {"poses": 12.345}: seconds, 3 decimals

A step that raises is not timed (its chain has no result to report the time with).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager


class Steps:
    """Times named steps and logs each as it starts (``step 2/6: poses``).

    Args:
        names: every step of the chain, in order (for the ``i/n`` of the log).
        log: the logger the steps are told to.
        prefix: put before each log line (e.g. which clip).

    Attributes:
        timings: seconds per finished step, rounded to milliseconds, in the order they ran.
    """

    def __init__(self, names: Sequence[str], log: logging.Logger, prefix: str = "") -> None:
        self.names, self.log, self.prefix = tuple(names), log, prefix
        self.timings: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        """Log step ``name`` (one of :attr:`names`), run the ``with`` body, record its time."""
        self.log.info(
            "%sstep %d/%d: %s", self.prefix, self.names.index(name) + 1, len(self.names), name
        )
        t = time.perf_counter()
        yield
        self.timings[name] = round(time.perf_counter() - t, 3)
