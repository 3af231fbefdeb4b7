"""Training the synthetic detector: crop sampling keeps boxes on their objects, a short
training runs and its checkpoint loads frozen, recall is measured, configs are read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from egoloc.errors import InputError
from egoloc.models.detector import FrozenDetector, ProposalNet, save_detector_checkpoint
from egoloc.models.detector_train import (
    DetectorTraining,
    FrameTargets,
    _sample,
    configs_from_yaml,
    load_frames,
    proposal_recall,
    train_detector,
)

REPO = Path(__file__).resolve().parents[2]


def grey_boxes(boxes: list[list[int]], h: int = 80, w: int = 100) -> FrameTargets:
    image = np.zeros((h, w, 3), dtype=np.uint8)
    for g, (x1, y1, x2, y2) in enumerate(boxes):
        image[y1:y2, x1:x2] = 255 - 60 * g  # object g has its own grey level
    return FrameTargets(image, np.array(boxes, dtype=np.float32), np.arange(len(boxes)))


def test_crops_keep_boxes_on_their_objects():
    frame = grey_boxes([[10, 10, 30, 30], [60, 40, 90, 70], [0, 70, 4, 80]])
    cfg = DetectorTraining(crop=48, brightness=0.0, min_side=3.0)
    rng = np.random.default_rng(0)
    kept = 0
    for _ in range(40):
        image, boxes, ids = _sample(frame, cfg, rng)
        assert image.shape == (3, 48, 48) and ids.shape == (len(boxes),)
        # every white pixel belongs to some box, and every box is (mostly) white
        for (x1, y1, x2, y2), g in zip(boxes.round().int().tolist(), ids.tolist(), strict=True):
            assert 0 <= x1 < x2 <= 48 and 0 <= y1 < y2 <= 48
            assert min(x2 - x1, y2 - y1) >= 3
            # the box covers its own object (and keeps its instance index)
            inside = image[0, y1:y2, x1:x2] * 255
            assert torch.allclose(inside, torch.full_like(inside, 255 - 60 * g), atol=1)
        kept += len(boxes)
    assert kept > 0


def test_short_training_checkpoint_loads_frozen(tmp_path, tiny_configs):
    config = tiny_configs[0]
    frames = [grey_boxes([[10, 10, 30, 30], [60, 40, 90, 70]]) for _ in range(3)]
    cfg = DetectorTraining(steps=2, batch_size=2, crop=64, warmup_steps=1)
    net, figures = train_detector(config, frames, cfg, val=frames[:1])
    assert 0.0 <= figures["val_proposal_recall"] <= 1.0 and figures["train_seconds"] > 0
    path = save_detector_checkpoint(tmp_path / "det.pt", net, figures=figures)
    frozen = FrozenDetector(type(config)(**{**config.__dict__, "weights": str(path)}))
    w = net.state_dict()["backbone.body.layer1.0.conv1.weight"].half().float()
    torch.testing.assert_close(frozen.net.state_dict()["backbone.body.layer1.0.conv1.weight"], w)
    # trained BatchNorm in eval mode and the frozen copy's FrozenBatchNorm propose the same
    net.load_state_dict(frozen.net.state_dict(), strict=False)
    net.eval()
    images = [torch.rand(3, 80, 100)]
    with torch.no_grad():
        a, b = net.propose(images), frozen.net.propose(images)
    torch.testing.assert_close(a[2][0], b[2][0])
    torch.testing.assert_close(a[3][0], b[3][0])
    assert proposal_recall(net, frames) == proposal_recall(frozen.net, frames)


def test_config_from_yaml(tmp_path):
    cfg, crop = configs_from_yaml(REPO / "configs" / "train_synthetic_cpu.yaml")
    assert cfg.weights is None and cfg.p3_key == "1" and crop.size > 0
    (tmp_path / "bad.yaml").write_text("model: {detector: {backbone: resnet18, colour: 3}}")
    with pytest.raises(InputError, match="colour"):
        configs_from_yaml(tmp_path / "bad.yaml")
    with pytest.raises(InputError, match="existing"):
        configs_from_yaml(tmp_path / "missing.yaml")


@pytest.mark.slow
def test_load_frames_of_a_synthetic_world(tmp_path):
    from egoloc.data.synthetic.export import generate_world
    from egoloc.data.synthetic.settings import WorldSettings
    from egoloc.data.synthetic.truth import load_clip_truth

    settings = WorldSettings(
        scenes=1,
        clips_per_scene=1,
        frames=6,
        queries_per_clip=0,
        width=96,
        height=72,
        renderings_per_scan=0,
    )
    manifest = generate_world(tmp_path / "world", 3, settings)
    frames = load_frames([manifest.root], min_visible=0.5, min_side=2.0)
    assert len(frames) == 6 and frames[0].image.shape == (72, 96, 3)
    clip = next(p.name for p in manifest.ground_truth.iterdir() if p.is_dir())
    truth = load_clip_truth(manifest, clip)
    expected = [
        b for b, vis in truth.boxes(0).values() if vis >= 0.5 and min(b[2] - b[0], b[3] - b[1]) >= 2
    ]
    assert len(frames[0].boxes) == len(expected)


def test_init_from_a_checkpoint_with_other_anchors(tmp_path, tiny_configs):
    config = tiny_configs[0]
    old = ProposalNet(config, norm_layer=torch.nn.BatchNorm2d)
    path = save_detector_checkpoint(tmp_path / "old.pt", old)
    wider = type(config)(**{**config.__dict__, "anchor_scales": (1.0, 1.5)})
    frames = [grey_boxes([[10, 10, 30, 30]])]
    cfg = DetectorTraining(
        steps=1, batch_size=1, crop=64, lr=0.0, warmup_steps=1, appearance_weight=0
    )
    net, _ = train_detector(wider, frames, cfg, init=path)
    key = "backbone.body.layer1.0.conv1.weight"
    torch.testing.assert_close(net.state_dict()[key], old.state_dict()[key].half().float())
    assert net.rpn.head.cls_logits.weight.shape[0] == 2 * old.rpn.head.cls_logits.weight.shape[0]


def test_an_rpn_only_round_keeps_the_features_and_trains_the_proposals(tmp_path, tiny_configs):
    config = tiny_configs[0]
    frames = [grey_boxes([[10, 10, 30, 30], [60, 40, 90, 70]]) for _ in range(3)]
    first, _ = train_detector(
        config, frames, DetectorTraining(steps=2, batch_size=2, crop=64, warmup_steps=1)
    )  # trained BatchNorm statistics, which the round must not move
    path = save_detector_checkpoint(tmp_path / "det.pt", first)
    cfg = DetectorTraining(
        steps=3, batch_size=2, crop=64, lr=1e-2, warmup_steps=1, appearance_weight=0, rpn_only=True
    )
    net, _ = train_detector(config, frames, cfg, init=path)
    again = save_detector_checkpoint(tmp_path / "det_rpn.pt", net)
    before = FrozenDetector(type(config)(**{**config.__dict__, "weights": str(path)}))
    after = FrozenDetector(type(config)(**{**config.__dict__, "weights": str(again)}))
    assert before.features_fingerprint == after.features_fingerprint
    assert before.fingerprint != after.fingerprint
    old, new = before.net.rpn.state_dict(), after.net.rpn.state_dict()
    assert any(not torch.equal(old[k], new[k]) for k in old)
    with pytest.raises(InputError, match="init"):
        train_detector(config, frames, cfg)
    with pytest.raises(InputError, match="appearance_weight"):
        train_detector(config, frames, DetectorTraining(rpn_only=True), init=path)


def test_the_command_line_takes_every_training_setting():
    import argparse

    from egoloc.models.detector_train import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--config", "c.yaml", "--data", "w", "--out", "o.pt"]
    args = parser.parse_args(base)
    assert args.rpn_only is False and args.steps == DetectorTraining().steps
    args = parser.parse_args([*base, "--rpn-only", "--steps", "5", "--appearance-weight", "0"])
    assert args.rpn_only is True and args.steps == 5 and args.appearance_weight == 0.0
    assert parser.parse_args([*base, "--no-rpn-only"]).rpn_only is False
