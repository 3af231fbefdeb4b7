"""Training targets of the Siamese head and the retrieval metrics of its validation.

Labels (owned here): a proposal is positive for a query when its IoU with the query's
ground-truth box in the same frame is ``>= iou_threshold`` (0.5), negative otherwise. Across a
batch, a proposal of another sample is a negative for a query only when the two samples belong
to different groups (videos): inside one video the other frame may show the queried object, so
such pairs are ignored. A label matrix holds ``1`` (positive), ``0`` (negative) and ``-1``
(ignored).

Mining and loss: for each query keep every positive and the ``num_negatives`` negatives with
the highest logits (the hardest); the binary cross-entropy of the positives weighs
``positive_fraction`` of the loss and that of the negatives the rest, however few positives a
frame has.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops import box_iou

POSITIVE, NEGATIVE, IGNORED = 1, 0, -1

SIZE_GROUPS: dict[str, tuple[float, float]] = {
    "lt16px": (0.0, 16.0),
    "16to32px": (16.0, 32.0),
    "ge32px": (32.0, float("inf")),
}
"""Object size groups of the validation metrics, by the ground-truth box's side
``sqrt(width * height)`` in frame pixels: ``[low, high)``. Under 16 px an object covers about
two cells of p3 (stride 8) when the detector keeps the frame's scale, which is where its recall
and the head's ranking fail first."""


def label_matrix(
    boxes: list[Tensor],
    gt_boxes: Tensor,
    groups: Tensor,
    iou_threshold: float = 0.5,
    cross_batch: bool = True,
) -> Tensor:
    """Labels of every (query, proposal) pair of a batch.

    Args:
        boxes: per sample ``(N_i, 4)`` candidate boxes, x1, y1, x2, y2.
        gt_boxes: ``(B, 4)`` each sample's ground-truth box.
        groups: ``(B,)`` integer group (video) of each sample.
        iou_threshold: IoU at or above which a proposal is positive.
        cross_batch: use other groups' proposals as negatives (else they are ignored).

    Returns:
        ``(B, sum N_i)`` int64 in ``{1, 0, -1}``; columns follow the concatenated ``boxes``.
    """
    b = len(boxes)
    if gt_boxes.shape != (b, 4) or groups.shape != (b,):
        raise ValueError(
            f"gt_boxes {tuple(gt_boxes.shape)} / groups {tuple(groups.shape)} for {b} samples"
        )
    sizes = [len(x) for x in boxes]
    owner = torch.repeat_interleave(
        torch.arange(b, device=gt_boxes.device), torch.tensor(sizes, device=gt_boxes.device)
    )
    other = NEGATIVE if cross_batch else IGNORED
    labels = torch.where(groups[:, None] != groups[owner][None, :], other, IGNORED)
    start = 0
    for i, x in enumerate(boxes):
        iou = box_iou(gt_boxes[i : i + 1].to(x), x)[0]
        labels[i, start : start + len(x)] = (iou >= iou_threshold).long()
        start += len(x)
    return labels


def select_terms(logits: Tensor, labels: Tensor, num_negatives: int = 64) -> Tensor:
    """Which (query, proposal) pairs enter the loss: every positive and, per query, the
    ``num_negatives`` negatives with the highest logits (the hardest).

    Args:
        logits: ``(B, N)`` scores (only their order among negatives matters).
        labels: ``(B, N)`` in ``{1, 0, -1}`` (:func:`label_matrix`).
        num_negatives: hardest negatives kept per query.

    Returns:
        ``(B, N)`` bool mask.
    """
    mask = labels == POSITIVE
    for q in range(labels.shape[0]):
        neg = torch.nonzero(labels[q] == NEGATIVE).flatten()
        if len(neg) > num_negatives:
            neg = neg[logits[q, neg].topk(num_negatives).indices]
        mask[q, neg] = True
    return mask


def mined_bce(
    logits: Tensor, labels: Tensor, num_negatives: int = 64, positive_fraction: float = 0.25
) -> Tensor:
    """Binary cross-entropy over all positives and the hardest negatives, positives weighing
    ``positive_fraction`` of the loss: ``f * mean(BCE of positives) + (1 - f) * mean(BCE of
    kept negatives)`` (a term without pairs counts 0).

    Args:
        logits: ``(B, N)``.
        labels: ``(B, N)`` in ``{1, 0, -1}``.
        num_negatives: hardest negatives kept per query.
        positive_fraction: the positives' share of the loss, in (0, 1).

    Returns:
        A scalar.
    """
    if not 0.0 < positive_fraction < 1.0:
        raise ValueError(f"positive_fraction must be in (0, 1), got {positive_fraction}")
    mask = select_terms(logits.detach(), labels, num_negatives)
    bce = F.binary_cross_entropy_with_logits(
        logits, labels.clamp(min=0).to(logits), reduction="none"
    )
    pos, neg = mask & (labels == POSITIVE), mask & (labels == NEGATIVE)
    loss = logits.new_zeros(())
    if pos.any():
        loss = loss + positive_fraction * bce[pos].mean()
    if neg.any():
        loss = loss + (1.0 - positive_fraction) * bce[neg].mean()
    return loss


def average_precision(scores: Tensor, labels: Tensor) -> float:
    """Non-interpolated average precision: the mean, over positives, of the precision at
    each positive's rank (ties broken by order). ``nan`` without positives.

    Args:
        scores: ``(N,)``.
        labels: ``(N,)`` bool or {0, 1}.
    """
    labels = labels.bool().flatten()
    if not labels.any():
        return float("nan")
    order = torch.argsort(scores.flatten(), descending=True, stable=True)
    hits = labels[order].double()
    precision = hits.cumsum(0) / torch.arange(
        1, len(hits) + 1, dtype=torch.float64, device=hits.device
    )
    return float((precision * hits).sum() / hits.sum())


def retrieval_hits(
    scores: Tensor, boxes: Tensor, gt_box: Tensor, iou_threshold: float = 0.5
) -> tuple[bool, bool, Tensor]:
    """Per frame: is the top-scoring proposal correct, is any proposal correct, and the labels.

    Args:
        scores: ``(K,)`` the query's scores of the frame's proposals.
        boxes: ``(K, 4)`` the proposals.
        gt_box: ``(4,)`` the object's box in that frame.

    Returns:
        ``(top1_correct, recalled, labels (K,) bool)`` with correct meaning IoU >= threshold.
    """
    if len(boxes) == 0:
        return False, False, torch.zeros(0, dtype=torch.bool, device=boxes.device)
    labels = box_iou(gt_box[None].to(boxes), boxes)[0] >= iou_threshold
    return bool(labels[scores.argmax()]), bool(labels.any()), labels


def size_groups(boxes: Tensor) -> list[str]:
    """The :data:`SIZE_GROUPS` name of each box ``(N, 4)`` x1, y1, x2, y2 (pixels)."""
    sides = (boxes[:, 2] - boxes[:, 0]).clamp(min=0) * (boxes[:, 3] - boxes[:, 1]).clamp(min=0)
    out = []
    for side in sides.sqrt().tolist():
        out.append(next(name for name, (lo, hi) in SIZE_GROUPS.items() if lo <= side < hi))
    return out
