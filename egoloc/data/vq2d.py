"""VQ2D training samples: visual crops, the Dataset of response-track frames and the DataModule.

Conventions (owned here):

- A frame becomes a tensor with :func:`image_to_tensor`: RGB ``float32 (3, H, W)`` in ``[0, 1]``.
- A visual crop is the annotated box grown by ``context`` pixels on every side and resized
  (stretched) to ``size x size`` (:func:`prepare_crop`, the exact preprocessing used at
  inference; the paper: 16 px of context, 256 px). Parts of the grown box outside the frame
  repeat the border pixels.
- Training augments the crop (:func:`augment_crop`, in the spirit of the Ego4D baseline): a
  rotation, a jitter of the box's scale and position, brightness and contrast. An augmentation
  is a pure function of ``(seed, query, variant)``, so each query has ``crop_variants`` fixed
  augmented crops and a sample draws one of them: that is what lets the feature cache hold
  crops too.
- One sample is one response-track frame of one valid query, its box (in the pixels of the
  frame file; rescaled when the file's size differs from ``original_width/height``), and the
  query's visual crop.
"""

from __future__ import annotations

import logging
import math
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from lightning import LightningDataModule
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from egoloc.data.ego4d import FrameBox, QueryKey, load_vq2d
from egoloc.data.frames import DEFAULT_PATTERN, FrameSource
from egoloc.data.manifest import MANIFEST_NAME, Manifest
from egoloc.errors import InputError
from egoloc.models.cache import CachedSamples, FeatureCache, cache_fingerprints, fill_cache
from egoloc.models.detector import FrozenDetector

log = logging.getLogger("egoloc.data.vq2d")


def image_to_tensor(image: np.ndarray) -> Tensor:
    """An RGB ``uint8`` image ``(H, W, 3)`` as a ``float32`` tensor ``(3, H, W)`` in ``[0, 1]``."""
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(
            f"image: expected an array (H, W, 3), got {getattr(image, 'shape', image)}"
        )
    if image.dtype != np.uint8:
        raise ValueError(f"image: expected uint8, got {image.dtype}")
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0)


def check_box(
    box_xyxy: np.ndarray | list[float], width: int, height: int, source: str, field: str
) -> np.ndarray:
    """``box_xyxy`` as float64 ``(4,)`` if finite, of positive size and overlapping the
    ``width x height`` image; :class:`InputError` naming ``source`` and ``field`` otherwise."""
    box = np.asarray(box_xyxy, dtype=np.float64).reshape(-1)
    expected = f"a box x1 < x2, y1 < y2 overlapping the {width}x{height} image"
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise InputError(source, field, expected, box.tolist())
    x1, y1, x2, y2 = box
    if not (x2 > x1 and y2 > y1 and x1 < width and y1 < height and x2 > 0 and y2 > 0):
        raise InputError(source, field, expected, [round(float(v), 2) for v in box])
    return box


def _warp_crop(
    image: np.ndarray,
    box: np.ndarray,
    context: int,
    size: int,
    angle_deg: float = 0.0,
    scale: float = 1.0,
    shift: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """The grown box, rotated by ``angle_deg`` about its centre, scaled and shifted (fractions of
    its size), sampled to ``(size, size, 3)`` uint8 by one bilinear affine warp."""
    x1, y1, x2, y2 = box
    w = (x2 - x1 + 2 * context) * scale
    h = (y2 - y1 + 2 * context) * scale
    cx = (x1 + x2) / 2 + shift[0] * (x2 - x1)
    cy = (y1 + y2) / 2 + shift[1] * (y2 - y1)
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    lin = rot @ np.diag([w / size, h / size])
    # continuous pixel coordinates (pixel i spans [i, i+1)): src = c + lin (dst - size/2);
    # OpenCV indexes pixel centres, so shift both sides by 0.5
    offset = np.array([cx, cy]) - 0.5 + lin @ np.full(2, 0.5 - size / 2)
    matrix = np.hstack([lin, offset[:, None]])
    return cv2.warpAffine(
        image,
        matrix,
        (size, size),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )


def prepare_crop(
    image: np.ndarray, box_xyxy: np.ndarray | list[float], context: int = 16, size: int = 256
) -> Tensor:
    """The visual crop as the model sees it at inference (no augmentation).

    Args:
        image: the frame, RGB uint8 ``(H, W, 3)``.
        box_xyxy: ``(4,)`` x1, y1, x2, y2 in the frame's pixels.
        context: pixels added on every side of the box.
        size: side of the square output.

    Returns:
        ``(3, size, size)`` float32 in ``[0, 1]``.

    Raises:
        InputError: the box has no area, is not finite or lies outside the image.
    """
    box = check_box(box_xyxy, image.shape[1], image.shape[0], "visual crop", "box")
    return image_to_tensor(_warp_crop(image, box, context, size))


@dataclass
class CropAugment:
    """Random crop augmentation (each value is the largest deviation drawn uniformly).

    Args:
        rotation: degrees of rotation about the box centre.
        scale: relative change of the crop's size.
        shift: shift of the crop's centre, as a fraction of the box size.
        brightness: relative brightness change (multiplicative).
        contrast: relative contrast change about the crop's mean.
    """

    rotation: float = 15.0
    scale: float = 0.1
    shift: float = 0.05
    brightness: float = 0.25
    contrast: float = 0.25


def augment_crop(
    image: np.ndarray,
    box_xyxy: np.ndarray | list[float],
    context: int,
    size: int,
    augment: CropAugment,
    rng: np.random.Generator,
) -> Tensor:
    """An augmented visual crop, ``(3, size, size)`` float32 in ``[0, 1]``.

    The geometry (rotation, scale, shift) and the photometry (brightness, contrast) are drawn
    from ``rng``; with every setting at 0 this is :func:`prepare_crop`.
    """
    box = check_box(box_xyxy, image.shape[1], image.shape[0], "visual crop", "box")
    u = rng.uniform(-1.0, 1.0, size=6)
    warped = _warp_crop(
        image,
        box,
        context,
        size,
        angle_deg=augment.rotation * u[0],
        scale=1.0 + augment.scale * u[1],
        shift=(augment.shift * u[2], augment.shift * u[3]),
    )
    crop = image_to_tensor(warped)
    mean = crop.mean()
    crop = (crop - mean) * (1.0 + augment.contrast * u[4]) + mean
    return (crop * (1.0 + augment.brightness * u[5])).clamp_(0.0, 1.0)


@dataclass(frozen=True)
class VQ2DSource:
    """Where one VQ2D file's frames live.

    Args:
        annotations: the VQ2D JSON file.
        frames: its clip frames.
    """

    annotations: Path
    frames: FrameSource

    @classmethod
    def parse(
        cls,
        spec: str | os.PathLike[str],
        frames_root: str | None = None,
        pattern: str = DEFAULT_PATTERN,
    ) -> VQ2DSource:
        """A dataset folder or ``manifest.json`` (annotations and frames from the manifest), or a
        VQ2D JSON file whose frames lie under ``frames_root`` with ``pattern``."""
        path = Path(spec)
        if path.is_dir() or path.name == MANIFEST_NAME:
            manifest = Manifest.load(path)
            return cls(manifest.vq2d, manifest.frames)
        if frames_root is None:
            raise InputError(
                path, None, "a dataset folder/manifest, or a VQ2D file with frames_root set"
            )
        return cls(path, FrameSource(Path(frames_root), pattern))


@dataclass(frozen=True)
class TrainQuery:
    """A valid query of a training file.

    Attributes:
        key: the query set.
        frames: where its clip's frames are.
        group: integer id of its video (proposals of other groups are safe negatives).
        crop: the visual crop box.
    """

    key: QueryKey
    frames: FrameSource
    group: int
    crop: FrameBox


@dataclass(frozen=True)
class Sample:
    """One response-track frame of one query (``query`` indexes the dataset's queries)."""

    query: int
    box: FrameBox


def _in_frame(box: FrameBox) -> bool:
    return (
        box.x1 < box.original_width and box.y1 < box.original_height and box.x2 > 0 and box.y2 > 0
    )


def load_samples(
    sources: Sequence[VQ2DSource], max_frames_per_track: int | None = None
) -> tuple[list[TrainQuery], list[Sample]]:
    """Every usable (query, response-track frame) pair of the sources.

    Skipped, each reason counted in one warning: a visual crop or track box outside its frame,
    a frame whose file is missing, and a query left without samples. Long tracks are thinned to
    ``max_frames_per_track`` evenly spaced frames.

    Raises:
        InputError: a file has no valid query with a response track.
    """
    queries: list[TrainQuery] = []
    samples: list[Sample] = []
    groups: dict[str, int] = {}
    skipped: Counter[str] = Counter()
    for source in sources:
        vq2d = load_vq2d(source.annotations)
        usable = 0
        for q in vq2d.queries:
            if not q.response_track:
                skipped["query without a response track"] += 1
                continue
            if not _in_frame(q.visual_crop):
                skipped["visual crop outside its frame"] += 1
                continue
            if not source.frames.path(q.key.clip_uid, q.visual_crop.frame_number).is_file():
                skipped["visual crop frame missing"] += 1
                continue
            track = list(q.response_track)
            if max_frames_per_track is not None and len(track) > max_frames_per_track:
                pick = np.linspace(0, len(track) - 1, max_frames_per_track).round().astype(int)
                track = [track[i] for i in sorted(set(pick.tolist()))]
            mine = []
            for box in track:
                if not _in_frame(box):
                    skipped["response-track box outside its frame"] += 1
                elif not source.frames.path(q.key.clip_uid, box.frame_number).is_file():
                    skipped["response-track frame missing"] += 1
                else:
                    mine.append(box)
            if not mine:
                skipped["query left without a usable frame"] += 1
                continue
            group = groups.setdefault(q.video_uid, len(groups))
            queries.append(TrainQuery(q.key, source.frames, group, q.visual_crop))
            samples += [Sample(len(queries) - 1, box) for box in mine]
            usable += 1
        if usable == 0:
            raise InputError(
                source.annotations, "videos", "at least one valid query set with a response track"
            )
    for reason, n in sorted(skipped.items()):
        log.warning("skipped %d: %s", n, reason)
    return queries, samples


def scaled_box(box: FrameBox, width: int, height: int) -> np.ndarray:
    """``box`` in the pixels of a ``width x height`` frame file (which may be smaller than the
    original frame the annotation was made on), ``(4,)``."""
    sx, sy = width / box.original_width, height / box.original_height
    return box.xyxy * np.array([sx, sy, sx, sy])


class VQ2DSamples(Dataset):
    """Response-track frames paired with their query's visual crop.

    An item is a dict: ``image`` (3, H, W) float in [0, 1]; ``crop`` (3, s, s); ``gt_box`` (4,)
    float32 in the image's pixels; ``group`` and ``query`` (int64 scalars); or ``None`` when the
    frame cannot be read (counted, dropped by :func:`collate`). The crop variant is drawn per
    item from torch's RNG (variant 0 is the plain crop; only variant 0 without augmentation).

    Args:
        queries, samples: from :func:`load_samples`.
        context, size: the crop settings (the model's).
        augment: crop augmentation, or ``None`` (evaluation: always the plain crop).
        crop_variants: fixed augmented crops per query (variant 0 is the plain one).
        seed: seed of the augmentations.
    """

    def __init__(
        self,
        queries: list[TrainQuery],
        samples: list[Sample],
        context: int,
        size: int,
        augment: CropAugment | None = None,
        crop_variants: int = 8,
        seed: int = 0,
    ) -> None:
        self.queries = queries
        self.samples = samples
        self.context = context
        self.size = size
        self.augment = augment
        self.crop_variants = crop_variants if augment is not None else 1
        self.seed = seed
        self.unreadable = 0

    def __len__(self) -> int:
        return len(self.samples)

    def draw_variant(self) -> int:
        """A crop variant, from torch's (seeded) RNG."""
        return int(torch.randint(self.crop_variants, ())) if self.crop_variants > 1 else 0

    def frame_key(self, index: int) -> str:
        """A name of the sample's frame, unique across sources."""
        s = self.samples[index]
        q = self.queries[s.query]
        return f"{q.frames.path(q.key.clip_uid, s.box.frame_number)}"

    def read_frame(self, index: int) -> tuple[Tensor, Tensor] | None:
        """The sample's frame ``(3, H, W)`` and its box ``(4,)`` in its pixels, or ``None``
        (warned) when the file cannot be read."""
        s = self.samples[index]
        image = self._read(self.queries[s.query], s.box.frame_number)
        if image is None:
            return None
        return image_to_tensor(image), self.gt_box(index, image.shape[1], image.shape[0])

    def _read(self, q: TrainQuery, frame_number: int) -> np.ndarray | None:
        """Frame ``frame_number`` of ``q``'s clip, or ``None`` (warned, counted) if unreadable."""
        try:
            return q.frames.read(q.key.clip_uid, frame_number)
        except InputError as e:
            self.unreadable += 1
            log.warning("sample skipped (%d so far): %s", self.unreadable, e)
            return None

    def gt_box(self, index: int, width: int, height: int) -> Tensor:
        """The sample's box ``(4,)`` float32 in the pixels of its ``width x height`` frame."""
        return torch.from_numpy(scaled_box(self.samples[index].box, width, height)).float()

    def crop(self, query: int, variant: int) -> Tensor | None:
        """Crop ``variant`` of a query, ``(3, s, s)``; ``None`` (warned) if unreadable."""
        q = self.queries[query]
        image = self._read(q, q.crop.frame_number)
        if image is None:
            return None
        box = scaled_box(q.crop, image.shape[1], image.shape[0])
        if variant == 0 or self.augment is None:
            return prepare_crop(image, box, self.context, self.size)
        rng = np.random.default_rng([self.seed, query, variant])
        return augment_crop(image, box, self.context, self.size, self.augment, rng)

    def get(self, index: int, variant: int) -> dict[str, Tensor] | None:
        """Item ``index`` with crop ``variant``."""
        s = self.samples[index]
        frame = self.read_frame(index)
        crop = self.crop(s.query, variant) if frame is not None else None
        if frame is None or crop is None:
            return None
        q = self.queries[s.query]
        return {
            "image": frame[0],
            "gt_box": frame[1],
            "crop": crop,
            "group": torch.tensor(q.group),
            "query": torch.tensor(s.query),
        }

    def __getitem__(self, index: int) -> dict[str, Tensor] | None:
        return self.get(index, self.draw_variant())


LIST_KEYS = ("image", "prop_boxes", "prop_feats")


def collate(items: list[dict[str, Tensor] | None]) -> dict[str, Any] | None:
    """Batch items: ``image``, ``prop_boxes`` and ``prop_feats`` stay lists (sizes differ), the
    rest is stacked; ``None`` items are dropped (``None`` when none is left)."""
    items = [x for x in items if x is not None]
    if not items:
        return None
    return {
        k: [x[k] for x in items] if k in LIST_KEYS else torch.stack([x[k] for x in items])
        for k in items[0]
    }


class VQ2DDataModule(LightningDataModule):
    """VQ2D splits for training the Siamese head.

    Each split is a list of sources (:meth:`VQ2DSource.parse`): dataset folders, manifests, or
    VQ2D files whose frames lie under ``frames_root``. The crop settings belong to the model:
    :class:`egoloc.models.module.SiameseModule` calls :meth:`attach` in its ``setup`` with them
    and with its frozen detector, which fills the feature cache of the training split.

    Args:
        train, val, test: sources of each split.
        frames_root: frame folder for VQ2D-file sources.
        frame_pattern: file-name pattern of those frames (:class:`FrameSource`).
        batch_size: samples per batch.
        num_workers: DataLoader workers (0 is best with a filled cache).
        max_frames_per_track: thin long response tracks to this many frames (``None``: all).
        augment: crop augmentation of the training split (``None``: none).
        crop_variants: fixed augmented crops per training query.
        cache: ``"memory"``, ``"disk"`` (under ``cache_dir``) or ``"none"`` (run the detector
            in every training step).
        cache_dir: folder of the disk cache.
        cache_dtype: ``"float16"`` or ``"float32"``.
        seed: seed of the crop augmentations.
    """

    def __init__(
        self,
        train: list[str] | None = None,
        val: list[str] | None = None,
        test: list[str] | None = None,
        frames_root: str | None = None,
        frame_pattern: str = DEFAULT_PATTERN,
        batch_size: int = 8,
        num_workers: int = 0,
        max_frames_per_track: int | None = None,
        augment: CropAugment | None = None,
        crop_variants: int = 8,
        cache: str = "memory",
        cache_dir: str | None = None,
        cache_dtype: str = "float16",
        seed: int = 0,
    ) -> None:
        super().__init__()
        if cache not in ("memory", "disk", "none"):
            raise InputError("data", "cache", '"memory", "disk" or "none"', cache)
        if cache == "disk" and cache_dir is None:
            raise InputError("data", "cache_dir", "a folder for the disk cache", cache_dir)
        self.sources = {"train": train or [], "val": val or [], "test": test or []}
        self.frames_root = frames_root
        self.frame_pattern = frame_pattern
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.max_frames_per_track = max_frames_per_track
        self.augment = augment if augment is not None else CropAugment()
        self.crop_variants = crop_variants
        self.cache = cache
        self.cache_dir = cache_dir
        self.cache_dtype = cache_dtype
        self.seed = seed
        self.splits: dict[str, tuple[list[TrainQuery], list[Sample]]] = {}
        self.datasets: dict[str, Dataset] = {}

    def setup(self, stage: str) -> None:
        """Read the annotations of the splits ``stage`` needs."""
        needed = {"fit": ["train", "val"], "validate": ["val"], "test": ["test"]}.get(stage, [])
        for split in needed:
            if split in self.splits or not self.sources[split]:
                continue
            sources = [
                VQ2DSource.parse(s, self.frames_root, self.frame_pattern)
                for s in self.sources[split]
            ]
            self.splits[split] = load_samples(sources, self.max_frames_per_track)
            log.info("%s split: %d queries, %d samples", split, *map(len, self.splits[split]))

    def attach(
        self,
        context: int,
        size: int,
        detector: FrozenDetector | None = None,
        proposals_per_sample: int | None = None,
    ) -> None:
        """Build the datasets with the model's crop settings; with a detector and a cache,
        fill the training split's feature cache (``proposals_per_sample`` per frame)."""
        for split, (queries, samples) in self.splits.items():
            train = split == "train"
            ds = VQ2DSamples(
                queries,
                samples,
                context,
                size,
                augment=self.augment if train else None,
                crop_variants=self.crop_variants,
                seed=self.seed,
            )
            if train and self.cache != "none" and detector is not None:
                if proposals_per_sample is None:
                    raise ValueError("attach: proposals_per_sample is needed to fill the cache")
                cache = FeatureCache(
                    cache_fingerprints(ds, detector, proposals_per_sample),
                    self.cache_dir if self.cache == "disk" else None,
                    self.cache_dtype,
                )
                usable = fill_cache(cache, ds, detector, proposals_per_sample, self.batch_size)
                self.datasets[split] = CachedSamples(ds, cache, usable)
            else:
                self.datasets[split] = ds

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        if split not in self.datasets:
            raise InputError(
                "data",
                split,
                "sources for this split, and attach() called by the model before loading",
                self.sources[split] or None,
            )
        return DataLoader(
            self.datasets[split],
            batch_size=self.batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            collate_fn=collate,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)
