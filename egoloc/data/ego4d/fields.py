"""Checked reads of the fields of Ego4D JSON files.

Each function takes a value, the file it came from and the value's field path, and returns the
value as the expected type; anything else raises :class:`~egoloc.errors.InputError` naming the
file and the field path (:func:`field_path` writes them, e.g.
``videos[3].clips[0].annotations[2].query_sets['1'].visual_crop``).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from egoloc.errors import InputError

PathLike = str | os.PathLike[str]


def field_path(parent: str, key: str | int) -> str:
    """The path of ``key`` under ``parent``: ``parent[3]``, ``parent.name`` or ``parent['1']``."""
    if isinstance(key, int):
        return f"{parent}[{key}]"
    if re.fullmatch(r"\w+", key) and not key.isdigit():
        return f"{parent}.{key}" if parent else key
    return f"{parent}[{key!r}]"


def required(obj: Mapping[str, Any], key: str, source: PathLike, parent: str, expected: str) -> Any:
    """``obj[key]``; InputError ``expected (missing)`` at ``parent.key`` when it is absent."""
    if key not in obj:
        raise InputError(source, field_path(parent, key), expected + " (missing)")
    return obj[key]


def as_object(value: Any, source: PathLike, field: str | None, expected: str = "an object") -> dict:
    """``value`` if it is a JSON object (a dict)."""
    if not isinstance(value, dict):
        raise InputError(source, field, expected, value)
    return value


def as_list(value: Any, source: PathLike, field: str, expected: str = "a list") -> list:
    """``value`` if it is a JSON list."""
    if not isinstance(value, list):
        raise InputError(source, field, expected, value)
    return value


def as_str(value: Any, source: PathLike, field: str) -> str:
    """``value`` if it is a non-empty string."""
    if not isinstance(value, str) or not value:
        raise InputError(source, field, "a non-empty string", value)
    return value


def as_int(value: Any, source: PathLike, field: str, minimum: int | None = 0) -> int:
    """``value`` as an integer (a float with an integer value is accepted) ``>= minimum``."""
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(source, field, "an integer", value)
    if minimum is not None and value < minimum:
        raise InputError(source, field, f"an integer >= {minimum}", value)
    return value


def as_float(value: Any, source: PathLike, field: str, positive: bool = False) -> float:
    """``value`` as a finite float (positive if asked)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(source, field, "a finite number", value)
    if positive and value <= 0:
        raise InputError(source, field, "a positive number", value)
    return float(value)


def require_finite(value: Any, source: PathLike, field: str = "") -> None:
    """Raise an InputError at the first number in a JSON tree that is NaN or infinite (Python's
    reader accepts them, JSON has none: a file written from it could not be read elsewhere)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(
            source, field or None, "a finite number (JSON has no NaN or infinity)", value
        )
    if isinstance(value, dict):
        for key, item in value.items():
            require_finite(item, source, field_path(field, str(key)))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            require_finite(item, source, field_path(field, i))


MAX_COORDINATE_M = 1e6
"""The largest coordinate (metres) a 3D box or a prediction may hold: no scan is a thousand
kilometres wide, and the metric's distances of larger finite numbers overflow (1e308 squared
is infinite, and an infinite mean cannot be written as JSON)."""


MAX_PIXELS = 1e6
"""The largest image coordinate or box side (pixels) a box may hold: beyond it a box's corners
are lost to rounding (``-1e308 + 50 == -1e308``) or overflow."""


def as_xyz(value: Any, source: PathLike, field: str, positive: bool = False) -> np.ndarray:
    """An object ``{x, y, z}`` of finite numbers (positive if asked) within
    :data:`MAX_COORDINATE_M` as an array ``(3,)``."""
    value = as_object(value, source, field, "an object {x, y, z}")
    xyz = np.array(
        [
            as_float(
                required(value, a, source, field, "a number"),
                source,
                field_path(field, a),
                positive,
            )
            for a in "xyz"
        ]
    )
    if float(np.abs(xyz).max()) > MAX_COORDINATE_M:
        raise InputError(
            source, field, f"coordinates within +-{MAX_COORDINATE_M:g} m", xyz.tolist()
        )
    return xyz


def readonly_array(values: Any, shape: tuple[int, ...], source: str, field: str) -> np.ndarray:
    """``values`` as a read-only float64 array of ``shape``, all finite; else InputError."""
    try:
        arr = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(source, field, f"numbers of shape {shape}", values) from None
    if arr.shape != shape:
        raise InputError(source, field, f"numbers of shape {shape}", values)
    if not np.all(np.isfinite(arr)):
        raise InputError(source, field, "finite numbers", values)
    arr.setflags(write=False)
    return arr
