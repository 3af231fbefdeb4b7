"""The depth network with random weights: shapes, positivity, checkpoint loading and errors;
the network as a depth source."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from egoloc.errors import InputError
from egoloc.models.depth_net import (
    ARCHS,
    DepthNet,
    NetworkDepth,
    default_weights_path,
    load_depth_model,
    network_input_size,
)


@pytest.fixture(scope="module")
def model() -> DepthNet:
    torch.manual_seed(0)
    return load_depth_model(None, arch="dpt_small")


def test_random_weights_are_logged_as_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="egoloc"):
        load_depth_model(None)
    assert any("RANDOM weights" in r.message for r in caplog.records)


def test_predict_shape_dtype_positive(model):
    image = np.random.default_rng(0).integers(0, 256, (45, 70, 3), dtype=np.uint8)
    depth = model.predict(image)
    assert depth.shape == (45, 70) and depth.dtype == np.float32
    assert np.all(np.isfinite(depth)) and depth.min() > 0 and depth.max() < model.max_depth
    # another input size changes the network's input, not the output's shape
    assert model.predict(image, input_size=28).shape == (45, 70)
    with pytest.raises(ValueError, match="uint8"):
        model.predict(image.astype(np.float32))


def test_forward_shape_and_position_embedding_grid(model):
    with torch.no_grad():
        out = model(torch.zeros(2, 3, 28, 42))
    assert out.shape == (2, 28, 42)
    assert model._pos_embed((37, 37)) is model.pretrained.pos_embed  # the trained grid
    assert model._pos_embed((2, 3)).shape == (1, 1 + 6, 384)
    with pytest.raises(ValueError, match="multiples of 14"):
        model(torch.zeros(1, 3, 30, 42))


def test_network_input_size():
    assert network_input_size(360, 480, None) == (364, 476)  # round(25.7), round(34.3) patches
    # Depth Anything's lower-bound resize: 518 / 360 = 1.4389 -> 518 x 690.7 -> 37 x 49 patches
    assert network_input_size(360, 480, 518) == (518, 686)
    # 500 x 375 at 518: 690.7 x 518 -> 49 x 37 patches; rounding down below 518 is refused
    assert network_input_size(375, 500, 518) == (518, 686)
    assert network_input_size(5, 5, None) == (14, 14)


def test_checkpoint_layout_is_depth_anything_v2(model):
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    # keys and shapes of depth_anything_v2_metric_hypersim_vits.pth (ViT-S/14 at 518 px,
    # DPT head with 64 features and reassembled channels 48, 96, 192, 384)
    expected = {
        "pretrained.cls_token": (1, 1, 384),
        "pretrained.pos_embed": (1, 1 + 37 * 37, 384),
        "pretrained.patch_embed.proj.weight": (384, 3, 14, 14),
        "pretrained.blocks.11.ls2.gamma": (384,),
        "pretrained.blocks.0.attn.qkv.weight": (1152, 384),
        "pretrained.norm.weight": (384,),
        "depth_head.projects.0.weight": (48, 384, 1, 1),
        "depth_head.resize_layers.0.weight": (48, 48, 4, 4),
        "depth_head.resize_layers.1.weight": (96, 96, 2, 2),
        "depth_head.resize_layers.3.weight": (384, 384, 3, 3),
        "depth_head.scratch.layer4_rn.weight": (64, 384, 3, 3),
        "depth_head.scratch.refinenet1.resConfUnit2.conv1.weight": (64, 64, 3, 3),
        "depth_head.scratch.refinenet4.out_conv.weight": (64, 64, 1, 1),
        "depth_head.scratch.output_conv1.weight": (32, 64, 3, 3),
        "depth_head.scratch.output_conv2.0.weight": (32, 32, 3, 3),
        "depth_head.scratch.output_conv2.2.weight": (1, 32, 1, 1),
    }
    assert {k: shapes.get(k) for k in expected} == expected
    assert not any(
        k.startswith(("pretrained.head", "depth_head.scratch.layer1_rn.bias")) for k in shapes
    )
    # the published size of Depth-Anything-V2-Small: 24.8M parameters
    assert sum(p.numel() for p in model.parameters()) == pytest.approx(24.8e6, rel=2e-3)


def test_checkpoint_round_trip(model, tmp_path):
    state = dict(model.state_dict())
    state["pretrained.mask_token"] = torch.zeros(1, 384)  # in the public file, unused here
    path = tmp_path / "depth.pth"
    torch.save({"state_dict": state}, path)
    loaded = load_depth_model(path)
    image = np.random.default_rng(1).integers(0, 256, (28, 28, 3), dtype=np.uint8)
    np.testing.assert_array_equal(loaded.predict(image), model.predict(image))
    # the network as a depth source: the median of its map inside the box
    est = NetworkDepth(loaded, shrink=1.0).object_depth(0, [0, 0, 28, 28], image)
    assert est.depth == pytest.approx(float(np.median(model.predict(image))))
    assert est.support == 28 * 28


def test_mismatched_or_unreadable_checkpoint_is_an_input_error(model, tmp_path):
    state = dict(model.state_dict())
    del state["depth_head.scratch.output_conv1.weight"]
    path = tmp_path / "partial.pth"
    torch.save(state, path)
    with pytest.raises(InputError, match="output_conv1.weight.*1 missing"):
        load_depth_model(path)
    text = tmp_path / "notes.pth"
    text.write_text("not a checkpoint")
    with pytest.raises(InputError, match="notes.pth.*state dict"):
        load_depth_model(text)


def test_missing_weights_error_names_the_file_and_where_to_put_it(tmp_path, monkeypatch):
    monkeypatch.setenv("EGOLOC_CACHE", str(tmp_path / "cache"))
    missing = tmp_path / "nowhere" / "weights.pth"
    with pytest.raises(InputError) as err:
        load_depth_model(missing)
    message = str(err.value)
    assert str(missing) in message
    assert ARCHS["dpt_small"].checkpoint in message
    assert str(tmp_path / "cache" / "depth" / ARCHS["dpt_small"].checkpoint) in message
    assert default_weights_path("dpt_base").name == "depth_anything_v2_metric_hypersim_vitb.pth"
    with pytest.raises(InputError, match="dpt_small"):
        load_depth_model(None, arch="dpt_tiny")


class MapModel:
    """A stand-in network whose prediction is a fixed map."""

    def __init__(self, depth: np.ndarray):
        self.depth = depth
        self.calls = []

    def predict(self, image, input_size=None):
        self.calls.append((image.shape, input_size))
        return self.depth


def test_network_depth_median_of_central_region():
    # background at 5 m, an object at 2 m in rows 10..19, columns 20..39, one NaN
    depth = np.full((40, 60), 5.0, np.float32)
    depth[10:20, 20:40] = 2.0
    depth[15, 30] = np.nan
    model = MapModel(depth)
    image = np.zeros((40, 60, 3), np.uint8)
    est = NetworkDepth(model, shrink=0.5, input_size=196).object_depth(9, [10, 5, 50, 25], image)
    assert est.depth == 2.0 and est.source == "network"
    assert est.support == 20 * 10 - 1  # columns 20..39, rows 10..19, one NaN
    assert model.calls == [((40, 60, 3), 196)]
    with pytest.raises(ValueError, match="needs the image"):
        NetworkDepth(model).object_depth(9, [10, 5, 50, 25])
