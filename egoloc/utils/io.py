"""Atomic output and settings fingerprints.

Every stage writes its result through :func:`atomic_write` (a temporary file in the same
folder, then ``os.replace``), so a reader never sees a half-written file, and records the
:func:`settings_hash` of the settings that produced it so a cache made with other settings is
recomputed rather than reused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from egoloc.errors import InputError


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "w") -> Iterator[Any]:
    """Open a temporary file beside ``path``; on a clean exit it replaces ``path`` atomically.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` for a library that writes files by name
    (``np.savez``, ``torch.save``, ``cv2.imwrite``); it is renamed onto ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str | os.PathLike[str], data: Any, indent: int | None = 2) -> None:
    """Write ``data`` as JSON to ``path`` atomically (NaN and infinity are refused)."""
    with atomic_write(path) as f:
        json.dump(data, f, indent=indent, allow_nan=False)
        f.write("\n")


def read_json(path: str | os.PathLike[str], format: str | None = None) -> Any:
    """Read a JSON file, raising :class:`InputError` naming the file when it is missing or
    malformed (with the line and column of the first error); with ``format``, the file must be
    an object whose ``"format"`` field is that tag (egoloc's own files carry one)."""
    path = Path(path)
    data = _parse_json(path)
    if format is not None and (not isinstance(data, dict) or data.get("format") != format):
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise InputError(path, "format", f'"{format}"', got)
    return data


def _parse_json(path: Path) -> Any:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(path, None, "an existing file") from None
    except IsADirectoryError:
        raise InputError(path, None, "a file, not a folder") from None
    except UnicodeDecodeError:
        raise InputError(path, None, "a UTF-8 text file") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(path, f"line {e.lineno} column {e.colno}", "valid JSON", e.msg) from None


def _canonical(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _canonical(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return obj


def settings_hash(*settings: Any) -> str:
    """A short, stable fingerprint of settings (dataclasses, dicts, lists, scalars, arrays)."""
    blob = json.dumps([_canonical(s) for s in settings], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
