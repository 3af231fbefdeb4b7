"""Frames for a person to look at: a box and its label drawn on a frame (:func:`draw_box`), an
image fitted to a size (:func:`fit_image`) and saved atomically as JPEG or PNG
(:func:`save_image`). Images are RGB uint8 ``(H, W, 3)``."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike

from egoloc.utils.io import atomic_path

BOX_COLOR = (255, 80, 0)
"""RGB colour of boxes drawn on frames."""


def draw_box(
    image: np.ndarray,
    box_xyxy: ArrayLike,
    label: str | None = None,
    color: tuple[int, int, int] = BOX_COLOR,
) -> np.ndarray:
    """A copy of an RGB image ``(H, W, 3)`` with a box ``(4,)`` (``x1, y1, x2, y2`` pixels)
    and an optional label drawn on it. A non-finite box draws nothing."""
    out = np.ascontiguousarray(image, dtype=np.uint8).copy()
    box = np.asarray(box_xyxy, dtype=np.float64).reshape(-1)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        return out
    h, w = out.shape[:2]
    thick = max(1, round(max(h, w) / 240))
    x1, y1, x2, y2 = (int(round(v)) for v in box)
    cv2.rectangle(out, (x1, y1), (x2, y2), color, thick, cv2.LINE_AA)
    if label:
        scale = max(0.35, max(h, w) / 900)
        (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        ty = y1 - 4 if y1 - th - base - 4 >= 0 else min(y2 + th + 4, h - base)
        tx = min(max(x1, 0), max(w - tw, 0))
        cv2.rectangle(out, (tx, ty - th - base), (tx + tw, ty + base), color, -1)
        cv2.putText(
            out, label, (tx, ty), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA
        )
    return out


def fit_image(image: np.ndarray, max_side: int, enlarge: bool = False) -> np.ndarray:
    """An RGB image ``(H, W, 3)`` shrunk so that its longer side is at most ``max_side``
    (with ``enlarge``, a smaller image is also scaled up to it, e.g. a tiny crop for display)."""
    h, w = image.shape[:2]
    if max(h, w) == max_side or (max(h, w) < max_side and not enlarge):
        return image
    s = max_side / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC)


def save_image(path: str | os.PathLike[str], image: np.ndarray, quality: int = 90) -> Path:
    """Write an RGB uint8 image ``(H, W, 3)`` atomically (JPEG or PNG from the suffix)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        params = (
            [cv2.IMWRITE_JPEG_QUALITY, quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
        )
        if not cv2.imwrite(os.fspath(tmp), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params):
            raise OSError(f"could not write image {path}")
    return path
