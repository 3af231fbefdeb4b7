"""Was the object at a place? A classifier of the object against its surroundings, learnt from
the clip's own views of it.

The Siamese head compares a box with the visual crop; on a small box the frame's RoI features
mostly describe what is around it, so the head scores a place alike with the object there or
not, and an object put somewhere after the query frame still "matches" that place before it.
The clip shows the object at the crop's place from several views around the crop's frame,
each with the proposals around it: :func:`place_learner` fits, per query, a logistic
regression on the detector's pooled p3 RoI features (:func:`pooled_features`) with the place's
box in each such view as a positive and that frame's proposals away from it (IoU under
:data:`NEGATIVE_IOU`) as negatives, classes weighted alike. What separates them is the object,
since both share the surroundings. The classifier then scores the place's box in other frames
(the clip-level decision asks it of the searched frames:
:mod:`egoloc.stages.consensus`).

Boxes are ``x1, y1, x2, y2`` in original pixels; ``scale`` maps them to the frame files'.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch.nn import functional as F
from torchvision.ops import box_iou

from egoloc.data.images import image_to_tensor

if TYPE_CHECKING:
    from egoloc.models.module import RetrievalModel

NEGATIVE_IOU = 0.2
"""A proposal of a reference view overlapping the place's box less than this is a negative."""

PlaceScorer = Callable[[list[int], list[np.ndarray]], np.ndarray]
"""``score(frames, boxes) -> (K,)``: the probability that each frame's box (one ``(4,)`` box a
frame) shows the object."""

PlaceLearner = Callable[[list[int], list[np.ndarray]], PlaceScorer | None]
"""``learn(frames, boxes) -> score``: a scorer learnt from the object's box in each reference
frame (``None``: nothing to learn from)."""


def fit_logistic(
    features: torch.Tensor, labels: torch.Tensor, l2: float = 1e-2, iterations: int = 200
) -> tuple[torch.Tensor, torch.Tensor]:
    """A logistic regression with both classes weighted alike (each sums to one half).

    Args:
        features: ``(N, D)`` float samples.
        labels: ``(N,)`` 0 or 1.
        l2: the weight of ``|w|^2`` in the loss.
        iterations: L-BFGS iterations at most.

    Returns:
        ``w (D,)`` and ``b ()``: the probability of a sample ``x`` is ``sigmoid(x @ w + b)``.
    """
    x, y = features.float(), labels.float()
    weight = torch.where(y > 0, 0.5 / y.sum().clamp(min=1), 0.5 / (1 - y).sum().clamp(min=1))
    w = torch.zeros(x.shape[1], requires_grad=True)
    b = torch.zeros((), requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=iterations, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        logits = x @ w + b
        loss = F.binary_cross_entropy_with_logits(logits, y, weight=weight, reduction="sum")
        loss = loss + l2 * w.square().sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    return w.detach(), b.detach()


@torch.inference_mode()
def pooled_features(
    model: RetrievalModel, image: np.ndarray, boxes: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One detector pass over a frame: its proposals and the given boxes, each described by
    its p3 RoI features averaged over the RoI's cells and scaled to unit length.

    Args:
        image: ``(H, W, 3)`` uint8 RGB.
        boxes: ``(M, 4)`` boxes in the image's pixels.

    Returns:
        ``box_features (M, C)``, ``proposals (K, 4)`` (the image's pixels) and
        ``proposal_features (K, C)``, on the CPU.
    """
    weights = next(model.parameters())
    extra = torch.as_tensor(np.asarray(boxes, dtype=np.float32).reshape(-1, 4)).to(weights)
    out = model.detector([image_to_tensor(image).to(weights)], extra_boxes=[extra])
    assert out.extra_features is not None

    def pool(feats: torch.Tensor) -> torch.Tensor:
        return F.normalize(feats.float().mean((2, 3)), dim=1).cpu()

    return pool(out.extra_features[0]), out.boxes[0].float().cpu(), pool(out.features[0])


def place_learner(
    model: RetrievalModel,
    read_image: Callable[[int], np.ndarray],
    scale: np.ndarray | None = None,
    l2: float = 1e-2,
) -> PlaceLearner:
    """``learn(frames, boxes) -> score``: the classifier of the module docstring, fitted on the
    object's box in each reference frame (original pixels) against that frame's proposals
    away from it, scoring one box a frame.

    Args:
        model: the retrieval model (its frozen detector).
        read_image: ``read_image(frame) -> (H, W, 3)`` uint8 RGB.
        scale: ``(4,)`` frame-file pixels per original pixel (``None``: the same pixels).
        l2: :func:`fit_logistic`'s weight decay.
    """
    factor = np.ones(4) if scale is None else np.asarray(scale, dtype=np.float64)

    def features(
        frames: Sequence[int], boxes: Sequence[np.ndarray]
    ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        return [
            pooled_features(model, read_image(f), (np.asarray(b, np.float64) * factor)[None])
            for f, b in zip(frames, boxes, strict=True)
        ]

    def learn(frames: list[int], boxes: list[np.ndarray]) -> PlaceScorer | None:
        if not frames:
            return None
        xs, ys = [], []
        for (positive, proposals, proposal_features), box in zip(
            features(frames, boxes), boxes, strict=True
        ):
            target = torch.as_tensor(np.asarray(box, np.float64) * factor, dtype=torch.float32)
            away = box_iou(target[None], proposals)[0] < NEGATIVE_IOU
            xs += [positive, proposal_features[away]]
            ys += [torch.ones(1), torch.zeros(int(away.sum()))]
        labels = torch.cat(ys)
        if labels.sum() == labels.numel():  # no negative: nothing tells the object apart
            return None
        w, b = fit_logistic(torch.cat(xs), labels, l2)

        def score(frames: list[int], boxes: list[np.ndarray]) -> np.ndarray:
            if not frames:
                return np.zeros(0, dtype=np.float64)
            x = torch.cat([f[0] for f in features(frames, boxes)])
            return torch.sigmoid(x @ w + b).double().numpy()

        return score

    return learn
