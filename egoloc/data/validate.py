"""Checks of a dataset before any long run, and the summary table of what is usable.

``egoloc prepare-ego4d`` runs them on what it wrote, ``infer.py`` refuses a dataset that fails
them and ``train.py`` reports them (and refuses a split with nothing usable). Per clip:

* its frames exist: the visual-crop frame, the response-track frames and the query frame of
  every query (a missing one names the frame pattern and the first missing file);
* the frames' size is the annotations' ``original_width x original_height``, or that shape
  scaled (boxes are rescaled to the file's size, a different shape would put them elsewhere);
* its frames on disk reach its last annotated frame;
* (VQ3D) each VQ3D query is linked to a VQ2D query whose object title agrees
  (:func:`egoloc.data.ego4d.mapping.titles_agree`), and its scan has reference renderings.

Clips of the VQ2D file without a ``clip_uid`` are skipped by the loader and counted here.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from egoloc.data.annotations import Annotations, load_annotations
from egoloc.data.ego4d.mapping import title_mismatch, titles_agree
from egoloc.data.ego4d.records import FrameBox, QueryKey
from egoloc.data.ego4d.renderings import load_renderings
from egoloc.data.ego4d.vq2d import VQ2DFile, VQ2DQuery
from egoloc.data.ego4d.vq3d import VQ3DQuery
from egoloc.data.frames import FrameSource
from egoloc.data.manifest import MANIFEST_NAME, Manifest
from egoloc.errors import EgolocError, InputError

log = logging.getLogger("egoloc.data.validate")


@dataclass
class ClipCheck:
    """What the checks found for one clip.

    Attributes:
        clip_uid, video_uid: the clip.
        frames: frame files on disk.
        size: ``(width, height)`` of the first frame read, pixels (``None``: none read).
        vq2d: ``(usable, all)`` VQ2D queries (usable: every frame it needs is there).
        vq3d: ``(usable, all)`` VQ3D queries (usable: linked, titles agree, VQ2D usable);
            ``None`` for a VQ2D-only dataset.
        problems: one line each.
    """

    clip_uid: str
    video_uid: str
    frames: int = 0
    size: tuple[int, int] | None = None
    vq2d: tuple[int, int] = (0, 0)
    vq3d: tuple[int, int] | None = None
    problems: list[str] = field(default_factory=list)


@dataclass
class ValidationReport:
    """The checks of a dataset (or of training sources).

    Attributes:
        source: what was checked (a manifest, VQ2D files).
        clips: per clip, in file order.
        problems: dataset-level lines (a missing mapping).
        warnings: what runs but gives no answer, one line each (a scan without renderings: its
            clips stay in reconstruction units and their answers are nulls).
        without_uid: VQ2D clips skipped because they have no ``clip_uid``.
    """

    source: str
    clips: list[ClipCheck] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    without_uid: int = 0

    def all_problems(self) -> list[str]:
        """Every problem line, the dataset's first, then each clip's (prefixed by its uid)."""
        return self.problems + [f"clip {c.clip_uid}: {p}" for c in self.clips for p in c.problems]

    @property
    def ok(self) -> bool:
        """Whether nothing is wrong."""
        return not self.all_problems()

    def usable(self, kind: str = "vq2d") -> tuple[int, int]:
        """``(usable, all)`` queries of ``kind`` (``vq2d`` or ``vq3d``) over the clips."""
        pairs = [getattr(c, kind) for c in self.clips if getattr(c, kind) is not None]
        return sum(p[0] for p in pairs), sum(p[1] for p in pairs)

    def table(self) -> str:
        """The summary: a row per clip, then the totals and the problems."""
        has3d = any(c.vq3d is not None for c in self.clips)
        head = f"{'clip':<10}{'video':<10}{'frames':>7}  {'size':<10}{'VQ2D':>8}"
        lines = [head + (f"{'VQ3D':>8}" if has3d else "") + "  problems"]
        for c in self.clips:
            size = f"{c.size[0]}x{c.size[1]}" if c.size else "-"
            row = f"{c.clip_uid[:8]:<10}{c.video_uid[:8]:<10}{c.frames:>7}  {size:<10}"
            row += f"{_ratio(c.vq2d):>8}"
            if has3d:
                row += f"{_ratio(c.vq3d):>8}"
            lines.append(row + f"  {len(c.problems) or '-'}")
        u2, n2 = self.usable("vq2d")
        total = f"{len(self.clips)} clips; VQ2D queries usable: {u2} of {n2}"
        if has3d:
            u3, n3 = self.usable("vq3d")
            total += f"; VQ3D queries usable: {u3} of {n3}"
        if self.without_uid:
            total += f"; {self.without_uid} clips without a clip_uid skipped"
        lines.append(total)
        lines += self.all_problems() + [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)

    def refuse(self, what: str) -> None:
        """Raise :class:`InputError` naming the first problem and their count, if any."""
        problems = self.all_problems()
        if problems:
            raise InputError(
                self.source,
                None,
                f"a dataset that passes the checks before {what}; {len(problems)} problems, the "
                f"first: {problems[0]}",
            )


def _ratio(pair: tuple[int, int] | None) -> str:
    return "-" if pair is None else f"{pair[0]}/{pair[1]}"


def _first_size(paths: Iterable[Path]) -> tuple[Path, tuple[int, int]] | None:
    for path in paths:
        image = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
        if image is not None:
            return path, (image.shape[1], image.shape[0])
    return None


def same_shape(size: tuple[int, int], original: tuple[int, int]) -> bool:
    """Whether a ``(width, height)`` is ``original`` or ``original`` scaled (to a pixel)."""
    (w, h), (ow, oh) = size, original
    return abs(w * oh - h * ow) <= max(ow, oh)


def needed_frames(q: VQ2DQuery) -> list[tuple[int, str]]:
    """``(clip frame, what it is)`` of every frame a query needs."""
    out = [(q.visual_crop.frame_number, "visual crop"), (q.query_frame, "query frame")]
    return out + [(b.frame_number, "response track") for b in q.response_track]


def check_clip(
    frames: FrameSource, clip_uid: str, video_uid: str, queries: Sequence[VQ2DQuery]
) -> tuple[ClipCheck, set[QueryKey]]:
    """The frame checks of one clip; the check and the keys of its usable queries."""
    check = ClipCheck(clip_uid, video_uid)
    on_disk = frames.frame_numbers(clip_uid)
    present = set(on_disk)
    check.frames = len(on_disk)
    if not on_disk:
        check.problems.append(
            f"no frames: expected {frames.path(clip_uid, 0)} and on (pattern {frames.pattern})"
        )
    usable: set[QueryKey] = set()
    missing: list[tuple[int, str, QueryKey]] = []
    needed: set[int] = set()
    for q in queries:
        mine = needed_frames(q)
        needed |= {n for n, _ in mine}
        gaps = [(n, what, q.key) for n, what in mine if n not in present]
        missing += gaps
        if not gaps:
            usable.add(q.key)
    check.vq2d = (len(usable), len(queries))
    if missing and on_disk:
        n, what, key = min(missing)
        check.problems.append(
            f"{len({m[0] for m in missing})} of its {len(needed)} annotated frames missing "
            f"(first: {frames.path(clip_uid, n)}, the {what} of {key}; pattern {frames.pattern})"
        )
    if on_disk and needed and max(needed) > on_disk[-1]:
        check.problems.append(
            f"its frames end at {on_disk[-1]} but its annotations reach frame {max(needed)}"
        )
    boxes: list[FrameBox] = [b for q in queries for b in (q.visual_crop, *q.response_track)]
    read = _first_size(
        frames.path(clip_uid, b.frame_number) for b in boxes if b.frame_number in present
    )
    if read is None and on_disk:
        read = _first_size([frames.path(clip_uid, on_disk[0])])
    if read is not None:
        path, check.size = read
        originals = {(b.original_width, b.original_height) for b in boxes}
        wrong = sorted(o for o in originals if not same_shape(check.size, o))
        if wrong:
            w, h = check.size
            ow, oh = wrong[0]
            check.problems.append(
                f"{path} is {w}x{h}: expected the annotations' {ow}x{oh} or that shape scaled"
            )
    return check, usable


def validate_vq2d(vq2d: VQ2DFile, frames: FrameSource, source: str) -> ValidationReport:
    """The frame checks of every clip of a VQ2D file."""
    report = ValidationReport(source, without_uid=vq2d.n_without_uid)
    for uid, info in vq2d.clips.items():
        report.clips.append(check_clip(frames, uid, info.video_uid, vq2d.by_clip(uid))[0])
    return report


def validate_dataset(
    manifest: Manifest,
    vq3d: str | os.PathLike[str] | None = None,
    annotations: Annotations | None = None,
) -> ValidationReport:
    """Every check of a dataset; the VQ3D ones when it has a VQ3D file or template (``vq3d``
    overrides the manifest's, as ``infer.py --vq3d`` does).

    Only the clips the VQ3D file asks about are checked then (the VQ2D file may hold more).

    Args:
        annotations: the dataset's files already loaded (default: loaded here, with ``vq3d``).
    """
    source = str(manifest.root / MANIFEST_NAME)
    files = annotations or load_annotations(manifest, vq3d)
    vq2d = files.vq2d
    if files.vq3d is None:
        return validate_vq2d(vq2d, manifest.frames, source)
    report = ValidationReport(source, without_uid=vq2d.n_without_uid)
    vq3d_file = files.vq3d
    mapping = files.mapping
    if mapping is None:
        report.problems.append(f"{source}: mapping: expected the VQ3D-to-VQ2D mapping file")
        mapping = {}
    by_clip: dict[str, list[VQ3DQuery]] = {}
    for q3 in vq3d_file.queries:
        by_clip.setdefault(q3.key.clip_uid, []).append(q3)
    scans: set[str] = set()
    for uid, queries3 in by_clip.items():
        info = vq2d.clips.get(uid)
        if info is None:
            check = ClipCheck(uid, queries3[0].video_uid, vq3d=(0, len(queries3)))
            check.problems.append(f"not in the VQ2D file {manifest.vq2d}")
            report.clips.append(check)
            continue
        check, usable = check_clip(manifest.frames, uid, info.video_uid, vq2d.by_clip(uid))
        good = 0
        for q3 in queries3:
            scans.add(q3.scan_uid)
            target_key = mapping.get(q3.key)
            q2 = vq2d.by_key.get(target_key) if target_key else None
            if target_key is None:
                check.problems.append(f"{q3.key}: no entry in the mapping {manifest.mapping}")
            elif q2 is None:
                check.problems.append(
                    f"{q3.key}: its mapped VQ2D query ({target_key}) is not a valid query of "
                    f"{manifest.vq2d}"
                )
            elif not titles_agree(q3, q2):
                check.problems.append(
                    f"{q3.key}: title {q3.object_title!r}, expected {title_mismatch(q2)}"
                )
            elif q2.key in usable:
                good += 1
        check.vq3d = (good, len(queries3))
        report.clips.append(check)
    for scan in sorted(scans):
        report.warnings += _renderings_problems(manifest, scan)
    return report


def _renderings_problems(manifest: Manifest, scan: str) -> list[str]:
    """Why a scan's renderings cannot register its clips (empty: they can)."""
    r = manifest.renderings.get(scan)
    if r is None:
        return [
            f"scan {scan!r}: no reference renderings in the manifest (without them no clip of it "
            "is registered to the scan, and its answers are nulls)"
        ]
    try:
        names = [name for name, _ in load_renderings(r.list_path)]
    except EgolocError as e:
        return [f"scan {scan!r}: {e}"]
    absent = [n for n in names if not (r.images_dir / n).is_file()]
    if absent:
        first = r.images_dir / absent[0]
        return [f"scan {scan!r}: {len(absent)} of {len(names)} rendering images missing ({first})"]
    return []
