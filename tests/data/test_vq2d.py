"""VQ2D training samples: sample loading and its skipped inputs, the Dataset's items and
collate."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from egoloc.data.ego4d.records import ClipInfo, FrameBox, QueryKey
from egoloc.data.ego4d.vq2d import VQ2DQuery, write_vq2d
from egoloc.data.frames import FrameSource
from egoloc.data.images import CropAugment
from egoloc.data.vq2d import VQ2DSamples, VQ2DSource, collate, load_samples
from egoloc.errors import InputError

W, H = 64, 48


def write_world(root: Path, frame_size: tuple[int, int] = (W, H)) -> Path:
    """Two clips: clip a (video 1) with a good query, a query whose crop lies outside the frame
    and a track box outside the frame; clip b (video 2) whose frame 3 is missing."""
    frames = FrameSource(root / "frames")
    rng = np.random.default_rng(0)
    for clip in ("a", "b"):
        for f in range(6):
            if clip == "b" and f == 3:
                continue
            p = frames.path(clip, f)
            p.parent.mkdir(parents=True, exist_ok=True)
            image = rng.integers(0, 255, (frame_size[1], frame_size[0], 3), dtype=np.uint8)
            cv2.imwrite(str(p), image)

    def box(f: int, x: float = 10, y: float = 10) -> FrameBox:
        return FrameBox(f, x, y, x + 12, y + 10, original_width=W, original_height=H)

    def query(clip: str, ai: int, crop: FrameBox, track: list[FrameBox]) -> VQ2DQuery:
        return VQ2DQuery(QueryKey(clip, ai, "1"), f"video-{clip}", 5, crop, tuple(track), "thing")

    queries = [
        query("a", 0, box(5), [box(1), box(2), box(3, x=100)]),  # third box right of the frame
        query("a", 1, box(5, x=200), [box(1)]),  # crop outside its frame
        query("b", 0, box(5), [box(2), box(3), box(4)]),  # frame 3 missing
    ]
    clips = {c: ClipInfo(c, f"video-{c}", fps=5.0) for c in ("a", "b")}
    write_vq2d(root / "vq2d.json", queries, clips, split="train")
    return root


def test_load_samples_skips_and_counts(tmp_path, caplog):
    root = write_world(tmp_path)
    with caplog.at_level(logging.WARNING, logger="egoloc"):
        queries, samples = load_samples(
            [VQ2DSource.parse(root / "vq2d.json", str(root / "frames"))]
        )
    assert [str(q.key) for q in queries] == [str(QueryKey("a", 0, "1")), str(QueryKey("b", 0, "1"))]
    assert [(s.query, s.box.frame_number) for s in samples] == [(0, 1), (0, 2), (1, 2), (1, 4)]
    assert queries[0].group != queries[1].group
    text = caplog.text
    assert "skipped 1: response-track box outside its frame" in text
    assert "skipped 1: visual crop outside its frame" in text
    assert "skipped 1: response-track frame missing" in text
    _, thin = load_samples([VQ2DSource.parse(root / "vq2d.json", str(root / "frames"))], 1)
    assert [(s.query, s.box.frame_number) for s in thin] == [(0, 1), (1, 2)]


def test_a_file_without_valid_query_is_refused(tmp_path):
    root = write_world(tmp_path)
    clips = {"a": ClipInfo("a", "video-a", fps=5.0)}
    crop = FrameBox(5, 200, 10, 210, 20, original_width=W, original_height=H)
    q = VQ2DQuery(QueryKey("a", 0, "1"), "video-a", 5, crop, (crop,), "thing")
    write_vq2d(tmp_path / "bad.json", [q], clips, split="train")
    with pytest.raises(InputError, match="at least one valid query"):
        load_samples([VQ2DSource.parse(tmp_path / "bad.json", str(root / "frames"))])
    with pytest.raises(InputError, match="frames_root"):
        VQ2DSource.parse(tmp_path / "bad.json")


def test_items_scale_boxes_to_smaller_frame_files(tmp_path):
    root = write_world(tmp_path, frame_size=(W // 2, H // 2))  # frames saved at half size
    queries, samples = load_samples([VQ2DSource.parse(root / "vq2d.json", str(root / "frames"))])
    ds = VQ2DSamples(queries, samples, context=2, size=16, augment=CropAugment(), crop_variants=3)
    item = ds.get(0, 2)
    assert item["image"].shape == (3, H // 2, W // 2)
    torch.testing.assert_close(item["gt_box"], torch.tensor([5.0, 5.0, 11.0, 10.0]))
    assert item["crop"].shape == (3, 16, 16)
    assert int(item["group"]) == queries[0].group and int(item["query"]) == 0
    assert 0 <= ds.draw_variant() < 3
    # evaluation datasets always give the plain crop
    plain = VQ2DSamples(queries, samples, context=2, size=16)
    assert plain.crop_variants == 1 and plain.draw_variant() == 0


def test_unreadable_frame_is_skipped_not_fatal(tmp_path, caplog):
    root = write_world(tmp_path)
    queries, samples = load_samples([VQ2DSource.parse(root / "vq2d.json", str(root / "frames"))])
    (root / "frames" / "a" / "000001.jpg").write_bytes(b"not a jpeg")
    ds = VQ2DSamples(queries, samples, context=2, size=16)
    with caplog.at_level(logging.WARNING, logger="egoloc"):
        items = [ds[i] for i in range(len(ds))]
    assert items[0] is None and ds.unreadable == 1 and "readable image" in caplog.text
    batch = collate(items)
    assert batch["crop"].shape == (3, 3, 16, 16) and len(batch["image"]) == 3
    assert batch["gt_box"].shape == (3, 4) and batch["group"].shape == (3,)
    assert collate([None, None]) is None
