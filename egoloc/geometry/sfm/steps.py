"""The steps done in a work folder, for resuming an interrupted run (:class:`StepLog`,
``state.json``)."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import Any

from egoloc.errors import InputError
from egoloc.utils.io import read_json, write_json

log = logging.getLogger("egoloc.sfm")


class StepLog:
    """The steps done in a work folder, for resuming (``state.json``).

    Each step is recorded with the fingerprint of the settings it used; a step recorded with
    other settings, or not recorded (an interrupted run), counts as not done.

    Args:
        folder: the work folder.
        key: fingerprint of the inputs and settings every step depends on; a folder made
            with another key is emptied.
    """

    def __init__(self, folder: Path, key: str) -> None:
        self.folder = folder
        self.path = folder / "state.json"
        state: Any = None
        if self.path.is_file():
            try:
                state = read_json(self.path, checksum=True)
            except InputError:
                state = None
        if not isinstance(state, dict) or state.get("key") != key:
            if folder.exists():
                log.info("%s: settings changed or no state, starting afresh", folder)
                for p in folder.iterdir():
                    if p.is_dir() and not p.is_symlink():
                        shutil.rmtree(p)
                    else:
                        p.unlink()
            state = {"key": key, "done": {}}
        folder.mkdir(parents=True, exist_ok=True)
        self.state = state

    def done(self, step: str, key: str = "") -> bool:
        """Whether ``step`` was completed with settings ``key``."""
        entry = self.state["done"].get(step)
        return isinstance(entry, dict) and entry.get("key") == key

    def seconds(self, step: str) -> float:
        """How long ``step`` took when it was done (0 if not done)."""
        entry = self.state["done"].get(step)
        return float(entry.get("seconds", 0.0)) if isinstance(entry, dict) else 0.0

    def info(self, step: str) -> dict[str, Any]:
        """What :meth:`mark` kept of ``step`` besides its time (empty if not done)."""
        entry = self.state["done"].get(step)
        info = entry.get("info") if isinstance(entry, dict) else None
        return dict(info) if isinstance(info, dict) else {}

    def mark(self, step: str, seconds: float, key: str = "", **info: Any) -> None:
        """Record ``step`` as done with settings ``key`` and JSON-friendly ``info`` (written at
        once)."""
        self.state["done"][step] = {"seconds": float(seconds), "key": key, "info": info}
        write_json(self.path, self.state, checksum=True)

    def forget(self, *steps: str) -> None:
        """Record ``steps`` as not done."""
        for step in steps:
            self.state["done"].pop(step, None)
        write_json(self.path, self.state, checksum=True)
