"""Colour agreement with the visual crop, on hand-made images."""

from __future__ import annotations

import numpy as np
import pytest

from egoloc.errors import InputError
from egoloc.retrieval.appearance import (
    box_pixels,
    colour_agreement,
    colour_histogram,
    crop_agreement,
)

RED, BLUE, WHITE = (200, 10, 10), (10, 10, 200), (250, 250, 250)


def _image() -> np.ndarray:
    """40 x 30: white, a red square at columns 5-14 / rows 5-14, a blue one at 25-34 / 5-14,
    and a half-red half-blue one at 5-14 / 18-27 (red on the left)."""
    im = np.full((30, 40, 3), WHITE, np.uint8)
    im[5:15, 5:15] = RED
    im[5:15, 25:35] = BLUE
    im[18:28, 5:10] = RED
    im[18:28, 10:15] = BLUE
    return im


def test_a_pixel_is_inside_a_box_when_its_centre_is():
    im = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    assert box_pixels(im, np.array([0.0, 0.0, 5.0, 4.0])).shape == (20, 3)
    # pixel centres at x + 0.5: of [0.6, 0.4, 2.5, 1.6], column 1 (1.5) is in, columns 0
    # (0.5) and 2 (2.5, on the right edge) are out; rows 0 (0.5) and 1 (1.5) are in
    px = box_pixels(im, np.array([0.6, 0.4, 2.5, 1.6]))
    np.testing.assert_array_equal(px, im[0:2, 1:2].reshape(-1, 3))
    assert box_pixels(im, np.array([10.0, 10.0, 20.0, 20.0])).shape == (0, 3)  # outside
    assert box_pixels(im, np.array([-3.0, -3.0, 1.0, 1.0])).shape == (1, 3)  # clipped


def test_the_histogram_counts_joint_colour_levels():
    px = np.array([[0, 0, 0], [255, 0, 0], [255, 0, 0], [130, 127, 255]], np.uint8)
    h = colour_histogram(px, 2)  # levels: v * 2 // 256, cell (r * 2 + g) * 2 + b
    expected = np.zeros(8)
    expected[0] = 1 / 4  # (0, 0, 0)
    expected[4] = 2 / 4  # (1, 0, 0)
    expected[5] = 1 / 4  # (1, 0, 1): 130 -> 1, 127 -> 0, 255 -> 1
    np.testing.assert_allclose(h, expected)
    assert colour_histogram(np.zeros((0, 3), np.uint8), 4).sum() == 0
    with pytest.raises(InputError, match="bins"):
        colour_histogram(px, 0)


def test_agreement_is_one_for_the_same_colours_and_zero_for_disjoint_ones():
    im = _image()
    red = colour_histogram(box_pixels(im, np.array([5, 5, 15, 15])), 4)
    boxes = np.array(
        [
            [7, 7, 12, 12],  # inside the red square: only red
            [25, 5, 35, 15],  # the blue square
            [5, 18, 15, 28],  # half red, half blue
            [50, 50, 60, 60],  # outside the image: no pixel
        ],
        dtype=np.float64,
    )
    a = colour_agreement(red, im, boxes, 4)
    # Bhattacharyya: sqrt(1 * 1) = 1; disjoint: 0; half red: sqrt(1 * 0.5) = 0.7071
    np.testing.assert_allclose(a, [1.0, 0.0, np.sqrt(0.5), 0.0], atol=1e-12)


def test_the_crop_agreement_reads_each_frame_and_scales_the_boxes():
    im = _image()
    read = []

    def read_image(frame: int) -> np.ndarray:
        read.append(frame)
        return im

    # boxes given in pixels twice the frame file's: scale 0.5
    agree = crop_agreement(im, np.array([5, 5, 15, 15]), read_image, 4, np.full(4, 0.5))
    np.testing.assert_allclose(agree(3, np.array([[14, 14, 24, 24], [50, 10, 70, 30]])), [1, 0])
    assert read == [3]
    with pytest.raises(InputError, match="visual crop"):
        crop_agreement(im, np.array([50, 50, 60, 60]), read_image, 4)
