"""The models that ship in ``egoloc/assets``: small enough, loadable by their default names, the
head on the detector it was trained on, and scoring a frame for a crop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egoloc.models.detector import ASSETS_DIR, read_checkpoint
from egoloc.models.module import DEFAULT_CHECKPOINT, load_retrieval_model

SHIPPED = ["detector_synthetic.pt", "siamese_synthetic.pt"]


def test_the_shipped_weights_are_small_and_in_float16():
    total = 0
    for name in SHIPPED:
        path = ASSETS_DIR / name
        assert path.is_file(), f"{path} is not in this checkout"
        total += path.stat().st_size
        data, _ = read_checkpoint(path)
        floats = [v for v in data["state_dict"].values() if v.is_floating_point()]
        assert floats and all(v.dtype == torch.float16 for v in floats), name
    assert total <= 20e6


@pytest.fixture(scope="module")
def model():
    return load_retrieval_model()


def test_the_default_model_is_the_shipped_head_on_the_shipped_detector(model):
    data, _ = read_checkpoint(DEFAULT_CHECKPOINT)
    assert data["hyper_parameters"]["detector"]["weights"] == "asset:detector_synthetic.pt"
    # load_retrieval_model checks the detector's features against the head's record
    assert data["egoloc"]["detector_features"] == model.detector.features_fingerprint
    assert not model.head.training
    # the objectness weight chosen on the validation world (egoloc/assets/README.md)
    assert model.score_config.objectness_weight == pytest.approx(0.3)


def test_the_shipped_model_scores_a_frame(model):
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, size=(240, 320, 3), dtype=np.uint8)
    crop = model.prepare_crop(frame, np.array([100.0, 80.0, 140.0, 130.0]))
    query = model.embed_crops(crop[None])
    out = model.detector([torch.from_numpy(frame).permute(2, 0, 1).float() / 255])
    scores = model.score(query, out.features[0])
    k = model.detector.config.num_proposals
    assert scores.shape == (1, len(out.boxes[0])) and 0 < scores.shape[1] <= k
    assert torch.all((scores >= 0) & (scores <= 1))
