"""One pass over a clip scores every query of that clip.

Each frame before the clip's largest query frame is read once and run once through the frozen
detector; its proposals are embedded once by the Siamese head and scored against the embedded
visual crop of every query (similarity = sigmoid of the head's logit, in ``[0, 1]``). Per query
and frame the best-ranked proposal (by similarity, weighted with the RPN objectness as the
model's :class:`egoloc.models.module.ScoreConfig` says) gives the frame's box, and its
similarity the frame's score; the ``ScoringConfig.candidates`` best-ranked proposals are kept
too, with their similarities, for the clip-level decision. A query searches only its own window
``[0, query_frame)``: frames at or after its query frame are not searched for it.

Inputs that cannot be searched give a query an empty signal with a ``note`` and a counted
warning, never a guess: a query frame of 0, a visual crop that is blank (no area inside its
frame, or uniform pixels) or whose frame is missing. A clip with fewer frames on disk than a
query's window is searched where it has frames, and the response says so in its ``note``; an
unreadable frame is skipped for every query (counted). A frame without any proposal has score 0
and a NaN box.

Cache: ``<cache_dir>/<clip_uid>/vq2d_scores.npz`` (``vq2d_scores.crop<M>.npz`` with the crop
view, :func:`cache_file`, so that runs with and without it keep their own) holds the per-frame
scores and boxes of every query and how many of the clip's frames are done. It is written
atomically every ``ScoringConfig.save_every`` frames and at the end, and keyed by
:func:`egoloc.utils.io.settings_hash` of the model identity, the crop settings, the query list
(key, query frame, visual crop), the frames searched, the number of candidates kept and the
crop view; a killed run continues from the frames already scored, and a cache made by other
settings is recomputed from scratch.

The crop view (``ScoringConfig.crop_view``): a proposal's RoI features come from the frame's p3
map, where a box of 10 x 20 pixels covers one or two cells whose receptive field is mostly the
box's surroundings, while the visual crop is embedded alone, cut out and stretched to ``s x s``.
So the frame view compares the crop with the box's surroundings as much as with its object. The
crop view embeds each query's
``M`` best proposals the way the crop is embedded (:meth:`RetrievalModel.embed_boxes`, one
backbone pass over ``s x s`` crops, the union of the queries' boxes once) and ranks them by
that. On the response-track frames before the query frame of the tuning worlds 7 and 9 (the
shipped head, objectness weight 0.3, ``M`` = 50), the object is the top-ranked proposal in 0.44
of the frames of unmoved queries instead of 0.32, and among the ten best in 0.34 of the frames
of moved ones instead of 0.26. The 3D answers of those worlds it left about where they were
(mean L2 0.695, 0.351 and 0.723 m on worlds 7, 8 and 9 against 0.710, 0.289 and 0.687), so it
is off by default.

With ``ScoringConfig.proposals`` the cache also holds every frame's proposals (boxes,
objectness and the head's embeddings, float16: about 100 kB a frame with the shipped model),
and each response carries them (:class:`egoloc.retrieval.result.ClipProposals`), so that a
second pass with other visual queries (:mod:`egoloc.retrieval.expansion`) needs no detector.
A cache without them serves a run that does not ask for them; one that asks recomputes it.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from egoloc.data.ego4d.records import QueryKey
from egoloc.data.ego4d.vq2d import VQ2DQuery
from egoloc.data.frames import FrameSource
from egoloc.data.images import box_scale, image_to_tensor, scaled_box
from egoloc.errors import InputError
from egoloc.models.detector import state_digest
from egoloc.retrieval.result import ClipProposals, QueryResponse
from egoloc.utils.io import atomic_path, check_zip, settings_hash

if TYPE_CHECKING:  # importing it would pull in Lightning
    from egoloc.models.module import RetrievalModel

log = logging.getLogger("egoloc.retrieval")

CACHE_NAME = "vq2d_scores.npz"
CACHE_VERSION = 2
CROP_VIEW = 50
"""The crop view's ``M`` that the ablation and benchmark rows use (chosen on the tuning worlds
7 and 9: all 200 proposals gain little more and cost 0.7x a detector pass; 50 cost 0.17x)."""


@dataclass(frozen=True)
class ScoringConfig:
    """How a clip is scored (``candidates`` and ``crop_view`` change what is kept, so only they
    are in the cache key).

    Args:
        candidates: the best-ranked proposals kept per query and frame (their boxes and
            similarities), for the clip-level decision; the first is the frame's box.
        crop_view: 0 scores proposals by their RoI features on the frame (the paper). ``M > 0``
            scores each query's ``M`` best-ranked of those again by the crop view
            (:meth:`RetrievalModel.embed_boxes`: the box cut out and embedded as the visual crop
            is) and ranks by that alone; its other proposals drop out. At least
            ``candidates``. See the module docstring for why. With ``proposals``, the ones
            kept for a second pass are those it embedded (for any query of the clip).
        proposals: keep every frame's proposals with their embeddings too (for a second
            pass with other queries; the module docstring gives the size).
        batch_size: frames per detector forward.
        num_workers: frame-reading worker processes (0: read in the main process).
        save_every: frames between two partial cache saves.
        progress: show a progress bar.
    """

    candidates: int = 10
    crop_view: int = 0
    proposals: bool = False
    batch_size: int = 8
    num_workers: int = 0
    save_every: int = 200
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("candidates", "batch_size", "save_every"):
            if getattr(self, name) < 1:
                raise InputError("scoring config", name, "an integer >= 1", getattr(self, name))
        if self.num_workers < 0:
            raise InputError("scoring config", "num_workers", "an integer >= 0", self.num_workers)
        if self.crop_view and self.crop_view < self.candidates:
            raise InputError(
                "scoring config",
                "crop_view",
                f"0 or an integer >= candidates ({self.candidates})",
                self.crop_view,
            )


def cache_file(config: ScoringConfig) -> str:
    """The name of a clip's score cache for these settings (module docstring)."""
    return CACHE_NAME if not config.crop_view else f"vq2d_scores.crop{config.crop_view}.npz"


def model_identity(model: RetrievalModel) -> str:
    """A fingerprint of the model's weights and its detector, crop and ranking settings (the
    part of the cache key that says which model made the scores)."""
    return settings_hash(
        state_digest(model.state_dict()), model.detector.config, model.crop, model.score_config
    )


class _ClipFrames(Dataset):
    """Frames of one clip as ``(frame, (3, H, W) tensor or None, error or None)``."""

    def __init__(self, source: FrameSource, clip_uid: str, frames: Sequence[int]) -> None:
        self.source, self.clip_uid, self.frames = source, clip_uid, list(frames)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> tuple[int, torch.Tensor | None, str | None]:
        frame = self.frames[i]
        try:
            return frame, image_to_tensor(self.source.read(self.clip_uid, frame)), None
        except InputError as e:
            return frame, None, str(e)


def _as_list(batch: list) -> list:
    return batch


@dataclass
class PreparedQuery:
    """A query being scored: its record, its prepared crop (``None``: it cannot be searched,
    ``note`` says why) and ``scale (4,)``: frame-file pixels per original pixel (x, y, x, y)."""

    query: VQ2DQuery
    crop: torch.Tensor | None = None
    note: str | None = None
    scale: np.ndarray | None = None


def prepare_query(
    model: RetrievalModel, source: FrameSource, query: VQ2DQuery, photo: np.ndarray | None = None
) -> PreparedQuery:
    """Read and check a query's visual crop; a query that cannot be searched gets a note.

    The crop box is in original pixels (``original_width x original_height``); the frame file
    may be smaller or larger, and the box is scaled to the file's pixels. With ``photo`` (an
    RGB ``(h, w, 3)`` uint8 image of the object, already cropped to it) the visual crop is that
    whole image instead, and boxes stay in frame-file pixels."""
    if query.query_frame <= 0:
        return PreparedQuery(query, note="query frame 0: the search window [0, 0) is empty")
    vc = query.visual_crop
    if photo is not None:
        image, where = photo, "the query photo"
        h, w = image.shape[:2]
        x1, y1, x2, y2 = box = np.array([0.0, 0.0, w, h])
    else:
        try:
            image = source.read(query.key.clip_uid, vc.frame_number)
        except InputError as e:
            return PreparedQuery(query, note=f"visual crop frame unavailable: {e}")
        where = f"frame {vc.frame_number}"
        h, w = image.shape[:2]
        x1, y1, x2, y2 = box = scaled_box(vc, w, h)
    if min(x2, w) - max(x1, 0) < 1 or min(y2, h) - max(y1, 0) < 1:
        return PreparedQuery(
            query,
            note=f"blank visual crop: box {vc.xyxy.round(1).tolist()} has no area inside {where}",
        )
    inside = image[
        int(max(y1, 0)) : int(np.ceil(min(y2, h))), int(max(x1, 0)) : int(np.ceil(min(x2, w)))
    ]
    if int(inside.max()) == int(inside.min()):
        return PreparedQuery(query, note=f"blank visual crop: uniform pixels in {where}")
    try:
        crop = model.prepare_crop(image, box)
    except InputError as e:
        return PreparedQuery(query, note=f"visual crop refused: {e}")
    if photo is not None:
        return PreparedQuery(query, crop=crop, scale=np.ones(4))
    return PreparedQuery(query, crop=crop, scale=box_scale(vc, w, h))


def _cache_key(
    model_id: str,
    queries: Sequence[VQ2DQuery],
    frames: np.ndarray,
    crops: Mapping[QueryKey, np.ndarray],
    candidates: int,
    crop_view: int,
) -> str:
    def photo_id(key: QueryKey) -> str | None:
        photo = crops.get(key)
        return (
            None if photo is None else hashlib.sha256(np.ascontiguousarray(photo).data).hexdigest()
        )

    described = [
        (
            tuple(q.key),
            q.query_frame,
            q.visual_crop.frame_number,
            q.visual_crop.xyxy.tolist(),
            photo_id(q.key),
        )
        for q in queries
    ]
    # without the crop view the key is the one it was before the setting existed
    views = [crop_view] if crop_view else []
    return settings_hash(CACHE_VERSION, model_id, described, frames, candidates, *views)


def _load_cache(
    path: Path, key: str, arrays: dict[str, np.ndarray]
) -> dict[str, np.ndarray] | None:
    """The cached arrays when ``path`` was made with ``key`` and holds every array named in
    ``arrays`` at its shape; ``None`` otherwise (logged)."""
    if not path.is_file():
        return None
    try:
        check_zip(path)  # a damaged file is recomputed, never read as valid
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key:
                log.info("%s: made with other settings, recomputing", path)
                return None
            missing = [name for name in arrays if name not in data.files]
            if missing:
                log.info("%s: has no %s, recomputing", path, ", ".join(missing))
                return None
            cached = {name: data[name] for name in ("done", *arrays)}
    except (InputError, OSError, ValueError, KeyError) as e:
        log.warning("%s: unreadable score cache (%s), recomputing", path, e)
        return None
    if any(cached[name].shape != a.shape for name, a in arrays.items()):
        log.info("%s: made with other settings, recomputing", path)
        return None
    return cached


def _save_cache(path: Path, key: str, done: int, arrays: dict[str, np.ndarray]) -> None:
    with atomic_path(path) as tmp:
        saved: dict[str, Any] = {"key": np.array(key), "done": np.array(done), **arrays}
        np.savez(tmp, **saved)


def score_clip(
    model: RetrievalModel,
    source: FrameSource,
    clip_uid: str,
    queries: Sequence[VQ2DQuery],
    config: ScoringConfig | None = None,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    model_id: str | None = None,
    device: str | torch.device | None = None,
    crops: Mapping[QueryKey, np.ndarray] | None = None,
) -> list[QueryResponse]:
    """Score every query of one clip in one pass over its frames.

    Args:
        model: the trained detector + head + crop settings (eval mode).
        source: where the clip's frames are.
        clip_uid: the clip; every query must belong to it.
        queries: the clip's queries (any order; the result keeps it).
        config: batching, workers, cache saves, progress.
        cache_dir: work folder for the per-clip cache (``None``: no cache).
        model_id: the model's identity for the cache key (default: :func:`model_identity`;
            pass it when scoring many clips with the same model).
        device: where to run (default: where the model's weights are).
        crops: per query key, a photo of the object (RGB ``(h, w, 3)`` uint8, cropped to it)
            that replaces the query's visual crop (``egoloc locate``: the photo is not a clip
            frame); those queries' boxes are in frame-file pixels.

    Returns:
        One unselected :class:`QueryResponse` per query, in the order given: ``frames (F,)``,
        ``scores (F,)``, ``boxes (F, 4)``.
    """
    config = config or ScoringConfig()
    for q in queries:
        if q.key.clip_uid != clip_uid:
            raise InputError("queries", str(q.key), f"queries of clip {clip_uid}", q.key.clip_uid)
    if device is not None:
        model.to(device)
    model.eval()
    photos = dict(crops or {})
    prepared = [prepare_query(model, source, q, photos.get(q.key)) for q in queries]
    for p in prepared:
        if p.note:
            log.warning("%s: %s", p.query.key, p.note)
    active = np.array([i for i, p in enumerate(prepared) if p.crop is not None], dtype=np.int64)
    qf = np.array([q.query_frame for q in queries], dtype=np.int64)
    last = int(qf[active].max()) if active.size else 0
    frames = np.array([f for f in source.frame_numbers(clip_uid) if f < last], dtype=np.int64)
    shape = (len(queries), frames.size, config.candidates)
    scores = np.full(shape, np.nan, dtype=np.float32)
    boxes = np.full((*shape, 4), np.nan, dtype=np.float32)
    skipped = np.zeros(frames.size, dtype=bool)
    arrays = {"scores": scores, "boxes": boxes, "skipped": skipped}
    if config.proposals:
        n_props, dim = model.detector.config.num_proposals, model.head.config.embed_dim
        arrays["prop_boxes"] = np.full((frames.size, n_props, 4), np.nan, dtype=np.float32)
        arrays["prop_objectness"] = np.zeros((frames.size, n_props), dtype=np.float32)
        arrays["prop_embeddings"] = np.zeros((frames.size, n_props, dim), dtype=np.float16)
    done = 0
    cache: Path | None = None
    key = ""
    if cache_dir is not None and frames.size:
        cache = Path(cache_dir) / clip_uid / cache_file(config)
        key = _cache_key(
            model_id or model_identity(model),
            queries,
            frames,
            photos,
            config.candidates,
            config.crop_view,
        )
        cached = _load_cache(cache, key, arrays)
        if cached is not None:
            done = int(cached["done"])
            for name, a in arrays.items():
                a[:] = cached[name]
            log.info("clip %s: %d of %d frames already scored", clip_uid, done, frames.size)
    if done < frames.size:
        weights = next(model.parameters())
        with torch.inference_mode():
            crop_batch = torch.stack([prepared[i].crop for i in active]).to(weights)
            q_emb = model.embed_crops(crop_batch)
        loader = DataLoader(
            _ClipFrames(source, clip_uid, frames[done:].tolist()),
            batch_size=config.batch_size,
            num_workers=config.num_workers,
            collate_fn=_as_list,
            pin_memory=weights.device.type == "cuda",
        )
        bar = tqdm(
            total=frames.size,
            initial=done,
            desc=f"score {clip_uid}",
            unit="frame",
            disable=not config.progress,
            leave=False,
        )
        last_save = done
        for batch in loader:
            good, columns = [], []
            for j, (frame, image, error) in enumerate(batch):
                if error is None:
                    good.append((frame, image))
                    columns.append(done + j)
                else:
                    skipped[done + j] = True
                    log.warning("clip %s: frame %d skipped: %s", clip_uid, frame, error)
            if good:
                _score_batch(
                    model, q_emb, active, qf[active], good, columns, arrays, config.crop_view
                )
            done += len(batch)
            bar.update(len(batch))
            if cache is not None and done - last_save >= config.save_every and done < frames.size:
                _save_cache(cache, key, done, arrays)
                last_save = done
        bar.close()
        if cache is not None:
            _save_cache(cache, key, done, arrays)
    if skipped.any():
        log.warning("clip %s: %d unreadable frames skipped", clip_uid, int(skipped.sum()))
    return [
        _response(p, frames, i, arrays) if p.crop is not None else _empty(p)
        for i, p in enumerate(prepared)
    ]


@torch.inference_mode()
def _score_batch(
    model: RetrievalModel,
    q_emb: torch.Tensor,
    active: np.ndarray,
    active_qf: np.ndarray,
    batch: list[tuple[int, torch.Tensor]],
    columns: list[int],
    arrays: dict[str, np.ndarray],
    crop_view: int = 0,
) -> None:
    """Detect once per frame, embed every proposal once, score all active queries at once;
    per query and frame keep the ``C`` best-ranked proposals' boxes and similarities.

    Args:
        q_emb: ``(A, D)`` embedded visual crops of the active queries.
        active: ``(A,)`` their rows in ``scores``; ``active_qf: (A,)`` their query frames.
        batch: ``(frame, (3, H, W) image)`` pairs; ``columns``: their columns in ``scores``.
        arrays: filled in place: ``scores (Q, N, C)``, the similarities of each frame's
            best-ranked proposals (best first; 0 where the frame has fewer) for the queries
            searching it, and ``boxes (Q, N, C, 4)`` theirs (NaN where none); with
            ``prop_boxes (N, P, 4)``, ``prop_objectness (N, P)`` and ``prop_embeddings (N, P,
            D)`` also every proposal of each frame (with the crop view: those it embedded, the
            others' boxes NaN).
        crop_view: :attr:`ScoringConfig.crop_view`.
    """
    device = q_emb.device
    scores, boxes = arrays["scores"], arrays["boxes"]
    keep_props = "prop_embeddings" in arrays
    images = [im.to(q_emb, non_blocking=True) for _, im in batch]
    out = model.detector(images)
    counts = [len(b) for b in out.boxes]
    if sum(counts):
        embedded = model.head.embed(torch.cat(out.features))
        per_frame = model.similarity(q_emb, embedded).float().split(counts, 1)
        if keep_props and not crop_view:
            for col, emb, frame_boxes, objectness in zip(
                columns, embedded.split(counts), out.boxes, out.objectness, strict=True
            ):
                every = torch.arange(len(frame_boxes), device=frame_boxes.device)
                _keep_proposals(arrays, col, frame_boxes, objectness, every, emb)
    else:
        per_frame = [None] * len(batch)
    for (frame, _), image, col, frame_boxes, objectness, similarity in zip(
        batch, images, columns, out.boxes, out.objectness, per_frame, strict=True
    ):
        searching = active_qf > frame
        rows = active[searching]
        if similarity is None or similarity.shape[1] == 0:  # no proposal in this frame
            scores[rows, col] = 0.0
            continue
        mask = torch.as_tensor(searching, device=device)
        similarity = similarity[mask]
        rank = model.score_config.rank(similarity, objectness)
        if crop_view:
            similarity, rank, viewed, emb = _crop_view(
                model, q_emb[mask], image, frame_boxes, objectness, rank, crop_view
            )
            if keep_props:
                _keep_proposals(arrays, col, frame_boxes, objectness, viewed, emb)
        # a stable sort: on ties the first proposal leads, as argmax would pick it
        idx = rank.sort(dim=1, descending=True, stable=True).indices[:, : scores.shape[2]]
        n = idx.shape[1]
        scores[rows, col] = 0.0
        scores[rows, col, :n] = similarity.gather(1, idx).cpu().numpy()
        boxes[rows, col, :n] = frame_boxes[idx].float().cpu().numpy()


def _crop_view(
    model: RetrievalModel,
    q_emb: torch.Tensor,
    image: torch.Tensor,
    frame_boxes: torch.Tensor,
    objectness: torch.Tensor,
    rank: torch.Tensor,
    crop_view: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each query's ``crop_view`` best-ranked proposals of one frame scored again by the crop
    view; the others drop out.

    Args:
        q_emb: ``(S, D)`` the searching queries; ``image``: the frame ``(3, H, W)``;
            ``frame_boxes``: its ``N`` proposals ``(N, 4)``, ``objectness (N,)``.
        rank: ``(S, N)`` the frame view's ranks.

    Returns:
        ``similarity (S, N)`` (0 where a query's crop view did not look), ``rank (S, N)`` (-1
        there), the proposals embedded ``viewed (U,)`` (indices into ``N``, sorted: the union
        of the queries' best) and their crop-view embeddings ``(U, D)``.
    """
    m = min(crop_view, rank.shape[1])
    best = rank.sort(dim=1, descending=True, stable=True).indices[:, :m].contiguous()  # (S, m)
    viewed = torch.unique(best)
    emb = model.embed_boxes(image, frame_boxes[viewed])
    seen = model.similarity(q_emb, emb).float().gather(1, torch.searchsorted(viewed, best))
    similarity = torch.zeros_like(rank).scatter_(1, best, seen)
    looked = torch.zeros_like(rank, dtype=torch.bool).scatter_(1, best, True)
    rank = torch.where(looked, model.score_config.rank(similarity, objectness), -1.0)
    return similarity, rank, viewed, emb


def _keep_proposals(
    arrays: dict[str, np.ndarray],
    col: int,
    frame_boxes: torch.Tensor,
    objectness: torch.Tensor,
    rows: torch.Tensor,
    emb: torch.Tensor,
) -> None:
    """Store a frame's proposals in column ``col`` of the ``prop_*`` arrays: the objectness of
    all, the boxes and embeddings ``emb (R, D)`` of those at ``rows (R,)`` (indices into the
    frame's proposals); the others' boxes stay NaN, as do any beyond the arrays' ``P``."""
    p = arrays["prop_boxes"].shape[1]
    arrays["prop_objectness"][col, : min(len(frame_boxes), p)] = (
        objectness[:p].float().cpu().numpy()
    )
    inside = rows < p
    kept = rows[inside]
    at = kept.cpu().numpy()
    arrays["prop_boxes"][col, at] = frame_boxes[kept].float().cpu().numpy()
    arrays["prop_embeddings"][col, at] = emb[inside].cpu().numpy().astype(np.float16)


def _empty(p: PreparedQuery) -> QueryResponse:
    k = p.query.key
    return QueryResponse(
        k.clip_uid,
        k.annotation_index,
        k.qset_id,
        p.query.query_frame,
        np.zeros(0, np.int64),
        np.zeros(0, np.float32),
        np.zeros((0, 4), np.float32),
        note=p.note,
    )


def _response(
    p: PreparedQuery, frames: np.ndarray, row: int, arrays: dict[str, np.ndarray]
) -> QueryResponse:
    """The response of a searched query from its row of the clip's ``(N, C)`` candidate
    scores and ``(N, C, 4)`` boxes (frame-file pixels, returned in original pixels; the first
    candidate is the frame's box), with the clip's proposals when they were kept; notes any
    gap."""
    k, qf = p.query.key, p.query.query_frame
    scores, boxes, skipped = arrays["scores"][row], arrays["boxes"][row], arrays["skipped"]
    window = frames < qf
    keep = window & ~skipped
    proposals = None
    if "prop_embeddings" in arrays:
        # the window is a prefix of the frames: a slice (no copy) unless a frame was skipped
        rows = np.flatnonzero(keep) if (window & skipped).any() else slice(0, int(keep.sum()))
        proposals = ClipProposals(
            arrays["prop_boxes"][rows] / p.scale,
            arrays["prop_objectness"][rows],
            arrays["prop_embeddings"][rows],
        )
    notes = []
    if window.sum() < qf:
        notes.append(
            f"the clip has only {int(window.sum())} of the {qf} frames before the query frame"
        )
    if (window & skipped).any():
        notes.append(f"{int((window & skipped).sum())} unreadable frames skipped")
    if notes:
        log.warning("%s: %s", k, "; ".join(notes))
    return QueryResponse(
        k.clip_uid,
        k.annotation_index,
        k.qset_id,
        qf,
        frames[keep],
        scores[keep, 0],
        boxes[keep, 0] / p.scale,
        note="; ".join(notes) or None,
        candidate_boxes=boxes[keep] / p.scale,
        candidate_scores=scores[keep],
        proposals=proposals,
    )
