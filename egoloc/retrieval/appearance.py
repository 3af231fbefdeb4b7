"""Colour agreement with the visual crop: a second opinion on a box, from its pixels alone.

The Siamese head compares RoI features of a frozen detector; on small objects its scores are
flat (the queried object, a look-alike and an unrelated box score alike). The pixels of a box
carry another, independent cue: the colours of the object. :func:`colour_histogram` bins a
box's RGB pixels into ``bins ** 3`` cells (joint histogram, normalised to sum 1), and
:func:`colour_agreement` is the Bhattacharyya coefficient ``sum_k sqrt(p_k q_k)`` of a box's
histogram with the crop's: 1 for the same colour distribution, 0 for disjoint ones. It is
blind to layout (a pattern rearranged scores 1), which is why it multiplies the head's score in
the clip-level decision (:mod:`egoloc.stages.consensus`) instead of replacing it.

Boxes are ``x1, y1, x2, y2`` in the image's pixels, clipped to the image; a box with no pixel
inside it agrees with nothing (0). Pure numpy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from egoloc.errors import InputError

BoxAgreement = Callable[[int, np.ndarray], np.ndarray]
"""``agreement(frame, boxes (N, 4)) -> (N,)``: each box's colour agreement with the crop."""


def box_pixels(image: np.ndarray, box: np.ndarray) -> np.ndarray:
    """The pixels of ``image (H, W, 3)`` inside ``box (4,)`` (pixel ``(x, y)`` is inside when
    its centre ``(x + 0.5, y + 0.5)`` is), as ``(M, 3)``; ``M = 0`` when none is."""
    h, w = image.shape[:2]
    x1, y1, x2, y2 = np.asarray(box, dtype=np.float64)
    c1, r1 = int(max(np.ceil(x1 - 0.5), 0)), int(max(np.ceil(y1 - 0.5), 0))
    c2, r2 = int(min(np.ceil(x2 - 0.5), w)), int(min(np.ceil(y2 - 0.5), h))
    if c2 <= c1 or r2 <= r1:
        return np.zeros((0, 3), dtype=image.dtype)
    return image[r1:r2, c1:c2].reshape(-1, 3)


def colour_histogram(pixels: np.ndarray, bins: int) -> np.ndarray:
    """Joint RGB histogram of ``pixels (M, 3)`` uint8, ``bins`` levels a channel.

    Returns:
        ``(bins ** 3,)`` summing to 1 (all zeros when ``M = 0``); cell ``(r * bins + g) * bins
        + b`` counts the pixels whose channels fall in levels ``r, g, b`` (level ``v * bins //
        256``).
    """
    if not 1 <= bins <= 256:
        raise InputError("colour histogram", "bins", "an integer in [1, 256]", bins)
    if pixels.size == 0:
        return np.zeros(bins**3)
    q = pixels.reshape(-1, 3).astype(np.int64) * bins // 256
    cells = np.bincount((q[:, 0] * bins + q[:, 1]) * bins + q[:, 2], minlength=bins**3)
    return cells / cells.sum()


def colour_agreement(
    reference: np.ndarray, image: np.ndarray, boxes: np.ndarray, bins: int
) -> np.ndarray:
    """The Bhattacharyya coefficient of each box's colour histogram with ``reference``.

    Args:
        reference: ``(bins ** 3,)`` the crop's :func:`colour_histogram`.
        image: ``(H, W, 3)`` uint8 RGB.
        boxes: ``(N, 4)`` in the image's pixels.
        bins: levels a channel (those of ``reference``).

    Returns:
        ``(N,)`` in ``[0, 1]``.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    out = np.zeros(len(boxes))
    for i, box in enumerate(boxes):
        out[i] = np.sqrt(colour_histogram(box_pixels(image, box), bins) * reference).sum()
    return np.clip(out, 0.0, 1.0)


def crop_agreement(
    crop_image: np.ndarray,
    crop_box: np.ndarray,
    read_image: Callable[[int], np.ndarray],
    bins: int,
    scale: np.ndarray | None = None,
) -> BoxAgreement:
    """``agreement(frame, boxes)``: the colour agreement of a clip's boxes with a visual crop.

    Args:
        crop_image: ``(H, W, 3)`` uint8 RGB, the crop's frame (or a query photo).
        crop_box: ``(4,)`` the crop in ``crop_image``'s pixels.
        read_image: ``read_image(frame) -> (H, W, 3)`` uint8 RGB, a frame of the clip.
        bins: levels a channel of the histograms.
        scale: ``(4,)`` frame-file pixels per pixel of the boxes given (x, y, x, y; ``None``:
            the same pixels).

    Raises:
        InputError: the crop box holds no pixel of its image.
    """
    pixels = box_pixels(crop_image, crop_box)
    if pixels.shape[0] == 0:
        raise InputError(
            "visual crop", "box", "a box with pixels inside its image", np.round(crop_box, 1)
        )
    reference = colour_histogram(pixels, bins)
    factor = np.ones(4) if scale is None else np.asarray(scale, dtype=np.float64)

    def agreement(frame: int, boxes: np.ndarray) -> np.ndarray:
        image = read_image(frame)
        return colour_agreement(reference, image, np.asarray(boxes) * factor, bins)

    return agreement
