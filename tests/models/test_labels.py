"""Labelling, hard-negative mining and retrieval metrics on hand-made boxes and scores."""

from __future__ import annotations

import math

import pytest
import torch

from egoloc.models.labels import average_precision, label_matrix, retrieval_hits, select_terms

GT = torch.tensor([[0.0, 0.0, 10.0, 10.0], [100.0, 100.0, 120.0, 110.0], [0.0, 0.0, 4.0, 4.0]])


def test_labels_by_iou_and_group():
    boxes = [
        # IoU with GT[0]: 1.0, 0.5 exactly (0..10 x 0..5 -> 50/100), 0.49 (0..10 x 0..4.9), 0
        torch.tensor(
            [
                [0.0, 0.0, 10.0, 10.0],
                [0.0, 0.0, 10.0, 5.0],
                [0.0, 0.0, 10.0, 4.9],
                [50.0, 50, 60, 60],
            ]
        ),
        torch.tensor([[100.0, 100.0, 120.0, 110.0], [0.0, 0.0, 10.0, 10.0]]),
        torch.tensor([[0.0, 0.0, 4.0, 4.0]]),
    ]
    groups = torch.tensor([0, 1, 0])
    labels = label_matrix(boxes, GT, groups)
    assert labels.shape == (3, 7)
    assert labels[0].tolist() == [1, 1, 0, 0, 0, 0, -1]  # sample 2 is the same video: ignored
    assert labels[1].tolist() == [0, 0, 0, 0, 1, 0, 0]  # other videos: negatives
    assert labels[2].tolist() == [-1, -1, -1, -1, 0, 0, 1]
    no_cross = label_matrix(boxes, GT, groups, cross_batch=False)
    assert no_cross[1].tolist() == [-1, -1, -1, -1, 1, 0, -1]


def test_hardest_negatives_are_kept():
    labels = torch.tensor([[1, 0, 0, 0, 0, 0, -1]])
    logits = torch.tensor([[0.0, 5.0, -1.0, 3.0, 4.0, -2.0, 9.0]])
    mask = select_terms(logits, labels, num_negatives=2, positive_fraction=1 / 3)
    assert mask[0].tolist() == [True, True, False, False, True, False, False]


def test_positive_fraction_caps_positives():
    labels = torch.tensor([[1] * 10 + [0] * 6])
    logits = torch.zeros(1, 16)
    g = torch.Generator().manual_seed(0)
    mask = select_terms(logits, labels, num_negatives=4, positive_fraction=0.2, generator=g)
    assert int(mask[0, 10:].sum()) == 4  # the negatives kept
    assert int(mask[0, :10].sum()) == 1  # 0.2 / 0.8 * 4 = 1 positive
    mask = select_terms(logits, labels, num_negatives=4, positive_fraction=0.5, generator=g)
    assert int(mask[0, :10].sum()) == 4
    # fewer positives than the cap: all of them; ignored pairs never enter
    labels = torch.tensor([[1, -1, 0, 0, 0]])
    mask = select_terms(torch.zeros(1, 5), labels, num_negatives=64, positive_fraction=0.25)
    assert mask[0].tolist() == [True, False, True, True, True]
    with pytest.raises(ValueError):
        select_terms(logits, labels, positive_fraction=1.0)


def test_average_precision_known_answers():
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6])
    assert average_precision(scores, torch.tensor([1, 0, 1, 0])) == pytest.approx((1 + 2 / 3) / 2)
    assert average_precision(scores, torch.tensor([0, 0, 0, 1])) == pytest.approx(0.25)
    assert average_precision(scores, torch.tensor([1, 1, 0, 0])) == pytest.approx(1.0)
    assert math.isnan(average_precision(scores, torch.zeros(4)))


def test_retrieval_hits():
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0], [20.0, 20.0, 30.0, 30.0]])
    gt = torch.tensor([0.0, 0.0, 10.0, 9.0])
    top1, recalled, labels = retrieval_hits(torch.tensor([0.2, 0.7]), boxes, gt)
    assert (top1, recalled, labels.tolist()) == (False, True, [True, False])
    top1, recalled, _ = retrieval_hits(torch.tensor([0.9, 0.7]), boxes, gt)
    assert top1 and recalled
    assert retrieval_hits(torch.zeros(0), torch.zeros(0, 4), gt)[:2] == (False, False)
