"""How the pose stage scales with the clip's length (a benchmark, not a test).

For each length of ``--frames`` (default 300, 600, 1200, 2400 frames at 5 fps), a synthetic
world of one room and one clip of that length (medium difficulty, the default frame size; the
walk wanders the room and comes back to places it saw) is made from ``--seed``, and the clip
is posed by the default configuration with the dataset's intrinsics
(:func:`egoloc.geometry.clip_poses.pose_clip`: features, matching, mapping, localisation of
the frames the mapper left out, registration to the scan by its reference renderings), from
an empty folder (the stage's caches of an earlier run are removed first). Each length runs in
a process of its own, so its peak memory is its own. Per length:

- ``total_s`` and ``s_per_step`` (features, matching, mapping, merging, localization,
  extension when it ran, registration; seconds on this machine with ``--threads`` threads);
- ``peak_rss_mb``: the peak resident memory of that process (and of any child it ran);
- ``posed_fraction``; ``median_center_error_rel``, ``p90_center_error_rel``: camera-centre
  error over the room's largest dimension; ``median_rotation_error_deg`` (posed frames of a
  registered clip, against the world's true poses);
- ``aligned``: the same three errors after the least-squares similarity that best fits the
  posed frames' centres to the true ones, the treatment the peer's poses get (below);

and ``time_exponent``: the slope of log ``total_s`` against log frames between the shortest
and the longest length.

``--peer`` also runs the commands EgoLoc poses its clips with (COLMAP 3.8's command line:
``feature_extractor`` with the dataset's RADIAL_FISHEYE intrinsics as one camera,
``sequential_matcher``, the default ``mapper``) on the same frames with the same threads, up
to ``--peer-max-frames`` (or at the lengths ``--peer-frames`` names). Its loop detection
needs a vocabulary tree, a download, so it runs without it. The peer's model is in
reconstruction units and not registered to the scan: its errors are measured after the
least-squares similarity that best fits its camera centres to the true ones (a fit that
favours it; this project's errors come from its own registration). The benchmark installs
nothing: without a ``colmap`` program (Debian: ``apt-get install colmap``) ``--peer`` stops
at once and says so. ``speedup_vs_peer`` is the peer's ``total_s`` over this project's at
the longest length both ran to the end; ``vs_peer`` sets the two side by side there:
``posed_fraction`` and the three errors (this project's ``aligned`` ones, so both get the
same fit), each as ``{"ours", "peer"}``, with ``posed_no_less`` and ``error_no_worse`` (the
median centre error).

``--peer-budget-s S`` stops the peer at a length once it has run ``S`` seconds there in this
run: that length's record says where (``"stopped": {"step", "after_s"}``, no ``total_s``, no
pose figures; ``after_s`` is a lower bound on the peer's time there), and
``speedup_vs_peer_at_least`` gives ``after_s`` over this project's ``total_s`` at the longest
length stopped so. The peer's mapper writes a snapshot of its model every
:data:`SNAPSHOT_IMAGES` registered images, and a later run continues a stopped length: the
steps it finished are kept, and the mapper starts again from its last snapshot (``parts``
lists each run, what it ran and where it continued from). The mapper's seconds count up to
that snapshot; the work after it is done again. So a mapper that needs longer than one
session can be measured over several (each part also reloads the database once, seconds
against hours). A stopped matcher's half-written database cannot be continued: the length
starts again. COLMAP writes only the continued model of a continued mapper, so its other
models, if any, are not counted. An interrupt (Ctrl-C, i.e. SIGINT to the run's process group)
stops the peer as its budget does, with ``"interrupted": true`` in ``stopped``: the length in
progress records where it stopped, the longer peer lengths are not run, and the run writes
its figures so far; a later run continues the length.

Each length's record is kept in the work folder (``ours-N.json``, ``peer-N.json``) with the
settings it was measured with; a later run with the same seed, threads and settings reuses a
finished record instead of measuring again (``"reused": true`` in its record; ``--fresh``
measures every length anew). A run killed outright loses only the length it was in.

Usage::

    python benchmarks/poses_scaling.py --seed 5 --json scaling.json [--frames 300,1200] [--peer]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from egoloc.cli import setup_logging
from egoloc.data.ego4d.intrinsics import load_intrinsics
from egoloc.data.ego4d.renderings import load_renderings
from egoloc.data.manifest import Manifest
from egoloc.data.synthetic.export import generate_world
from egoloc.data.synthetic.settings import WorldSettings
from egoloc.data.synthetic.truth import load_clip_truth, load_world
from egoloc.errors import EgolocError, InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.clip_poses import pose_clip
from egoloc.geometry.pose import camera_center, rotation_angle_deg
from egoloc.geometry.registration import ReferenceRenderings
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.mapping import read_model
from egoloc.geometry.sim3 import estimate_sim3
from egoloc.pipeline import clip_frames
from egoloc.utils.io import read_json, write_json

log = logging.getLogger("egoloc.benchmarks.poses_scaling")

LENGTHS = (300, 600, 1200, 2400)
STEPS = ("features", "matching", "mapping", "merging", "localization", "extension", "registration")
ERROR_KEYS = ("median_center_error_rel", "p90_center_error_rel", "median_rotation_error_deg")
# what a record of each mode must have to be reused (records from before a key was added are not)
RECORD_KEYS = {"ours": ("peak_rss_mb", "aligned"), "peer": ("peak_rss_mb",)}
SNAPSHOT_IMAGES = 50  # the peer's mapper writes its model every this many registered images


def world_of(frames: int) -> WorldSettings:
    """One medium room with one clip of ``frames`` frames and no queries (they play no part)."""
    return WorldSettings(
        scenes=1, clips_per_scene=1, frames=frames, queries_per_clip=0, difficulty="medium"
    )


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, required=True, help="seed of the synthetic worlds")
    p.add_argument("--json", type=Path, required=True, help="where to write the figures")
    p.add_argument(
        "--frames",
        default=",".join(map(str, LENGTHS)),
        help="comma-separated clip lengths in frames",
    )
    p.add_argument("--work", type=Path, help="folder for the worlds and poses (default: ./work)")
    p.add_argument("--threads", type=int, default=2, help="threads of either pose stage")
    p.add_argument("--peer", action="store_true", help="also run EgoLoc's COLMAP 3.8 commands")
    p.add_argument("--peer-max-frames", type=int, default=1200, help="longest clip for the peer")
    p.add_argument(
        "--peer-frames",
        help="comma-separated lengths for the peer, among --frames (default: those up to "
        "--peer-max-frames)",
    )
    p.add_argument("--colmap", default="colmap", help="the peer's COLMAP program")
    p.add_argument(
        "--peer-budget-s",
        type=float,
        help="stop the peer at a length after this many seconds (its time is then a lower bound)",
    )
    p.add_argument("--fresh", action="store_true", help="measure lengths already measured again")
    # one length in this process (the parent runs each length through this)
    p.add_argument("--one", choices=("ours", "peer"), help=argparse.SUPPRESS)
    p.add_argument("--length", type=int, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--resume", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    try:
        args.lengths = sorted({int(n) for n in str(args.frames).split(",") if n.strip()})
    except ValueError:
        p.error(f"--frames: expected comma-separated integers, got {args.frames!r}")
    if not args.lengths or min(args.lengths) < 30:
        p.error("--frames: expected lengths of at least 30 frames")
    if args.peer_frames is None:
        args.peer_lengths = [n for n in args.lengths if n <= args.peer_max_frames]
    else:
        try:
            args.peer_lengths = sorted({int(n) for n in args.peer_frames.split(",") if n.strip()})
        except ValueError:
            p.error(f"--peer-frames: expected comma-separated integers, got {args.peer_frames!r}")
        if not set(args.peer_lengths) <= set(args.lengths):
            p.error(f"--peer-frames: expected lengths among --frames {args.lengths}, "
                    f"got {args.peer_lengths}")  # fmt: skip
    if args.peer_budget_s is not None and not args.peer_budget_s > 0:
        p.error(f"--peer-budget-s: expected a positive number of seconds, got {args.peer_budget_s}")
    return args


def errors_against_truth(
    T_world_cam: np.ndarray, T_true: np.ndarray, room: float, align: bool
) -> dict[str, float | None]:
    """Centre (over ``room``) and rotation errors of posed frames.

    Args:
        T_world_cam: ``(K, 4, 4)`` estimated poses of the posed frames.
        T_true: ``(K, 4, 4)`` their true poses.
        room: the room's largest dimension, metres.
        align: first fit a similarity from the estimated centres to the true ones (for poses
            in reconstruction units); its rotation applies to the orientations too.

    Returns:
        ``median_center_error_rel``, ``p90_center_error_rel``, ``median_rotation_error_deg``
        (``None`` each when no frame is posed).
    """
    if len(T_world_cam) == 0:
        return dict.fromkeys(ERROR_KEYS)
    if align:
        sim = estimate_sim3(camera_center(T_world_cam), camera_center(T_true))
        T_world_cam = sim.apply_pose(T_world_cam)
    err = np.linalg.norm(camera_center(T_world_cam) - camera_center(T_true), axis=1) / room
    rot = rotation_angle_deg(T_world_cam[:, :3, :3], T_true[:, :3, :3])
    return {
        "median_center_error_rel": float(np.median(err)),
        "p90_center_error_rel": float(np.percentile(err, 90)),
        "median_rotation_error_deg": float(np.median(rot)),
    }


def make_world(args: argparse.Namespace, frames: int) -> Manifest:
    """The world of one length (reused when it exists with the same seed and settings)."""
    return generate_world(
        args.work / f"world-{frames}", args.seed, world_of(frames), overwrite=True
    )


def run_ours(args: argparse.Namespace, frames: int) -> dict[str, Any]:
    """Pose the clip of one length with this project's default configuration."""
    manifest = make_world(args, frames)
    clip_uid = sorted(load_world(manifest)["clips"])[0]
    truth = load_clip_truth(manifest, clip_uid)
    settings = world_of(frames)
    assert manifest.intrinsics is not None  # a synthetic world writes its intrinsics
    camera = load_intrinsics(manifest.intrinsics)[truth.scan_uid][
        (settings.width, settings.height)
    ].camera
    r = manifest.renderings[truth.scan_uid]
    renderings = ReferenceRenderings(r.images_dir, tuple(load_renderings(r.list_path)), camera)
    conf = SfMConfig(num_threads=args.threads)
    work = args.work / f"poses-{frames}"
    if work.exists():  # the stage's caches of an earlier run would be timed, not the stage
        shutil.rmtree(work)
    poses = pose_clip(clip_frames(manifest.frames, clip_uid), renderings, work, conf, camera)
    posed = np.flatnonzero(poses.posed)
    rows = posed if poses.registered else np.zeros(0, dtype=int)
    room = float(np.max(truth.room_size))
    errors = errors_against_truth(
        poses.T_world_cam[rows], truth.T_world_cam[poses.frame_numbers[rows]], room, align=False
    )
    aligned = errors_against_truth(
        poses.T_world_cam[posed],
        truth.T_world_cam[poses.frame_numbers[posed]],
        room,
        align=len(posed) >= 3,
    )
    timings = poses.timings
    return {
        "frames": frames,
        "total_s": float(timings.get("total", math.nan)),
        "s_per_step": {step: float(timings[step]) for step in STEPS if step in timings},
        "posed_fraction": float(np.mean(poses.posed)),
        **errors,
        "aligned": aligned,
        "registered": poses.registered,
        "failure": poses.failure,
        "localization": poses.report.get("localization") if poses.report else None,
    }


def read_colmap_text_images(path: Path) -> dict[str, np.ndarray]:
    """``name -> T_world_cam (4, 4)`` from a COLMAP ``images.txt`` (``cam_from_world`` as
    ``QW QX QY QZ TX TY TZ``; each image takes two lines)."""
    from scipy.spatial.transform import Rotation

    poses: dict[str, np.ndarray] = {}
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    for line in lines[0::2]:
        parts = line.split()
        if len(parts) < 10:
            continue
        qw, qx, qy, qz, tx, ty, tz = map(float, parts[1:8])
        R = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ np.array([tx, ty, tz])
        poses[parts[9]] = T
    return poses


def peer_commands(
    colmap: str, work: Path, images: Path, camera: Camera, threads: int, resume: Path | None
) -> list[tuple[str, list[str]]]:
    """EgoLoc's COLMAP 3.8 pose commands (loop detection off: no vocabulary tree here). The
    mapper also writes a snapshot of its model every :data:`SNAPSHOT_IMAGES` registered
    images into ``work/snapshots``, and continues from the snapshot ``resume`` when given."""
    db, sparse = work / "database.db", work / "sparse"
    params = ",".join(f"{v:.10g}" for v in camera.params)
    return [
        (
            "features",
            [
                colmap,
                "feature_extractor",
                "--database_path", str(db),
                "--image_path", str(images),
                "--ImageReader.camera_model", camera.model,
                "--ImageReader.single_camera", "1",
                "--ImageReader.camera_params", params,
                "--SiftExtraction.num_threads", str(threads),
                "--SiftExtraction.use_gpu", "0",
            ],
        ),
        (
            "matching",
            [
                colmap,
                "sequential_matcher",
                "--database_path", str(db),
                "--SiftMatching.num_threads", str(threads),
                "--SiftMatching.use_gpu", "0",
                "--SequentialMatching.loop_detection", "0",
            ],
        ),
        (
            "mapping",
            [
                colmap,
                "mapper",
                "--database_path", str(db),
                "--image_path", str(images),
                "--output_path", str(sparse),
                "--Mapper.num_threads", str(threads),
                "--Mapper.snapshot_path", str(work / "snapshots"),
                "--Mapper.snapshot_images_freq", str(SNAPSHOT_IMAGES),
                *(["--input_path", str(resume)] if resume is not None else []),
            ],
        ),
    ]  # fmt: skip


def run_steps(
    commands: Sequence[tuple[str, list[str]]], budget_s: float | None, logs: Path
) -> tuple[dict[str, float], dict[str, Any] | None, dict[str, float]]:
    """Run the ``(step, argv)`` commands in turn, each writing its output to
    ``logs/<step>.log`` (appended to): the seconds of each step; ``None``, or, when ``budget_s``
    ran out first or an interrupt came, ``{"step", "after_s"}`` for the step that was stopped
    (``"interrupted": True`` added for an interrupt; its seconds so far are in the first dict);
    and when each step started (seconds since the epoch)."""
    steps: dict[str, float] = {}
    started: dict[str, float] = {}
    start = time.perf_counter()
    for step, argv in commands:
        t = time.perf_counter()
        started[step] = time.time()
        left = None if budget_s is None else max(budget_s - (t - start), 0.0)
        log_path = logs / f"{step}.log"
        with log_path.open("a") as out:
            out.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n")
            out.flush()
            try:
                done = subprocess.run(argv, stdout=out, stderr=subprocess.STDOUT, timeout=left)
            except (subprocess.TimeoutExpired, KeyboardInterrupt) as e:  # run has killed it
                steps[step] = time.perf_counter() - t
                stopped = {"step": step, "after_s": time.perf_counter() - start}
                if isinstance(e, KeyboardInterrupt):
                    stopped["interrupted"] = True
                return steps, stopped, started
        steps[step] = time.perf_counter() - t
        if done.returncode != 0:
            tail = log_path.read_text(errors="replace").strip()[-400:]
            raise RuntimeError(f"the peer's {step} ({argv[1]}) failed, see {log_path}: {tail}")
    return steps, None, started


def snapshot_images(model: Path) -> int:
    """How many registered images a COLMAP binary model folder holds (the count that opens
    its ``images.bin``; 0 when it cannot be read)."""
    try:
        with (model / "images.bin").open("rb") as f:
            head = f.read(8)
    except OSError:
        return 0
    return int.from_bytes(head, "little") if len(head) == 8 else 0


def written_at(folder: Path) -> float:
    """When the last file of ``folder`` was written (seconds since the epoch; 0 if empty)."""
    return max((f.stat().st_mtime for f in folder.iterdir()), default=0.0)


def model_readable(model: Path) -> bool:
    """Whether the COLMAP model in ``model`` reads whole (a snapshot that the budget's kill cut
    short does not)."""
    try:
        read_model(model)
    except InputError:
        return False
    return True


def resume_snapshot(
    snapshots: Path, readable: Callable[[Path], bool] | None = None
) -> tuple[Path, float] | None:
    """The mapper's snapshot to continue from, and when it was written (seconds since the
    epoch): the last one of its first model that is ``readable`` (a snapshot with fewer images
    than the one before it belongs to a model begun after the first ended, and continuing from
    it would lose that first model); ``None`` when there is no such snapshot. ``readable``
    defaults to :func:`model_readable`."""
    if not snapshots.is_dir():
        return None
    readable = readable or model_readable
    found = [(written_at(f), snapshot_images(f), f) for f in snapshots.iterdir()]
    first: list[tuple[float, int, Path]] = []
    for written, n, folder in sorted(found):
        if n == 0:
            continue
        if first and n < first[-1][1]:
            break
        first.append((written, n, folder))
    for written, _, folder in reversed(first):
        if readable(folder):
            return folder, written
    return None


def carried_over(record: dict[str, Any]) -> dict[str, float]:
    """The seconds of the peer's work that a run continuing the stopped ``record`` keeps: its
    ``s_per_step`` (the steps finished, and of the stopped mapper, its work up to the snapshot
    the next run continues from). A record stopped before the mapper keeps nothing (the
    matcher's half-written database cannot be continued, so the length starts again), nor does
    the mapper of a record from before the mapper wrote snapshots (one without ``parts``)."""
    stopped = record.get("stopped")
    if not isinstance(stopped, dict) or stopped.get("step") != "mapping":
        return {}
    kept = {k: float(v) for k, v in record["s_per_step"].items()}
    if "parts" not in record:
        kept["mapping"] = 0.0
    return kept


def run_peer(args: argparse.Namespace, frames: int) -> dict[str, Any]:
    """Pose the clip of one length with EgoLoc's COLMAP commands; errors after a fit to the
    true centres (the largest model: COLMAP's mapper may split the clip). With ``args.resume``,
    continue the stopped record at ``args.out``: where its mapper was stopped, only the mapper
    runs again, from its last snapshot (:func:`carried_over`, :func:`resume_snapshot`)."""
    manifest = make_world(args, frames)
    clip_uid = sorted(load_world(manifest)["clips"])[0]
    truth = load_clip_truth(manifest, clip_uid)
    settings = world_of(frames)
    assert manifest.intrinsics is not None
    camera = load_intrinsics(manifest.intrinsics)[truth.scan_uid][
        (settings.width, settings.height)
    ].camera
    work = args.work / f"peer-{frames}"
    images, snapshots = work / "images", work / "snapshots"
    clip = {
        f"{fn:06d}{Path(path).suffix}": (fn, path)
        for fn, path in clip_frames(manifest.frames, clip_uid)
    }
    names = {name: fn for name, (fn, _) in clip.items()}
    earlier: dict[str, Any] = read_json(args.out) if args.resume else {}
    carried = carried_over(earlier) if earlier else {}
    if carried and not ((work / "database.db").is_file() and images.is_dir()):
        log.warning("peer: %d frames: %s lacks the database; starting again", frames, work)
        carried = {}
    resume = resume_snapshot(snapshots) if carried else None
    if carried:
        parts = list(earlier.get("parts") or [{
            "budget_s": earlier["measured_with"].get("budget_s"),
            "ran_s": earlier["s_per_step"],
            "stopped": earlier["stopped"],
            "continued_from": None,
        }])  # fmt: skip
        for folder in snapshots.iterdir() if snapshots.is_dir() else ():
            if resume is None or written_at(folder) > resume[1]:  # written after: lost work
                shutil.rmtree(folder)
        shutil.rmtree(work / "sparse", ignore_errors=True)
        log.info("peer: %d frames: continuing the mapper from %s",
                 frames, resume[0] if resume else "the start")  # fmt: skip
    else:
        parts = []
        if work.exists():
            shutil.rmtree(work)
        images.mkdir(parents=True)
        for name, (_, path) in clip.items():
            os.symlink(Path(path).resolve(), images / name)
    (work / "sparse").mkdir()
    snapshots.mkdir(exist_ok=True)
    commands = peer_commands(
        args.colmap, work, images, camera, args.threads, resume[0] if resume else None
    )
    steps, stopped, started = run_steps(commands[-1:] if carried else commands,
                                        args.peer_budget_s, work)  # fmt: skip
    parts.append({
        "budget_s": args.peer_budget_s,
        "ran_s": steps,
        "stopped": stopped,
        "continued_from": None if resume is None
        else {"snapshot": resume[0].name, "images": snapshot_images(resume[0])},
    })  # fmt: skip
    counted = dict(carried)
    for step, seconds in steps.items():
        counted[step] = counted.get(step, 0.0) + seconds
    if stopped is not None:
        record: dict[str, Any] = {"frames": frames, "total_s": None, "parts": parts}
        after = sum(carried.values()) + sum(steps.values())
        stopped["after_s"] = max(after, float(earlier["stopped"]["after_s"]) if carried else 0.0)
        if stopped["step"] == "mapping":
            latest = resume_snapshot(snapshots)
            kept = 0.0
            if latest is not None and latest[1] >= started["mapping"]:
                kept = latest[1] - started["mapping"]
            counted["mapping"] = carried.get("mapping", 0.0) + kept
            record["resume_from"] = None if latest is None else {
                "snapshot": latest[0].name, "images": snapshot_images(latest[0]),
            }  # fmt: skip
        none = dict.fromkeys(("posed_fraction", *ERROR_KEYS, "models"))
        return {**record, "s_per_step": counted, "stopped": stopped, **none}
    # a mapper continued from a snapshot writes the one model it continued into sparse/ itself
    sparse = work / "sparse"
    models = [sparse] if (sparse / "images.bin").is_file() else sorted(sparse.iterdir())
    best: dict[str, np.ndarray] = {}
    for model in models:
        text = work / "text" / model.name
        text.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            [args.colmap, "model_converter", "--input_path", str(model), "--output_path",
             str(text), "--output_type", "TXT"],
            check=True, capture_output=True,
        )  # fmt: skip
        posed = read_colmap_text_images(text / "images.txt")
        if len(posed) > len(best):
            best = posed
    fns = np.array([names[n] for n in best], dtype=int)
    T = np.array([best[n] for n in best]).reshape(-1, 4, 4)
    errors = errors_against_truth(
        T, truth.T_world_cam[fns], float(np.max(truth.room_size)), align=len(fns) >= 3
    )
    return {
        "frames": frames,
        "total_s": float(sum(counted.values())),
        "s_per_step": counted,
        "stopped": None,
        "parts": parts,
        "posed_fraction": len(best) / len(names),
        **errors,
        "models": len(models),
        "alignment": "least-squares similarity to the true camera centres",
    }


def measured_with(args: argparse.Namespace, mode: str, frames: int) -> dict[str, Any]:
    """What a length's record depends on: the seed, the length, the threads, and this
    project's SfM settings or the peer's program."""
    setup: dict[str, Any] = {
        "seed": args.seed,
        "mode": mode,
        "frames": frames,
        "threads": args.threads,
    }
    if mode == "ours":
        setup["sfm"] = dataclasses.asdict(SfMConfig(num_threads=args.threads))
    else:
        setup["colmap"] = args.colmap
    normalised: dict[str, Any] = json.loads(json.dumps(setup))  # tuples as JSON reads them
    return normalised


def earlier_record(path: Path, setup: dict[str, Any], fresh: bool) -> dict[str, Any] | None:
    """The record at ``path`` when it was measured with ``setup`` (and ``fresh`` is off),
    marked ``"reused"``; ``None`` when there is none, it is unreadable, or its settings
    differ. The peer's budget plays no part: it bounds one run, and a record that a budget
    stopped is continued by the next run (:func:`run_child`). Records from before the budget
    left the settings still carry it; it is ignored."""
    if fresh or not path.is_file():
        return None
    try:
        earlier: dict[str, Any] = read_json(path)
    except (OSError, ValueError, EgolocError):  # unreadable or cut short: measure again
        return None
    before = earlier.get("measured_with")
    if not isinstance(before, dict) or {**before, "budget_s": None} != {**setup, "budget_s": None}:
        return None
    if any(k not in earlier for k in RECORD_KEYS[setup["mode"]]):
        return None
    return {**earlier, "reused": True}


def child_args(
    args: argparse.Namespace, mode: str, frames: int, out: Path, resume: bool = False
) -> list[str]:
    """The command-line arguments of the process that measures one length: every setting
    its record depends on (:func:`measured_with`), the length, where to write, and whether to
    continue the stopped record there."""
    argv = ["--seed", str(args.seed), "--json", str(args.json), "--work", str(args.work)]
    argv += ["--threads", str(args.threads), "--colmap", args.colmap]
    if args.peer_budget_s is not None:
        argv += ["--peer-budget-s", str(args.peer_budget_s)]
    argv += ["--resume"] if resume else []
    return [*argv, "--one", mode, "--length", str(frames), "--out", str(out)]


def run_child(args: argparse.Namespace, mode: str, frames: int) -> dict[str, Any]:
    """Run one length in a process of its own; its record with ``peak_rss_mb`` added. The
    record of an earlier run with the same settings is reused (unless ``--fresh``), or, where
    a budget stopped it, continued."""
    out = args.work / f"{mode}-{frames}.json"
    setup = measured_with(args, mode, frames)
    earlier = earlier_record(out, setup, args.fresh)
    if earlier is not None and earlier.get("stopped") is None:
        log.info("%s: %d frames: reusing %s", mode, frames, out)
        return earlier
    resume = earlier is not None
    argv = [sys.executable, __file__, *child_args(args, mode, frames, out, resume)]
    log.info("%s: %d frames%s", mode, frames, ": continuing where it was stopped" * resume)
    proc = subprocess.Popen(argv)
    interrupted = False
    while True:
        try:
            _, status, usage = os.wait4(proc.pid, 0)
            break
        except KeyboardInterrupt:  # the child has it too, and records where it stopped
            interrupted = True
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(
            f"{mode} at {frames} frames "
            + (f"interrupted: {out} not written" if interrupted else "failed")
            + f" (exit {proc.returncode})"
        )
    record: dict[str, Any] = read_json(out)
    child_rss = record.pop("children_peak_rss_kb", 0)
    record["peak_rss_mb"] = max(usage.ru_maxrss, child_rss) / 1024  # Linux: kilobytes
    if earlier is not None and record.get("parts") and len(record["parts"]) > 1:
        record["peak_rss_mb"] = max(record["peak_rss_mb"], earlier["peak_rss_mb"])
    record["measured_with"] = setup
    write_json(out, record)
    return record


def time_exponent(records: Sequence[dict[str, Any]]) -> float | None:
    """Slope of log total time against log frames between the shortest and longest length."""
    if len(records) < 2:
        return None
    a, b = records[0], records[-1]
    return math.log(b["total_s"] / a["total_s"]) / math.log(b["frames"] / a["frames"])


def compare_with_peer(
    ours: Sequence[dict[str, Any]], peer: Sequence[dict[str, Any]]
) -> dict[str, Any]:
    """``speedup_vs_peer``: the peer's ``total_s`` over ours at the longest length the peer
    finished, and ``vs_peer``: the posed fractions and errors there (ours ``aligned``, as the
    peer's are), ``posed_no_less`` and ``error_no_worse`` (median centre error);
    ``speedup_vs_peer_at_least``: ``{"frames", "value"}``, the peer's seconds until its budget
    stopped it over our ``total_s``, at the longest length it was stopped at. Each is ``None``
    where there is no such length that both ran."""
    by_frames = {r["frames"]: r for r in ours}
    ours_total = {n: r["total_s"] for n, r in by_frames.items()}
    both = [r for r in peer if r["frames"] in ours_total]
    done = [r for r in both if r.get("stopped") is None]
    cut = [r for r in both if r.get("stopped") is not None]
    out: dict[str, Any] = {
        "speedup_vs_peer": None,
        "speedup_vs_peer_at_least": None,
        "vs_peer": None,
    }
    if done:
        theirs = done[-1]
        mine = by_frames[theirs["frames"]]
        out["speedup_vs_peer"] = theirs["total_s"] / mine["total_s"]
        side = {k: {"ours": mine["aligned"][k], "peer": theirs[k]} for k in ERROR_KEYS}
        side["posed_fraction"] = {"ours": mine["posed_fraction"], "peer": theirs["posed_fraction"]}
        err = side["median_center_error_rel"]
        out["vs_peer"] = {
            "frames": theirs["frames"],
            **side,
            "posed_no_less": mine["posed_fraction"] >= theirs["posed_fraction"],
            "error_no_worse": None
            if err["ours"] is None or err["peer"] is None
            else err["ours"] <= err["peer"],
        }
    if cut:
        n = cut[-1]["frames"]
        out["speedup_vs_peer_at_least"] = {
            "frames": n,
            "value": cut[-1]["stopped"]["after_s"] / ours_total[n],
        }
    return out


def table(name: str, records: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of one configuration's lengths."""
    head = ["frames", *STEPS[:3], "total_s", "rss_mb", "posed", "c_err_med", "c_err_p90", "rot"]
    rows = [f"{name}", " ".join(f"{h:>11}" for h in head)]
    for r in records:
        s = r["s_per_step"]

        def num(v: float | None, fmt: str) -> str:
            return f"{v:{fmt}}" if v is not None else "-"

        cells = [str(r["frames"]), *(num(s.get(k), ".1f") for k in STEPS[:3])]
        cells += [num(r["total_s"], ".1f"), num(r["peak_rss_mb"], ".0f")]
        cells += [num(r["posed_fraction"], ".3f"), num(r["median_center_error_rel"], ".4f")]
        cells += [num(r["p90_center_error_rel"], ".4f"), num(r["median_rotation_error_deg"], ".2f")]
        rows.append(" ".join(f"{c:>11}" for c in cells))
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging()
    args.work = (args.work or Path("work") / f"bench_poses_scaling_{args.seed}").resolve()
    args.work.mkdir(parents=True, exist_ok=True)
    if args.one is not None:
        import resource

        try:
            record = (run_ours if args.one == "ours" else run_peer)(args, args.length)
        except KeyboardInterrupt:  # where the peer's step was running, run_peer recorded it
            return 130
        record["children_peak_rss_kb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        write_json(args.out, record)
        return 0
    if args.peer and shutil.which(args.colmap) is None:
        raise SystemExit(
            f"--peer: no {args.colmap!r} program; on Debian: apt-get install colmap "
            "(version 3.8, the one EgoLoc uses), or pass --colmap PATH"
        )
    ours = [run_child(args, "ours", n) for n in args.lengths]
    result: dict[str, Any] = {
        "seed": args.seed,
        "settings": {
            "world": dataclasses.asdict(world_of(args.lengths[0])) | {"frames": args.lengths},
            "sfm": dataclasses.asdict(SfMConfig(num_threads=args.threads)),
            "threads": args.threads,
        },
        "lengths": ours,
        "time_exponent": time_exponent(ours),
    }
    print(table("egoloc (default configuration)", ours))
    if args.peer:
        peer = []
        for n in args.peer_lengths:
            peer.append(run_child(args, "peer", n))
            if (peer[-1].get("stopped") or {}).get("interrupted"):
                break  # the longer lengths are not run
        result["peer"] = {
            "commands": "COLMAP 3.8: feature_extractor, sequential_matcher (no loop "
            "detection), mapper",
            "budget_s": args.peer_budget_s,
            "lengths": peer,
            "time_exponent": time_exponent([r for r in peer if r.get("stopped") is None]),
        }
        result |= compare_with_peer(ours, peer)
        print(table("peer (EgoLoc's COLMAP commands)", peer))
        for r in peer:
            if r.get("stopped"):
                where = f"{r['stopped']['step']} after {r['stopped']['after_s']:.0f} s"
                snap = r.get("resume_from")
                kept = f"; a rerun continues from {snap['images']} images" if snap else ""
                by = "an interrupt" if r["stopped"].get("interrupted") else "the budget"
                print(f"peer at {r['frames']} frames: stopped by {by} in {where}{kept}")
        print(f"speedup_vs_peer: {result['speedup_vs_peer']}")
        print(f"speedup_vs_peer_at_least: {result['speedup_vs_peer_at_least']}")
        print(f"vs_peer: {json.dumps(result['vs_peer'])}")
    print(f"time_exponent: {result['time_exponent']}")
    write_json(args.json, result)
    print(json.dumps({"json": str(args.json)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
