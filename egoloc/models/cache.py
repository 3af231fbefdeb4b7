"""Filling the feature cache (:mod:`egoloc.data.feature_cache`) with the frozen detector: the
proposals and RoI features of every training frame, the features of every ground-truth box and
of every crop variant, computed once for what the cache is missing."""

from __future__ import annotations

import logging
from collections import defaultdict

import torch
from tqdm import tqdm

from egoloc.data.feature_cache import FeatureCache
from egoloc.data.vq2d import VQ2DSamples
from egoloc.models.detector import FrozenDetector

log = logging.getLogger("egoloc.models.cache")


def fill_cache(
    cache: FeatureCache,
    dataset: VQ2DSamples,
    detector: FrozenDetector,
    proposals_per_sample: int,
    batch_size: int = 8,
) -> list[int]:
    """Compute what is missing from the cache; return the indices of the usable samples.

    A sample whose frame or crop cannot be read is left out (counted in a warning).
    """
    by_frame: dict[str, list[int]] = defaultdict(list)
    for i in range(len(dataset)):
        by_frame[dataset.frame_key(i)].append(i)
    todo = [k for k in by_frame if f"frame/{k}" not in cache]
    bad: set[int] = set()
    device = next(detector.parameters()).device
    for start in tqdm(range(0, len(todo), batch_size), desc="caching frames", disable=not todo):
        keys = todo[start : start + batch_size]
        images, gts, kept = [], [], []
        for key in keys:
            frame = dataset.read_frame(by_frame[key][0])
            if frame is None:
                bad.update(by_frame[key])
                continue
            h, w = frame[0].shape[-2:]
            images.append(frame[0].to(device))
            gts.append(torch.stack([dataset.gt_box(i, w, h) for i in by_frame[key]]).to(device))
            kept.append(key)
        if not images:
            continue
        out = detector(images, extra_boxes=gts)
        for j, key in enumerate(kept):
            p = proposals_per_sample
            cache.put(f"frame/{key}", {"boxes": out.boxes[j][:p], "feats": out.features[j][:p]})
            for i, feat, box in zip(by_frame[key], out.extra_features[j], gts[j], strict=True):
                cache.put(f"gt/{i}", {"feat": feat, "box": box})
    crops = [
        (q, v)
        for q in range(len(dataset.queries))
        for v in range(dataset.crop_variants)
        if f"crop/{q}_{v}" not in cache
    ]
    bad_queries: set[int] = set()
    for start in tqdm(
        range(0, len(crops), batch_size * 4), desc="caching crops", disable=not crops
    ):
        chunk = crops[start : start + batch_size * 4]
        tensors = [dataset.crop(q, v) for q, v in chunk]
        bad_queries.update(q for (q, _), t in zip(chunk, tensors, strict=True) if t is None)
        good = [(qv, t) for qv, t in zip(chunk, tensors, strict=True) if t is not None]
        if not good:
            continue
        feats = detector.crop_features(torch.stack([t for _, t in good]).to(device))
        for ((q, v), _), feat in zip(good, feats, strict=True):
            cache.put(f"crop/{q}_{v}", {"feat": feat})
    usable = [
        i
        for i in range(len(dataset))
        if i not in bad and dataset.samples[i].query not in bad_queries and f"gt/{i}" in cache
    ]
    if len(usable) < len(dataset):
        log.warning(
            "feature cache: %d of %d samples unusable (unreadable frame or crop)",
            len(dataset) - len(usable),
            len(dataset),
        )
    log.info(
        "feature cache: %d frames, %d samples, %.1f MB",
        len(by_frame),
        len(usable),
        cache.nbytes() / 1e6,
    )
    return usable
