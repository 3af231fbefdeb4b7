"""The clip's COLMAP database and the image folder it indexes: frames linked in under names
that carry their frame numbers (``frames/000123.jpg``), opening and checking the database,
looking images up in it, and COLMAP's own log while a step runs.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import sqlite3
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import pycolmap

from egoloc.errors import InputError

log = logging.getLogger("egoloc.sfm")

FRAMES_FOLDER = "frames"
_FRAME_NAME = re.compile(rf"^{FRAMES_FOLDER}/(\d+)\.[^/]+$")


@contextlib.contextmanager
def colmap_quiet() -> Iterator[None]:
    """Keep COLMAP's own log to warnings and errors unless egoloc logs at DEBUG."""
    previous = pycolmap.logging.minloglevel
    if not log.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


@contextlib.contextmanager
def open_database(path: Path) -> Iterator[pycolmap.Database]:
    """Open a COLMAP database and close it afterwards (pycolmap's writers open it again)."""
    db = pycolmap.Database.open(path)
    try:
        yield db
    finally:
        db.close()


def database_readable(path: Path) -> bool:
    """Whether ``path`` is an SQLite database with COLMAP's tables that passes a quick check."""
    if not path.is_file():
        return False
    try:
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as con:
            if con.execute("PRAGMA quick_check").fetchone()[0] != "ok":
                return False
            tables = {
                r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
            }
    except sqlite3.DatabaseError:
        return False
    return {"cameras", "images", "keypoints", "descriptors", "matches"} <= tables


def image_ids_by_name(db_path: Path) -> dict[str, int]:
    """Database image id of every image name."""
    with open_database(db_path) as db:
        return {im.name: int(im.image_id) for im in db.read_all_images()}


def frame_images(db_path: Path) -> dict[int, tuple[int, str]]:
    """Database image id and name of every clip frame (images named
    ``frames/<number>.<ext>``), by frame number."""
    out = {}
    for name, image_id in image_ids_by_name(db_path).items():
        m = _FRAME_NAME.match(name)
        if m:
            out[int(m.group(1))] = (image_id, name)
    return out


def frame_image_ids(db_path: Path) -> dict[int, int]:
    """Database image id of every clip frame, by frame number."""
    return {fn: image_id for fn, (image_id, _) in frame_images(db_path).items()}


def link_images(items: Sequence[tuple[str, str | os.PathLike[str]]], folder: Path) -> list[str]:
    """Make image files appear in ``folder`` under given names (symbolic links, else copies).

    Args:
        items: ``(name, source path)`` pairs; ``name`` is relative to ``folder``.
        folder: where the names appear.

    Returns:
        The names, in order.

    Raises:
        InputError: when a source file does not exist.
    """
    names = []
    for name, src in items:
        src = Path(src)
        if not src.is_file():
            raise InputError(src, None, f"an image file (for {name})")
        dst = folder / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.is_symlink() or dst.exists():
            if dst.is_symlink() and Path(os.readlink(dst)) == src.resolve():
                names.append(name)
                continue
            dst.unlink()
        try:
            dst.symlink_to(src.resolve())
        except OSError:
            shutil.copyfile(src, dst)
        names.append(name)
    return names


def frame_items(frames: Sequence[tuple[int, str | os.PathLike[str]]]) -> list[tuple[str, Path]]:
    """``(database name, path)`` of clip frames: ``frames/<frame number, 6 digits><ext>``.

    Raises:
        InputError: on a repeated or negative frame number.
    """
    seen: set[int] = set()
    items = []
    for fn, path in frames:
        fn = int(fn)
        if fn < 0 or fn in seen:
            raise InputError(str(path), "frame_number", "distinct non-negative frame numbers", fn)
        seen.add(fn)
        suffix = Path(path).suffix.lower() or ".jpg"
        items.append((f"{FRAMES_FOLDER}/{fn:06d}{suffix}", Path(path)))
    return items


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image file.

    Raises:
        InputError: when it cannot be read.
    """
    image = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(path, None, "a readable image file")
    return int(image.shape[1]), int(image.shape[0])
