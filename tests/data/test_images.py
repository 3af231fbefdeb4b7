"""Frames and visual crops as tensors: the round trip, crop preprocessing and augmentation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egoloc.data.images import (
    CropAugment,
    augment_crop,
    crop_boxes,
    image_to_tensor,
    prepare_crop,
)
from egoloc.errors import InputError

W, H = 64, 48


@pytest.fixture()
def ramp() -> np.ndarray:
    return (np.arange(H * W * 3) % 251).astype(np.uint8).reshape(H, W, 3)


def test_image_to_tensor_round_trip(ramp):
    t = image_to_tensor(ramp)
    assert t.shape == (3, H, W) and t.dtype == torch.float32
    assert np.array_equal((t * 255).round().byte().permute(1, 2, 0).numpy(), ramp)
    with pytest.raises(ValueError, match="uint8"):
        image_to_tensor(ramp.astype(np.float32))


def test_prepare_crop_copies_the_grown_box(ramp):
    crop = prepare_crop(ramp, [10, 5, 18, 13], context=0, size=8)
    assert np.allclose(crop.permute(1, 2, 0).numpy() * 255, ramp[5:13, 10:18], atol=1e-3)
    crop = prepare_crop(ramp, [10, 5, 18, 13], context=2, size=12)
    assert np.allclose(crop.permute(1, 2, 0).numpy() * 255, ramp[3:15, 8:20], atol=1e-3)
    # a non-square box is stretched to the square; a box at the border repeats the border
    wide = prepare_crop(ramp, [0, 0, 32, 8], context=4, size=16)
    assert wide.shape == (3, 16, 16) and 0 <= wide.min() and wide.max() <= 1


def test_crop_boxes_cuts_each_box_as_the_visual_crop_is_cut():
    rng = np.random.default_rng(3)
    smooth = np.cumsum(np.cumsum(rng.integers(0, 3, (H, W, 3)), 0), 1)
    image = (smooth * 255 / smooth.max()).astype(np.uint8)
    # pixel-aligned, fractional, stretched, and grown past the frame's border on every side
    boxes = np.array(
        [
            [10, 5, 18, 13],
            [3.3, 7.7, 9.1, 30.4],
            [0, 0, 32, 8],
            [50.5, 30.2, 64, 48],
            [20, 0, 21, 48],
        ]
    )
    crops = crop_boxes(image_to_tensor(image), torch.tensor(boxes), context=4, size=12)
    assert crops.shape == (5, 3, 12, 12)
    for crop, box in zip(crops, boxes, strict=True):
        # the same samples; prepare_crop's warp rounds to uint8 (half a level)
        expected = prepare_crop(image, box, context=4, size=12)
        assert float((crop - expected).abs().max()) * 255 <= 0.51
    # context 0 on a pixel-aligned box copies its pixels exactly
    exact = crop_boxes(image_to_tensor(image), torch.tensor([[10.0, 5, 18, 13]]), 0, 8)[0]
    assert np.allclose(exact.permute(1, 2, 0).numpy() * 255, image[5:13, 10:18], atol=1e-3)


@pytest.mark.parametrize(
    "box", [[10, 10, 10, 20], [70, 10, 80, 20], [-20, -20, -1, -1], [0, 0, np.nan, 5]]
)
def test_bad_crop_boxes_are_refused(ramp, box):
    with pytest.raises(InputError, match="visual crop"):
        prepare_crop(ramp, box, context=0, size=8)


def test_augment_crop(ramp):
    box = [10, 5, 30, 25]
    none = CropAugment(rotation=0, scale=0, shift=0, brightness=0, contrast=0)
    plain = prepare_crop(ramp, box, 4, 16)
    torch.testing.assert_close(
        augment_crop(ramp, box, 4, 16, none, np.random.default_rng(1)), plain
    )
    a = augment_crop(ramp, box, 4, 16, CropAugment(), np.random.default_rng(7))
    b = augment_crop(ramp, box, 4, 16, CropAugment(), np.random.default_rng(7))
    c = augment_crop(ramp, box, 4, 16, CropAugment(), np.random.default_rng(8))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c) and not torch.allclose(a, plain)
    assert a.shape == (3, 16, 16) and 0 <= a.min() and a.max() <= 1
    # brightness alone scales the plain crop
    bright = CropAugment(rotation=0, scale=0, shift=0, brightness=0.5, contrast=0)
    out = augment_crop(ramp, box, 4, 16, bright, np.random.default_rng(3))
    factor = 1 + 0.5 * np.random.default_rng(3).uniform(-1, 1, size=6)[5]
    torch.testing.assert_close(out, (plain * factor).clamp(0, 1))
