"""Labelling, hard-negative mining and retrieval metrics on hand-made boxes and scores."""

from __future__ import annotations

import math

import pytest
import torch

from egoloc.models.labels import (
    average_precision,
    label_matrix,
    mined_bce,
    retrieval_hits,
    select_terms,
    size_groups,
)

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
    labels = torch.tensor([[1, 0, 0, 0, 0, 0, -1], [0, 1, 1, -1, 0, 0, 0]])
    logits = torch.tensor([[0.0, 5.0, -1.0, 3.0, 4.0, -2.0, 9.0], [1.0, 0, 0, 9, 2, 3, -4]])
    mask = select_terms(logits, labels, num_negatives=2)
    assert mask[0].tolist() == [True, True, False, False, True, False, False]
    assert mask[1].tolist() == [False, True, True, False, True, True, False]
    assert select_terms(logits, labels, num_negatives=64).tolist() == (labels >= 0).tolist()


def test_mined_bce_known_answer():
    """Logits 0 give BCE log 2 for every pair: f log2 + (1 - f) log2 = log 2; with one
    positive at logit +inf-ish the positive term vanishes."""
    labels = torch.tensor([[1, 0, 0, -1]])
    zeros = torch.zeros(1, 4)
    assert float(mined_bce(zeros, labels, 64, 0.25)) == pytest.approx(math.log(2))
    logits = torch.tensor([[30.0, 0.0, math.log(3), 50.0]])
    # negatives: BCE(0) = log 2, BCE(log 3) = log 4; mean = 1.5 log 2; positive ~ 0
    expected = 0.75 * 1.5 * math.log(2)
    assert float(mined_bce(logits, labels, 64, 0.25)) == pytest.approx(expected, rel=1e-6)
    # only the hardest negative (log 3): 0.75 * log 4
    assert float(mined_bce(logits, labels, 1, 0.25)) == pytest.approx(0.75 * math.log(4), rel=1e-6)
    # the positives' weight does not depend on how many negatives there are
    few = mined_bce(torch.tensor([[-1.0, 0.0]]), torch.tensor([[1, 0]]), 64, 0.5)
    many = mined_bce(torch.tensor([[-1.0] + [0.0] * 9]), torch.tensor([[1] + [0] * 9]), 64, 0.5)
    torch.testing.assert_close(few, many)
    with pytest.raises(ValueError):
        mined_bce(zeros, labels, positive_fraction=1.0)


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


def test_size_groups_by_the_side_of_the_box():
    boxes = torch.tensor(
        [
            [0.0, 0.0, 10.0, 20.0],  # side sqrt(200) = 14.1
            [5.0, 5.0, 21.0, 21.0],  # 16: the lower bound is in its group
            [0.0, 0.0, 32.0, 31.0],  # sqrt(992) = 31.5
            [0.0, 0.0, 32.0, 32.0],  # 32
            [3.0, 3.0, 3.0, 9.0],  # zero width: side 0
        ]
    )
    assert size_groups(boxes) == ["lt16px", "16to32px", "16to32px", "ge32px", "lt16px"]
