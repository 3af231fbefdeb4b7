"""The clip's COLMAP database and the image folder it indexes: frames linked in under names
that carry their frame numbers (``frames/000123.jpg``), opening and checking the database,
looking images up in it, and COLMAP's own log while a step runs.

The database's seal (``database.db.seal``, :func:`writing_database`) tells damage at rest
from an interrupted write: while a step writes the database the seal says so, and once it is
written the seal holds the file's SHA-1 (a digest against damage, not tampering, chosen for
speed: a full clip's database is gigabytes). A write killed midway is SQLite's to keep
consistent (its journal rolls it back on the next open); a database changed while its seal
says it was at rest (a bad disk, a copy cut short) is damaged and rebuilt
(:func:`database_intact`).
"""

from __future__ import annotations

import contextlib
import hashlib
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
from egoloc.utils.io import atomic_write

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


SEAL_SUFFIX = ".seal"
_WRITING = "writing"


def _seal_path(path: Path) -> Path:
    return path.with_name(path.name + SEAL_SUFFIX)


def database_digest(path: Path) -> str:
    """The SHA-1 of the file at ``path`` (what the seal records), hex."""
    digest = hashlib.sha1()
    with open(path, "rb") as f:
        while block := f.read(1 << 22):
            digest.update(block)
    return digest.hexdigest()


def _write_seal(path: Path, text: str) -> None:
    with atomic_write(_seal_path(path)) as f:
        f.write(text + "\n")


@contextlib.contextmanager
def writing_database(path: Path) -> Iterator[None]:
    """Around every write to the database at ``path``: its seal says it is being written,
    then, once the block ended without an error, holds the digest of what was written."""
    _write_seal(path, _WRITING)
    yield
    _write_seal(path, database_digest(path))


def database_intact(path: Path) -> bool:
    """Whether the database at ``path`` is readable (:func:`database_readable`) and, when its
    seal says it was at rest, still holds what was written; a database without a seal (one
    this module did not write) is not."""
    if not database_readable(path):
        return False
    try:
        seal = _seal_path(path).read_text().strip()
    except (OSError, UnicodeDecodeError):
        return False
    return seal == _WRITING or seal == database_digest(path)


def remove_database(path: Path) -> None:
    """Remove the database at ``path`` with its seal and SQLite's side files."""
    for suffix in ("", "-journal", "-wal", "-shm", SEAL_SUFFIX):
        Path(str(path) + suffix).unlink(missing_ok=True)


def image_ids_by_name(db_path: Path) -> dict[str, int]:
    """Database image id of every image name."""
    with open_database(db_path) as db:
        return {im.name: int(im.image_id) for im in db.read_all_images()}


def keypoint_counts(db_path: Path, names: Sequence[str]) -> list[int]:
    """How many keypoints each image of ``names`` has (0: none extracted)."""
    ids = image_ids_by_name(db_path)
    with open_database(db_path) as db:
        return [int(db.num_keypoints_for_image(ids[n])) if n in ids else 0 for n in names]


def frame_number(name: str) -> int | None:
    """The frame number of a clip frame's image name (``frames/<number>.<ext>``), else ``None``."""
    m = _FRAME_NAME.match(name)
    return int(m.group(1)) if m else None


def frame_images(db_path: Path) -> dict[int, tuple[int, str]]:
    """Database image id and name of every clip frame, by frame number."""
    out = {}
    for name, image_id in image_ids_by_name(db_path).items():
        fn = frame_number(name)
        if fn is not None:
            out[fn] = (image_id, name)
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
