"""The classifier of an object against its surroundings (egoloc.retrieval.presence)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egoloc.models.module import load_retrieval_model
from egoloc.retrieval.presence import fit_logistic, place_learner, pooled_features

H, W = 120, 160
BOX = np.array([70.0, 50.0, 94.0, 74.0])  # where the object stands in the reference frames


def test_both_classes_weigh_alike_so_one_positive_is_not_drowned_by_many_negatives():
    # one positive at x = 1, nine negatives at x = -1: weighted alike, the boundary is midway
    x = torch.tensor([[1.0]] + [[-1.0]] * 9)
    y = torch.tensor([1.0] + [0.0] * 9)
    w, b = fit_logistic(x, y, l2=1e-2)
    assert float(b) == pytest.approx(0.0, abs=1e-4) and float(w[0]) > 1.0
    # the optimum of 0.5 softplus(-w) + 0.5 softplus(-w) + 0.01 w^2: sigmoid(-w) = 0.02 w
    assert float(torch.sigmoid(-w[0])) == pytest.approx(0.02 * float(w[0]), rel=1e-3)


def _frame(seed: int, with_object: bool) -> np.ndarray:
    """A grey textured wall; with the object, a saturated red and yellow checked square on it."""
    rng = np.random.default_rng(seed)
    image = (110 + 30 * rng.random((H, W, 1))).repeat(3, 2).astype(np.uint8)
    if with_object:
        x1, y1, x2, y2 = BOX.astype(int)
        square = np.zeros((y2 - y1, x2 - x1, 3), np.uint8)
        square[..., 0] = 230
        checks = (np.add.outer(np.arange(y2 - y1) // 6, np.arange(x2 - x1) // 6) % 2).astype(bool)
        square[checks, 1] = 220
        image[y1:y2, x1:x2] = square
    return image


def test_the_learnt_place_tells_the_object_from_the_same_place_without_it(tiny_model):
    torch.manual_seed(0)
    model = load_retrieval_model(tiny_model)
    frames = {f: _frame(f, with_object=f < 6) for f in range(8)}  # 6, 7: the object is gone
    scale = np.array([2.0, 2.0, 2.0, 2.0])  # the boxes come in pixels of a frame twice as large
    learn = place_learner(model, frames.__getitem__, scale)
    assert learn([], []) is None
    score = learn([0, 1, 2, 3], [BOX / 2] * 4)
    assert score is not None
    p = score([4, 5, 6, 7], [BOX / 2] * 4)
    assert p.shape == (4,) and np.all((p >= 0) & (p <= 1))
    assert p[:2].min() > 0.5 > p[2:].max()
    assert score([], []).shape == (0,)


def test_pooled_features_are_unit_vectors_of_the_proposals_and_the_boxes_asked_for(tiny_model):
    model = load_retrieval_model(tiny_model)
    boxes, proposals, features = pooled_features(model, _frame(0, True), np.stack([BOX, BOX + 8]))
    assert boxes.shape[0] == 2 and features.shape == (proposals.shape[0], boxes.shape[1])
    np.testing.assert_allclose(boxes.norm(dim=1).numpy(), 1.0, rtol=1e-5)
    np.testing.assert_allclose(features.norm(dim=1).numpy(), 1.0, rtol=1e-5)
