"""``egoloc prepare-ego4d``: make a dataset folder of one split from an Ego4D download.

    egoloc prepare-ego4d --ego4d ~/ego4d_data --split val --out data/val \\
        --egoloc-data EgoLoc/data --workers 8
    egoloc prepare-ego4d --ego4d ~/ego4d_data --split train --out data/train --frames annotated

Val and test prepare the clips of the split's VQ3D file (the test split: the template a
submission fills) with the side files VQ3D needs; train, or ``--vq2d-only``, prepares every
clip of the VQ2D file for training and retrieval. A clip's frames come from its full-scale
video, else its clip file (``--videos``), or from frames another script extracted
(``--adopt DIR`` with ``--adopt-layout``, or ``--adopt-pattern`` and ``--adopt-offset``).
Clips already complete are skipped; a clip that fails is named with the reason and the others
go on; the annotation files of the dataset hold the clips whose frames are complete. The run
ends with the checks of :mod:`egoloc.data.validate` and their table. Exit code 0 when every
clip is ready (and, for val and test, VQ3D too), 1 otherwise.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import shutil
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from egoloc.data.ego4d.fields import require_finite
from egoloc.data.ego4d.intrinsics import load_intrinsics
from egoloc.data.ego4d.mapping import load_mapping
from egoloc.data.ego4d.records import ClipInfo
from egoloc.data.ego4d.vq2d import VQ2DFile, load_vq2d
from egoloc.data.ego4d.vq3d import VQ3DFile, load_vq3d
from egoloc.data.frames import FrameSource
from egoloc.data.manifest import Manifest, Renderings
from egoloc.data.validate import ValidationReport, needed_frames, validate_dataset
from egoloc.errors import InputError
from egoloc.prepare.frames import (
    ADOPT_LAYOUTS,
    FRAME_PATTERN,
    STEP,
    AdoptJob,
    ClipOutcome,
    DecodeJob,
    clip_length,
    complete_clips,
    link_or_copy,
    run_job,
)
from egoloc.prepare.layout import (
    DOWNLOAD_HINT,
    RELEASES,
    RENDERINGS_LIST,
    SCAN_FOLDERS,
    SPLITS,
    SideFile,
    find_annotations,
    find_side_files,
    video_candidates,
)
from egoloc.utils.io import read_json, write_json

log = logging.getLogger("egoloc.prepare.command")

FRAMES_DIR = "frames"


@dataclass(frozen=True)
class PrepareOptions:
    """The command's settings (the options of :func:`add_arguments`)."""

    ego4d: Path
    split: str
    out: Path
    release: str | None = None
    videos: str = "auto"
    frames: str = "all"
    clips: tuple[str, ...] = ()
    workers: int = 1
    vq2d_only: bool = False
    vq3d_data: Path | None = None
    egoloc_data: Path | None = None
    mapping: Path | None = None
    intrinsics: Path | None = None
    template: Path | None = None
    renderings: Path | None = None
    vq2d: Path | None = None
    vq3d: Path | None = None
    adopt: Path | None = None
    adopt_layout: str | None = None
    adopt_pattern: str | None = None
    adopt_offset: int | None = None
    progress: bool = True


@dataclass
class Prepared:
    """What a run made.

    Attributes:
        manifest: the dataset written.
        outcomes: per clip of this run, its job's outcome.
        failed: clip uid -> why it is not in the dataset, one line.
        notes: what is missing for VQ3D, and side files that could not be used, one line each.
        report: the checks of the dataset written.
        ready: the clips of the dataset (frames complete), sorted.
    """

    manifest: Manifest
    ready: list[str] = field(default_factory=list)
    outcomes: list[ClipOutcome] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    report: ValidationReport | None = None

    @property
    def ok(self) -> bool:
        """Every clip is ready, nothing is missing, the checks found nothing."""
        return not self.failed and not self.notes and (self.report is None or self.report.ok)


def _check_split(found: str | None, split: str, path: Path) -> None:
    if found is not None and found != split:
        raise InputError(path, "videos[].split", f'"{split}" (the --split asked for)', found)


def _adopt_source(opts: PrepareOptions) -> tuple[FrameSource, int] | None:
    """The frames to adopt and the file number of clip frame 0, as the options give them."""
    if opts.adopt is None:
        if opts.adopt_layout or opts.adopt_pattern or opts.adopt_offset is not None:
            raise InputError("--adopt", None, "the folder of the frames to adopt")
        return None
    if opts.adopt_layout is not None:
        if opts.adopt_pattern or opts.adopt_offset is not None:
            raise InputError("--adopt-layout", None, "either a layout or a pattern and an offset")
        pattern, offset = ADOPT_LAYOUTS[opts.adopt_layout]
    elif opts.adopt_pattern is None or opts.adopt_offset is None:
        layouts = "; ".join(f"{k}: {p} from {o}" for k, (p, o) in ADOPT_LAYOUTS.items())
        raise InputError(
            "--adopt",
            None,
            f"--adopt-layout ({layouts}) or both --adopt-pattern and --adopt-offset: the frame "
            "numbering of another script's files is never guessed",
        )
    else:
        pattern, offset = opts.adopt_pattern, opts.adopt_offset
    if not opts.adopt.is_dir():
        raise InputError(opts.adopt, None, "an existing folder of extracted frames")
    return FrameSource(opts.adopt, pattern), offset


def _frames_of(opts: PrepareOptions, vq2d: VQ2DFile, info: ClipInfo) -> tuple[int, ...]:
    """The clip frames to decode: all of the clip, or only those its annotations name."""
    uid = info.clip_uid
    if opts.frames == "annotated":
        numbers = {n for q in vq2d.by_clip(uid) for n, _ in needed_frames(q)}
        if numbers:
            return tuple(sorted(numbers))
    n = clip_length(info)
    if n is None:
        raise InputError(
            vq2d.path,
            f"clip {uid}",
            "video_start_frame and video_end_frame (or clip_start_sec and clip_end_sec): the "
            "clip's length",
        )
    return tuple(range(n))


def _check_video_frames(vq2d: VQ2DFile, info: ClipInfo) -> None:
    """The annotations' own ``video_frame_number`` of each box must be ``video_start_frame +
    6 k``: the mapping the frames are cut with."""
    start = info.video_start_frame
    if start is None:
        return
    for q in vq2d.by_clip(info.clip_uid):
        for box in (q.visual_crop, *q.response_track):
            vfn = box.video_frame_number
            if vfn is not None and vfn != start + STEP * box.frame_number:
                raise InputError(
                    vq2d.path,
                    f"{q.key} frame {box.frame_number}: video_frame_number",
                    f"video_start_frame + 6 x frame_number = {start + STEP * box.frame_number}",
                    vfn,
                )


def make_job(
    opts: PrepareOptions,
    vq2d: VQ2DFile,
    uid: str,
    adopt: tuple[FrameSource, int] | None,
) -> DecodeJob | AdoptJob:
    """The job that makes one clip's frames.

    Raises:
        InputError: the clip is not in the VQ2D file, its fields do not give its frames, or
            none of its videos is in the download.
    """
    info = vq2d.clips.get(uid)
    if info is None:
        raise InputError(vq2d.path, f"clip {uid}", "this clip (asked for by the VQ3D file)")
    if adopt is not None:
        return AdoptJob(uid, *adopt)
    _check_video_frames(vq2d, info)
    frames = _frames_of(opts, vq2d, info)
    candidates = video_candidates(opts.ego4d, info.video_uid, uid, opts.videos, opts.release)
    for kind, path in candidates:
        if not path.is_file():
            continue
        if kind == "clips":
            return DecodeJob(uid, path, kind, 0, frames)
        if info.video_start_frame is None:
            raise InputError(vq2d.path, f"clip {uid}.video_start_frame", "the clip's first frame")
        return DecodeJob(uid, path, kind, info.video_start_frame, frames)
    raise InputError(
        candidates[0][1],
        None,
        f"the video of clip {uid} (or one of {len(candidates) - 1} other places; "
        f"ego4d --datasets full_scale --video_uids {info.video_uid})",
    )


def _run_jobs(
    jobs: Sequence[DecodeJob | AdoptJob], root: Path, workers: int, progress: bool
) -> list[ClipOutcome]:
    """Every job, in ``workers`` processes (one: in this process)."""
    bar = tqdm(total=len(jobs), desc="clips", unit="clip", disable=not progress)
    outcomes: list[ClipOutcome] = []
    try:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                outcomes.append(run_job(job, root, progress, 1))
                bar.update(1)
        else:
            # spawned, not forked: a fork of a process whose decoder threads ran can hang
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
                futures = [
                    pool.submit(run_job, job, root, progress, 1 + i % workers)
                    for i, job in enumerate(jobs)
                ]
                for future in futures:
                    outcomes.append(future.result())
                    bar.update(1)
    finally:
        bar.close()
    return outcomes


def cut_to_clips(raw: dict[str, Any], keep: set[str]) -> dict[str, Any]:
    """A VQ2D or VQ3D file's JSON with only the clips ``keep`` (each kept as it was; videos
    left without a clip dropped)."""
    videos = []
    for video in raw["videos"]:
        clips = [c for c in video["clips"] if c.get("clip_uid") in keep]
        if clips:
            videos.append({**video, "clips": clips})
    return {**raw, "videos": videos}


def cut_mapping(raw: dict[str, Any], keep: set[str]) -> dict[str, Any]:
    """A mapping file's JSON with only the clips ``keep``."""
    out = {}
    for video_uid, clips in raw.items():
        mine = {uid: v for uid, v in clips.items() if uid in keep}
        if mine:
            out[video_uid] = mine
    return out


def _copy_renderings(
    side: SideFile, scans: set[str], out: Path, notes: list[str]
) -> dict[str, Renderings]:
    """Link each scan's reference renderings into ``out/scans/<folder>/``; a scan whose folder
    or list is missing gets a note instead."""
    result: dict[str, Renderings] = {}
    if side.path is None:
        return result
    for scan in sorted(scans):
        folder = SCAN_FOLDERS.get(scan)
        if folder is None:
            known = ", ".join(sorted(SCAN_FOLDERS))
            notes.append(f"scan {scan!r}: not in the scan-id table (SCAN_FOLDERS: {known})")
            continue
        source = side.path / folder
        listing = source / RENDERINGS_LIST
        if not listing.is_file():
            notes.append(
                f"{listing}: expected the 'name X Y Z' list of scan {scan!r}'s renderings "
                f"(it comes from {side.origin})"
            )
            continue
        target = out / "scans" / folder
        for path in sorted(source.iterdir()):
            if path.is_file():
                link_or_copy(path, target / path.name)
        result[scan] = Renderings(target / RENDERINGS_LIST, target)
    return result


def prepare(opts: PrepareOptions) -> Prepared:
    """Prepare one split (see the module docstring).

    Raises:
        InputError: the split's VQ2D annotations are missing or of another split, or a bad
            option; what concerns one clip or one side file only is reported in the result.
    """
    if opts.split not in SPLITS:
        raise InputError("--split", None, " or ".join(SPLITS), opts.split)
    adopt = _adopt_source(opts)
    out = opts.out
    vq2d_path = opts.vq2d
    if vq2d_path is None:
        vq2d_path, looked = find_annotations(opts.ego4d, "vq2d", opts.split, opts.release)
        if vq2d_path is None:
            raise InputError(
                looked[0], None, f"the {opts.split} VQ2D annotations ({DOWNLOAD_HINT})"
            )
    vq2d = load_vq2d(vq2d_path)
    _check_split(vq2d.split, opts.split, vq2d_path)
    notes: list[str] = []
    vq3d: VQ3DFile | None = None
    side: dict[str, SideFile] = {}
    if opts.split != "train" and not opts.vq2d_only:
        side = find_side_files(
            opts.split,
            opts.vq3d_data,
            opts.egoloc_data,
            mapping=opts.mapping,
            intrinsics=opts.intrinsics,
            template=opts.template,
            renderings=opts.renderings,
        )
        vq3d_path = opts.vq3d or (side["template"].path if "template" in side else None)
        places: list[Path] = []
        if vq3d_path is None:
            vq3d_path, places = find_annotations(opts.ego4d, "vq3d", opts.split, opts.release)
        if vq3d_path is None:
            notes.append(
                f"the {opts.split} VQ3D annotations: not found (looked for {places[0]} and "
                f"{len(places) - 1} more places); they come from {DOWNLOAD_HINT}"
            )
        else:
            vq3d = load_vq3d(vq3d_path)
            _check_split(vq3d.split, opts.split, vq3d_path)
        notes += [s.missing for name, s in side.items() if s.path is None and name != "template"]
    wanted = list(vq3d.clips if vq3d is not None else vq2d.clips)
    result = Prepared(
        Manifest(out, out / "vq2d.json", FrameSource(out / FRAMES_DIR, FRAME_PATTERN))
    )
    if opts.clips:
        source = vq3d.path if vq3d is not None else vq2d.path
        for uid in opts.clips:
            if uid not in wanted:
                result.failed[uid] = f"{source}: clip {uid}: expected a clip of this file (--clips)"
        wanted = [uid for uid in wanted if uid in set(opts.clips)]
    jobs = []
    for uid in wanted:
        try:
            jobs.append(make_job(opts, vq2d, uid, adopt))
        except InputError as e:
            result.failed[uid] = str(e)
    frames_root = out / FRAMES_DIR
    result.outcomes = _run_jobs(jobs, frames_root, opts.workers, opts.progress)
    result.failed |= {o.clip_uid: o.error for o in result.outcomes if o.error}
    keep = complete_clips(frames_root) & set(vq2d.clips)
    result.ready = sorted(keep)
    require_finite(vq2d.raw, vq2d_path)  # what the loader does not read is copied as it is
    write_json(out / "vq2d.json", cut_to_clips(vq2d.raw, keep))
    files: dict[str, Any] = {"vq2d": str(vq2d_path)}
    manifest_args: dict[str, Any] = {}
    if vq3d is not None and vq3d.path is not None:
        name = "vq3d_template.json" if opts.split == "test" else "vq3d.json"
        require_finite(vq3d.raw, vq3d.path)
        write_json(out / name, cut_to_clips(vq3d.raw, keep))
        manifest_args["template" if opts.split == "test" else "vq3d"] = out / name
        files["vq3d"] = str(vq3d.path)
        scans = {q.scan_uid for q in vq3d.queries if q.key.clip_uid in keep}
        manifest_args["renderings"] = _copy_renderings(side["renderings"], scans, out, notes)
    if side.get("mapping") and side["mapping"].path is not None:
        load_mapping(side["mapping"].path)  # a bad file is refused here, named, not copied
        write_json(out / "mapping.json", cut_mapping(read_json(side["mapping"].path), keep))
        manifest_args["mapping"] = out / "mapping.json"
    if side.get("intrinsics") and side["intrinsics"].path is not None:
        load_intrinsics(side["intrinsics"].path)  # a bad file is refused here, not mid-run
        shutil.copyfile(side["intrinsics"].path, out / "intrinsics.json")
        manifest_args["intrinsics"] = out / "intrinsics.json"
    files |= {k: str(s.path) for k, s in side.items() if s.path is not None}
    result.manifest = Manifest(
        root=out,
        vq2d=out / "vq2d.json",
        frames=FrameSource(frames_root, FRAME_PATTERN),
        split=opts.split,
        name=f"ego4d-{opts.split}",
        extra={"prepared_by": "egoloc prepare-ego4d", "sources": files, "failed": result.failed},
        **manifest_args,
    )
    result.manifest.write()
    result.notes = notes
    result.report = validate_dataset(result.manifest)
    result.report.without_uid = vq2d.n_without_uid  # counted in the download's file, not cut
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``egoloc prepare-ego4d``."""
    parser.add_argument(
        "--ego4d", type=Path, required=True, help="the ego4d tool's --output_directory"
    )
    parser.add_argument("--split", choices=SPLITS, required=True)
    parser.add_argument("--out", type=Path, required=True, help="the dataset folder to write")
    parser.add_argument(
        "--release", choices=RELEASES, help="read only this release (default: v1, else v2)"
    )
    parser.add_argument(
        "--videos",
        choices=("auto", "full_scale", "clips"),
        default="auto",
        help="decode from the full-scale videos or the clip files (auto: full-scale, else clips)",
    )
    parser.add_argument(
        "--frames",
        choices=("all", "annotated"),
        default="all",
        help="every clip frame (VQ3D needs them) or only the annotated ones (VQ2D training)",
    )
    parser.add_argument("--clips", nargs="+", default=(), metavar="UID", help="only these clips")
    parser.add_argument("--workers", type=int, default=1, help="clips decoded in parallel")
    parser.add_argument(
        "--vq2d-only", action="store_true", help="no VQ3D side files: a VQ2D dataset"
    )
    side = parser.add_argument_group("VQ3D side files")
    side.add_argument(
        "--vq3d-data", type=Path, help="Ego4D episodic-memory's VQ3D/data (or the checkout)"
    )
    side.add_argument("--egoloc-data", type=Path, help="EgoLoc's data folder (or the checkout)")
    side.add_argument("--mapping", type=Path, help="the VQ3D-to-VQ2D mapping file")
    side.add_argument("--intrinsics", type=Path, help="the per-scan intrinsics file")
    side.add_argument("--template", type=Path, help="the test template (--split test)")
    side.add_argument("--renderings", type=Path, help="the folder of the scans' rendering folders")
    side.add_argument("--vq2d", type=Path, help="the VQ2D annotations instead of the download's")
    side.add_argument("--vq3d", type=Path, help="the VQ3D annotations instead of the download's")
    adopt = parser.add_argument_group("frames extracted by other scripts")
    adopt.add_argument("--adopt", type=Path, metavar="DIR", help="take the frames from DIR")
    adopt.add_argument(
        "--adopt-layout", choices=sorted(ADOPT_LAYOUTS), help="their naming and numbering"
    )
    adopt.add_argument(
        "--adopt-pattern", help="their file pattern, e.g. {clip_uid}/{frame_number:06d}.jpg"
    )
    adopt.add_argument("--adopt-offset", type=int, help="the file number of clip frame 0")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Prepare the split and print the checks' table; 0 when everything is ready."""
    options = {k: v for k, v in vars(args).items() if k in PrepareOptions.__dataclass_fields__}
    options["clips"] = tuple(args.clips)
    result = prepare(PrepareOptions(**options, progress=not args.no_progress))
    if result.report is not None:
        print(result.report.table())
    for uid, why in sorted(result.failed.items()):
        print(f"not prepared: {why}" if uid in why else f"not prepared: clip {uid}: {why}")
    for note in result.notes:
        print(f"VQ3D needs {note}")
    print(
        f"dataset: {result.manifest.root / 'manifest.json'} ({len(result.ready)} clips ready, "
        f"{len(result.failed)} not prepared)"
    )
    return 0 if result.ok else 1
