"""VQ2D training samples: the response-track frames of a VQ2D file and the Dataset of them.

Conventions (owned here):

- One sample is one response-track frame of one valid query, its box (in the pixels of the
  frame file; rescaled when the file's size differs from ``original_width/height``), and the
  query's visual crop (:mod:`egoloc.data.images`).
- An augmentation of a crop is a pure function of ``(seed, query, variant)``, so each query has
  ``crop_variants`` fixed augmented crops and a sample draws one of them: that is what lets the
  feature cache (:mod:`egoloc.data.feature_cache`) hold crops too.
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from egoloc.data.ego4d.records import FrameBox, QueryKey
from egoloc.data.ego4d.vq2d import load_vq2d
from egoloc.data.frames import DEFAULT_PATTERN, FrameSource
from egoloc.data.images import CropAugment, augment_crop, image_to_tensor, prepare_crop, scaled_box
from egoloc.data.manifest import MANIFEST_NAME, Manifest
from egoloc.errors import InputError

log = logging.getLogger("egoloc.data.vq2d")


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
    kept = [x for x in items if x is not None]
    if not kept:
        return None
    return {
        k: [x[k] for x in kept] if k in LIST_KEYS else torch.stack([x[k] for x in kept])
        for k in kept[0]
    }
