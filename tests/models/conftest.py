"""A tiny hand-made VQ2D world for model tests: two videos of one clip each, 10 frames of
128x96 noise with three striped rectangles drifting across, two queries per clip whose response
track is frames 2-5 and whose visual crop is in frame 9."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from egoloc.data.ego4d.records import ClipInfo, FrameBox, QueryKey
from egoloc.data.ego4d.vq2d import VQ2DQuery, write_vq2d
from egoloc.data.frames import FrameSource
from egoloc.data.manifest import Manifest
from egoloc.models.detector import DetectorConfig
from egoloc.models.siamese import HeadConfig

W, H, FRAMES = 128, 96, 10
COLOURS = [(230, 40, 40), (40, 200, 60), (50, 80, 230)]


def object_box(obj: int, frame: int) -> np.ndarray:
    x = 10 + 38 * obj + 2 * frame
    y = 20 + 20 * (obj % 2) + frame
    return np.array([x, y, x + 22, y + 18], dtype=np.float64)


def write_tiny_world(root: Path, seed: int = 0) -> Path:
    """Frames, ``vq2d.json`` and ``manifest.json`` under ``root``; returns ``root``."""
    rng = np.random.default_rng(seed)
    frames = FrameSource(root / "clips")
    queries, clips = [], {}
    for v in range(2):
        clip, video = f"clip-{v}", f"video-{v}"
        clips[clip] = ClipInfo(clip_uid=clip, video_uid=video, fps=5.0)
        background = rng.integers(60, 200, size=(H, W, 3), dtype=np.uint8)
        for f in range(FRAMES):
            image = background.copy()
            for obj, colour in enumerate(COLOURS):
                x1, y1, x2, y2 = object_box(obj, f).astype(int)
                image[y1:y2, x1:x2] = colour
                image[y1:y2:4, x1:x2] = 255 - np.array(colour) // (v + 1)
            path = frames.path(clip, f)
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))

        def box(obj: int, f: int) -> FrameBox:
            x1, y1, x2, y2 = object_box(obj, f)
            return FrameBox(f, x1, y1, x2, y2, original_width=W, original_height=H)

        for obj in range(2):
            queries.append(
                VQ2DQuery(
                    key=QueryKey(clip, obj, "1"),
                    video_uid=video,
                    query_frame=8,
                    visual_crop=box(obj, 9),
                    response_track=tuple(box(obj, f) for f in range(2, 6)),
                    object_title=f"object {obj}",
                )
            )
    write_vq2d(root / "vq2d.json", queries, clips, split="train")
    Manifest(root=root, vq2d=root / "vq2d.json", frames=frames).write()
    return root


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_world(tmp_path_factory.mktemp("tiny_world"))


TINY_DETECTOR = dict(
    backbone="resnet18",
    weights=None,
    num_proposals=20,
    roi_size=5,
    min_size=96,
    max_size=160,
    fpn_channels=16,
    returned_layers=(1, 2, 3),
    anchor_sizes=(16, 32, 64, 128),
)
TINY_HEAD = dict(in_channels=16, channels=16, hidden=32, embed_dim=16, groups=4)


@pytest.fixture(scope="session")
def tiny_detector_config() -> Callable[..., DetectorConfig]:
    """``(**changes) -> DetectorConfig``: the tiny detector of :data:`TINY_DETECTOR` with some
    fields changed."""
    return lambda **changes: DetectorConfig(**{**TINY_DETECTOR, **changes})


@pytest.fixture()
def tiny_configs() -> tuple[DetectorConfig, HeadConfig]:
    """A random-weight ResNet-18 detector (C=16, S=5, K=20) and a matching small head."""
    return DetectorConfig(**TINY_DETECTOR), HeadConfig(**TINY_HEAD)
