"""FrozenDetector: shapes, dtypes, box frame, frozen state, weights loading and its errors."""

from __future__ import annotations

import pytest
import torch

from egoloc.errors import InputError
from egoloc.models.detector import (
    COCO_CHECKPOINT,
    DetectorConfig,
    FrozenDetector,
    ProposalNet,
    save_detector_checkpoint,
)


@pytest.fixture(scope="module")
def detector(tiny_detector_config) -> FrozenDetector:
    torch.manual_seed(0)
    return FrozenDetector(tiny_detector_config())


def test_proposals_and_features_shapes(detector):
    images = [torch.rand(3, 96, 128), torch.rand(3, 150, 100)]
    out = detector(images)
    assert len(out.boxes) == len(out.objectness) == len(out.features) == 2
    for image, boxes, obj, feats in zip(
        images, out.boxes, out.objectness, out.features, strict=True
    ):
        k = boxes.shape[0]
        assert 0 < k <= 20
        assert boxes.shape == (k, 4) and boxes.dtype == torch.float32
        assert obj.shape == (k,) and feats.shape == (k, 16, 5, 5)
        assert feats.dtype == torch.float32 and not feats.requires_grad
        # original-frame pixels (the second image was resized by 96/100 internally)
        h, w = image.shape[-2:]
        assert boxes[:, 0].min() >= 0 and boxes[:, 2].max() <= w + 1e-3
        assert boxes[:, 3].max() <= h + 1e-3
        assert torch.all(boxes[:, 2] >= boxes[:, 0]) and torch.all(boxes[:, 3] >= boxes[:, 1])
        assert torch.all((obj >= 0) & (obj <= 1))
        assert torch.all(obj[:-1] >= obj[1:])  # sorted by objectness


def test_extra_boxes_match_the_proposal_features(detector):
    image = torch.rand(3, 120, 160)
    out = detector([image])
    again = detector([image], extra_boxes=[out.boxes[0][:3]])
    torch.testing.assert_close(again.extra_features[0], out.features[0][:3], atol=1e-4, rtol=1e-4)


def test_internal_resize_is_undone(tiny_detector_config):
    """A 64 px frame upscaled inside the detector (min_size 128) gives the boxes and features of
    the same frame upscaled beforehand, divided by two: boxes come back in original pixels and
    extra boxes are taken to the resized frame."""
    torch.manual_seed(1)
    det = FrozenDetector(tiny_detector_config(min_size=128, max_size=1000))
    image = torch.rand(3, 64, 64)
    big = torch.nn.functional.interpolate(image[None], scale_factor=2, mode="bilinear")[0]
    box = torch.tensor([[16.0, 8.0, 48.0, 40.0]])
    a = det([image], extra_boxes=[box])
    b = det([big], extra_boxes=[box * 2])
    torch.testing.assert_close(a.boxes[0] * 2, b.boxes[0], atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(a.extra_features[0], b.extra_features[0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(a.features[0], b.features[0], atol=1e-4, rtol=1e-4)


def test_crop_features(detector):
    crops = torch.rand(4, 3, 48, 48)
    f = detector.crop_features(crops)
    assert f.shape == (4, 16, 5, 5) and f.dtype == torch.float32
    # each crop alone gives the same feature (no batch coupling)
    torch.testing.assert_close(detector.crop_features(crops[2:3])[0], f[2], atol=1e-5, rtol=1e-5)


def test_always_frozen(detector):
    detector.train()
    assert not detector.training and not detector.net.training
    assert not any(p.requires_grad for p in detector.parameters())


def test_bad_images_are_refused(detector):
    with pytest.raises(ValueError, match="images\\[0\\]"):
        detector([torch.rand(96, 128, 3).permute(2, 0, 1)[:1]])


def test_checkpoint_round_trip_fp16(tmp_path, tiny_detector_config):
    torch.manual_seed(2)
    net = ProposalNet(tiny_detector_config(), norm_layer=torch.nn.BatchNorm2d)
    path = save_detector_checkpoint(tmp_path / "det.pt", net)
    det = FrozenDetector(tiny_detector_config(weights=str(path)))
    w = net.state_dict()["backbone.body.layer1.0.conv1.weight"]
    torch.testing.assert_close(
        det.net.state_dict()["backbone.body.layer1.0.conv1.weight"], w.half().float()
    )
    assert det.fingerprint != "random"


def test_checkpoint_of_another_architecture_is_refused(tmp_path, tiny_detector_config):
    net = ProposalNet(tiny_detector_config(), norm_layer=torch.nn.BatchNorm2d)
    path = save_detector_checkpoint(tmp_path / "det.pt", net)
    with pytest.raises(InputError, match="fpn_channels"):
        FrozenDetector(tiny_detector_config(weights=str(path), fpn_channels=32))
    torch.save({"backbone.body.conv1.weight": torch.zeros(1)}, tmp_path / "plain.pt")
    with pytest.raises(InputError, match="state_dict"):
        FrozenDetector(tiny_detector_config(weights=str(tmp_path / "plain.pt")))


def test_missing_coco_weights_name_the_file(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    with pytest.raises(InputError) as e:
        FrozenDetector(DetectorConfig(weights="coco"))
    assert COCO_CHECKPOINT in str(e.value) and str(tmp_path / "checkpoints") in str(e.value)
    assert "https://download.pytorch.org" in str(e.value)


def test_coco_layout_loads(tmp_path, monkeypatch, tiny_detector_config):
    """A torchvision-layout state dict (with roi_heads keys) at the COCO path loads."""
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    cfg = tiny_detector_config()
    state = ProposalNet(cfg).state_dict()
    state["roi_heads.box_predictor.cls_score.weight"] = torch.zeros(91, 1024)
    (tmp_path / "checkpoints").mkdir()
    torch.save(state, tmp_path / "checkpoints" / COCO_CHECKPOINT)
    det = FrozenDetector(tiny_detector_config(weights="coco"))
    assert det.fingerprint != "random"


def test_bad_config_is_refused(tiny_detector_config):
    with pytest.raises(InputError, match="anchor_sizes"):
        tiny_detector_config(anchor_sizes=(16, 32))
    with pytest.raises(InputError, match="returned_layers"):
        tiny_detector_config(returned_layers=(3, 4), anchor_sizes=(16, 32, 64))
    with pytest.raises(InputError, match="backbone"):
        tiny_detector_config(backbone="vgg16")


def test_anchor_scales_multiply_anchors_per_location(tiny_detector_config):
    cfg = tiny_detector_config(anchor_scales=(1.0, 1.5), aspect_ratios=(0.5, 1.0, 2.0))
    net = ProposalNet(cfg)
    assert net.rpn.anchor_generator.num_anchors_per_location() == [6] * 4
    assert net.rpn.anchor_generator.sizes[0] == (16.0, 24.0)
    out = FrozenDetector(cfg)([torch.rand(3, 96, 128)])
    assert out.boxes[0].shape[1] == 4
