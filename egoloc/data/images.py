"""Frames and visual crops as tensors: the image helpers shared by training and inference.

Conventions (owned here):

- A frame becomes a tensor with :func:`image_to_tensor`: RGB ``float32 (3, H, W)`` in ``[0, 1]``.
- A visual crop is the annotated box grown by ``context`` pixels on every side and resized
  (stretched) to ``size x size`` (:func:`prepare_crop`, the exact preprocessing used at
  inference; the paper: 16 px of context, 256 px). Parts of the grown box outside the frame
  repeat the border pixels. :func:`crop_boxes` cuts many boxes of a frame tensor the same way
  at once (the crop view of proposals at inference).
- Training augments the crop (:func:`augment_crop`, in the spirit of the Ego4D baseline): a
  rotation, a jitter of the box's scale and position, brightness and contrast, drawn from the
  random generator it is given.
- A box of an annotation is in the pixels of the original frame; :func:`scaled_box` puts it in
  the pixels of a frame file whose size differs from ``original_width/height``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor, nn

from egoloc.data.ego4d.records import FrameBox
from egoloc.errors import InputError


def image_to_tensor(image: np.ndarray) -> Tensor:
    """An RGB ``uint8`` image ``(H, W, 3)`` as a ``float32`` tensor ``(3, H, W)`` in ``[0, 1]``."""
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(
            f"image: expected an array (H, W, 3), got {getattr(image, 'shape', image)}"
        )
    if image.dtype != np.uint8:
        raise ValueError(f"image: expected uint8, got {image.dtype}")
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0)


def check_box(
    box_xyxy: np.ndarray | list[float], width: int, height: int, source: str, field: str
) -> np.ndarray:
    """``box_xyxy`` as float64 ``(4,)`` if finite, of positive size and overlapping the
    ``width x height`` image; :class:`InputError` naming ``source`` and ``field`` otherwise."""
    box = np.asarray(box_xyxy, dtype=np.float64).reshape(-1)
    expected = f"a box x1 < x2, y1 < y2 overlapping the {width}x{height} image"
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise InputError(source, field, expected, box.tolist())
    x1, y1, x2, y2 = box
    if not (x2 > x1 and y2 > y1 and x1 < width and y1 < height and x2 > 0 and y2 > 0):
        raise InputError(source, field, expected, [round(float(v), 2) for v in box])
    return box


def _warp_crop(
    image: np.ndarray,
    box: np.ndarray,
    context: int,
    size: int,
    angle_deg: float = 0.0,
    scale: float = 1.0,
    shift: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """The grown box, rotated by ``angle_deg`` about its centre, scaled and shifted (fractions of
    its size), sampled to ``(size, size, 3)`` uint8 by one bilinear affine warp."""
    x1, y1, x2, y2 = box
    w = (x2 - x1 + 2 * context) * scale
    h = (y2 - y1 + 2 * context) * scale
    cx = (x1 + x2) / 2 + shift[0] * (x2 - x1)
    cy = (y1 + y2) / 2 + shift[1] * (y2 - y1)
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    lin = rot @ np.diag([w / size, h / size])
    # continuous pixel coordinates (pixel i spans [i, i+1)): src = c + lin (dst - size/2);
    # OpenCV indexes pixel centres, so shift both sides by 0.5
    offset = np.array([cx, cy]) - 0.5 + lin @ np.full(2, 0.5 - size / 2)
    matrix = np.hstack([lin, offset[:, None]])
    return cv2.warpAffine(
        image,
        matrix,
        (size, size),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )


def prepare_crop(
    image: np.ndarray, box_xyxy: np.ndarray | list[float], context: int = 16, size: int = 256
) -> Tensor:
    """The visual crop as the model sees it at inference (no augmentation).

    Args:
        image: the frame, RGB uint8 ``(H, W, 3)``.
        box_xyxy: ``(4,)`` x1, y1, x2, y2 in the frame's pixels.
        context: pixels added on every side of the box.
        size: side of the square output.

    Returns:
        ``(3, size, size)`` float32 in ``[0, 1]``.

    Raises:
        InputError: the box has no area, is not finite or lies outside the image.
    """
    box = check_box(box_xyxy, image.shape[1], image.shape[0], "visual crop", "box")
    return image_to_tensor(_warp_crop(image, box, context, size))


def crop_boxes(image: Tensor, boxes: Tensor, context: int, size: int) -> Tensor:
    """Many boxes of one frame cut out as :func:`prepare_crop` cuts a visual crop, at once.

    The same geometry (the box grown by ``context`` pixels on every side, stretched to ``size x
    size``, bilinear, border pixels repeated), on the frame tensor and without the ``uint8``
    rounding of :func:`prepare_crop`'s warp.

    Args:
        image: ``(3, H, W)`` float frame.
        boxes: ``(M, 4)`` x1, y1, x2, y2 in the frame's pixels (finite, ``x2 > x1``, ``y2 > y1``).
        context: pixels added on every side of each box.
        size: side of each square crop.

    Returns:
        ``(M, 3, size, size)``, of ``image``'s dtype.
    """
    _, h, w = image.shape
    b = boxes.to(image).reshape(-1, 4)
    lo, hi = b[:, :2] - context, b[:, 2:] + context  # (M, 2) each: x, y
    # crop pixel k samples the continuous point lo + (k + 0.5) / size * (hi - lo); grid_sample
    # with align_corners=False maps -1 and 1 to the frame's outer edges 0 and W (or H)
    t = (torch.arange(size, dtype=image.dtype, device=image.device) + 0.5) / size
    points = lo[:, None, :] + t[None, :, None] * (hi - lo)[:, None, :]  # (M, size, 2)
    norm = 2.0 * points / image.new_tensor([w, h]) - 1.0
    grid = torch.stack(
        torch.broadcast_tensors(norm[:, None, :, 0], norm[:, :, None, 1]), dim=-1
    )  # (M, size, size, 2): x varies along columns, y along rows
    frames = image[None].expand(len(b), -1, -1, -1)
    return nn.functional.grid_sample(
        frames, grid, mode="bilinear", padding_mode="border", align_corners=False
    )


@dataclass
class CropAugment:
    """Random crop augmentation (each value is the largest deviation drawn uniformly).

    Args:
        rotation: degrees of rotation about the box centre.
        scale: relative change of the crop's size.
        shift: shift of the crop's centre, as a fraction of the box size.
        brightness: relative brightness change (multiplicative).
        contrast: relative contrast change about the crop's mean.
    """

    rotation: float = 15.0
    scale: float = 0.1
    shift: float = 0.05
    brightness: float = 0.25
    contrast: float = 0.25


def augment_crop(
    image: np.ndarray,
    box_xyxy: np.ndarray | list[float],
    context: int,
    size: int,
    augment: CropAugment,
    rng: np.random.Generator,
) -> Tensor:
    """An augmented visual crop, ``(3, size, size)`` float32 in ``[0, 1]``.

    The geometry (rotation, scale, shift) and the photometry (brightness, contrast) are drawn
    from ``rng``; with every setting at 0 this is :func:`prepare_crop`.
    """
    box = check_box(box_xyxy, image.shape[1], image.shape[0], "visual crop", "box")
    u = rng.uniform(-1.0, 1.0, size=6)
    warped = _warp_crop(
        image,
        box,
        context,
        size,
        angle_deg=augment.rotation * u[0],
        scale=1.0 + augment.scale * u[1],
        shift=(augment.shift * u[2], augment.shift * u[3]),
    )
    crop = image_to_tensor(warped)
    mean = crop.mean()
    crop = (crop - mean) * (1.0 + augment.contrast * u[4]) + mean
    return (crop * (1.0 + augment.brightness * u[5])).clamp_(0.0, 1.0)


def box_scale(box: FrameBox, width: int, height: int) -> np.ndarray:
    """``(4,)`` pixels of a ``width x height`` frame file per pixel of the original frame the
    annotation was made on (x, y, x, y): what boxes in original pixels are multiplied by."""
    return np.array([width / box.original_width, height / box.original_height] * 2)


def scaled_box(box: FrameBox, width: int, height: int) -> np.ndarray:
    """``box`` in the pixels of a ``width x height`` frame file (which may be smaller than the
    original frame the annotation was made on), ``(4,)``."""
    return box.xyxy * box_scale(box, width, height)
