"""Reference-rendering lists of a scan: ``name X Y Z`` a line, each rendering's camera centre in
the scan frame, metres (the images lie beside the list)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from egoloc.data.ego4d.fields import PathLike
from egoloc.errors import InputError
from egoloc.utils.io import atomic_write


def load_renderings(path: PathLike) -> list[tuple[str, np.ndarray]]:
    """Load a reference-rendering list: ``name X Y Z`` a line (camera centre, scan frame).

    Blank lines are skipped; names contain no spaces and are unique.

    Returns:
        ``(image name, centre (3,))`` in file order.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(path, None, "an existing file") from None
    except (IsADirectoryError, UnicodeDecodeError):
        raise InputError(path, None, "a text file of 'name X Y Z' lines") from None
    out: list[tuple[str, np.ndarray]] = []
    seen: set[str] = set()
    for n, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        field = f"line {n}"
        if len(parts) != 4:
            raise InputError(path, field, "'name X Y Z' (4 fields)", line)
        try:
            centre = np.array([float(v) for v in parts[1:]])
        except ValueError:
            raise InputError(path, field, "three numbers after the name", line) from None
        if not np.all(np.isfinite(centre)):
            raise InputError(path, field, "finite coordinates", line)
        if parts[0] in seen:
            raise InputError(path, field, "each image name once", parts[0])
        seen.add(parts[0])
        out.append((parts[0], centre))
    if not out:
        raise InputError(path, None, "at least one 'name X Y Z' line")
    return out


def write_renderings(path: PathLike, renderings: Iterable[tuple[str, np.ndarray]]) -> None:
    """Write a ``name X Y Z`` list that :func:`load_renderings` reads back (atomically)."""
    with atomic_write(path) as f:
        for name, centre in renderings:
            if not name or any(c.isspace() for c in name):
                raise InputError(path, name, "an image name without spaces")
            x, y, z = (repr(float(v)) for v in np.asarray(centre, dtype=np.float64).reshape(3))
            f.write(f"{name} {x} {y} {z}\n")
