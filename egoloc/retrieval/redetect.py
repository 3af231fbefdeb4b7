"""Scoring boxes the detector did not propose: the head's similarity of given boxes.

Small objects are where the RPN misses; once the clip-level decision knows where the object
is in 3D, its projection gives a box in frames whose proposals missed it, and the head can
score that box against the visual crop directly (the detector's ``extra_boxes``: the same
backbone pass, RoIAlign on p3 at the given boxes).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from egoloc.data.images import image_to_tensor

if TYPE_CHECKING:
    from egoloc.models.module import RetrievalModel


@torch.inference_mode()
def score_boxes(
    model: RetrievalModel,
    crop: torch.Tensor,
    images: Sequence[np.ndarray],
    boxes: Sequence[np.ndarray],
    batch_size: int = 8,
) -> list[np.ndarray]:
    """The head's similarity of given boxes to one visual crop.

    Args:
        model: the retrieval model (eval mode).
        crop: ``(3, s, s)`` the prepared visual crop (:meth:`RetrievalModel.prepare_crop`).
        images: ``(H, W, 3)`` uint8 RGB frames.
        boxes: per image, ``(M_i, 4)`` boxes ``x1, y1, x2, y2`` in that image's pixels.
        batch_size: frames per detector forward.

    Returns:
        Per image, ``(M_i,)`` similarities in ``[0, 1]``.
    """
    if len(images) != len(boxes):
        raise ValueError(f"score_boxes: {len(images)} images but {len(boxes)} box sets")
    weights = next(model.parameters())
    q_emb = model.embed_crops(crop[None].to(weights))
    out: list[np.ndarray] = []
    for start in range(0, len(images), batch_size):
        batch = [image_to_tensor(im).to(weights) for im in images[start : start + batch_size]]
        extra = [
            torch.as_tensor(np.asarray(b, dtype=np.float32).reshape(-1, 4)).to(weights)
            for b in boxes[start : start + batch_size]
        ]
        det = model.detector(batch, extra_boxes=extra)
        assert det.extra_features is not None
        for feats in det.extra_features:
            if feats.shape[0] == 0:
                out.append(np.zeros(0, dtype=np.float32))
                continue
            out.append(model.score(q_emb, feats).float()[0].cpu().numpy())
    return out


def box_scorer(
    model: RetrievalModel,
    crop: torch.Tensor,
    read_image: Callable[[int], np.ndarray],
    scale: np.ndarray | None = None,
) -> Callable[[list[int], list[np.ndarray]], list[float]]:
    """``score(frames, boxes) -> scores``: one box per frame scored against ``crop``.

    Args:
        model: the retrieval model.
        crop: ``(3, s, s)`` the prepared visual crop.
        read_image: ``read_image(frame) -> (H, W, 3)`` uint8 RGB.
        scale: ``(4,)`` frame-file pixels per original pixel (x, y, x, y) of the boxes given
            (``None``: the same pixels).
    """
    factor = np.ones(4) if scale is None else np.asarray(scale, dtype=np.float64)

    def score(frames: list[int], boxes: list[np.ndarray]) -> list[float]:
        images = [read_image(f) for f in frames]
        per_image = score_boxes(model, crop, images, [np.asarray(b) * factor for b in boxes])
        return [float(s[0]) if s.size else 0.0 for s in per_image]

    return score
