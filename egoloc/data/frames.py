"""Clip frames on disk.

A clip's frames are image files named by a pattern with the fields ``{clip_uid}`` and
``{frame_number}`` (Python format syntax, e.g. ``"clips/{clip_uid}/{frame_number:06d}.jpg"``),
relative to a root folder. Frame numbers are clip frame numbers, 0-based, at 5 fps, as in the
Ego4D annotation files. Images are returned as RGB ``uint8`` arrays of shape ``(H, W, 3)``.
"""

from __future__ import annotations

import os
import re
import string
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from egoloc.errors import InputError

DEFAULT_PATTERN = "{clip_uid}/{frame_number:06d}.jpg"


@dataclass(frozen=True)
class FrameSource:
    """Where a dataset's clip frames live.

    Args:
        root: folder the pattern is relative to.
        pattern: file name pattern with ``{clip_uid}`` and ``{frame_number}`` fields.
    """

    root: Path
    pattern: str = DEFAULT_PATTERN

    def __post_init__(self) -> None:
        fields = {f for _, f, _, _ in string.Formatter().parse(self.pattern) if f}
        if fields != {"clip_uid", "frame_number"}:
            raise InputError(
                "frame pattern",
                None,
                "a pattern with exactly the fields {clip_uid} and {frame_number}",
                self.pattern,
            )
        object.__setattr__(self, "root", Path(self.root))

    def path(self, clip_uid: str, frame_number: int) -> Path:
        """The file of one frame (whether or not it exists)."""
        return self.root / self.pattern.format(clip_uid=clip_uid, frame_number=int(frame_number))

    def read(self, clip_uid: str, frame_number: int) -> np.ndarray:
        """Read one frame as RGB uint8 ``(H, W, 3)``; :class:`InputError` if missing or
        unreadable."""
        path = self.path(clip_uid, frame_number)
        if not path.is_file():
            raise InputError(path, None, f"frame {frame_number} of clip {clip_uid} (file missing)")
        image = cv2.imread(os.fspath(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(path, None, "a readable image file")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    def frame_numbers(self, clip_uid: str) -> list[int]:
        """The frame numbers present on disk for a clip, sorted."""
        probe = self.path(clip_uid, 0)
        folder = probe.parent
        if not folder.is_dir():
            return []
        prefix, _, suffix = self.pattern.rpartition("/")[2].partition("{frame_number")
        suffix = suffix.split("}", 1)[1]
        prefix = prefix.format(clip_uid=clip_uid)
        rx = re.compile(re.escape(prefix) + r"(\d+)" + re.escape(suffix) + "$")
        found = (rx.match(name) for name in os.listdir(folder))
        return sorted(int(m.group(1)) for m in found if m)
