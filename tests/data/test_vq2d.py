"""VQ2D training data: crop preprocessing and augmentation, sample loading and its skipped
inputs, the Dataset's items, collate and the DataModule."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from egoloc.data.ego4d import ClipInfo, FrameBox, QueryKey, VQ2DQuery, write_vq2d
from egoloc.data.frames import FrameSource
from egoloc.data.vq2d import (
    CropAugment,
    VQ2DDataModule,
    VQ2DSamples,
    VQ2DSource,
    augment_crop,
    collate,
    image_to_tensor,
    load_samples,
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


def test_datamodule_needs_the_model_settings(tmp_path):
    root = write_world(tmp_path)
    dm = VQ2DDataModule(
        train=[str(root / "vq2d.json")],
        val=[str(root / "vq2d.json")],
        frames_root=str(root / "frames"),
        batch_size=2,
        cache="none",
    )
    dm.setup("fit")
    with pytest.raises(InputError, match="attach"):
        dm.train_dataloader()
    dm.attach(context=2, size=16)
    batch = next(iter(dm.train_dataloader()))
    assert batch["crop"].shape == (2, 3, 16, 16)
    assert len(dm.val_dataloader()) == 2
    with pytest.raises(InputError, match="cache"):
        VQ2DDataModule(cache="gpu")
    with pytest.raises(InputError, match="cache_dir"):
        VQ2DDataModule(cache="disk")
