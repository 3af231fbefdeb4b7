"""Poses of real scan renderings (EgoLoc's ``geo_register`` folders: images of an Ego4D
Matterport scan with each camera's centre in ``geo.txt``), ours beside EgoLoc's own COLMAP
commands (a benchmark, not a test).

For each scan folder under ``--renderings`` (a ``geo.txt`` and its images):

* ``ours``: :func:`egoloc.geometry.sfm.folder.pose_folder` as ``egoloc poses --geo`` runs it
  (unknown intrinsics, SIMPLE_RADIAL, a camera per image, every pair matched, a robust Sim3 per
  model, every pose checked);
* ``peer`` (``--peer``, Debian's ``colmap`` package, 3.8): EgoLoc's commands as its
  ``register_colmap_to_matterport.py`` calls them, with an unordered matcher in place of its
  vocabulary tree (none can be downloaded here): ``feature_extractor`` (CPU SIFT, COLMAP's
  defaults), ``exhaustive_matcher``, ``mapper``, then ``model_aligner`` on every model with
  ``--robust_alignment 1 --robust_alignment_max_error 5 --alignment_type custom
  --estimate_scale 1`` and ``geo.txt`` as reference; an image takes the pose of the first
  (largest) aligned model that registered it. COLMAP flags nothing.

Both run on ``--threads`` threads (2). Per scan and pipeline: ``images``, ``posed``,
``flagged`` (posed but not verified), ``median_error_m``, ``p90_error_m``, ``max_error_m``
(centre error after the Sim3, over the posed unflagged images), ``wrong_unflagged`` (unflagged
poses over 5 cm), ``wrong_flagged``, ``seconds`` (wall) and ``cpu_seconds`` (user and system
time of all its threads and processes: the fairer comparison on a shared machine); ours also
``flagged_by_checks`` and ``wrong_unflagged_by_checks``: the same without the ``geo.txt``
distance check (the checks a clip's frames get, which know no centre). ``summary`` adds them up
per pipeline.

Each pipeline's figures of a scan are saved beside its work (``figures.json``); with
``--resume`` a scan whose figures were saved with the same settings is not run again, so a long
peer run can be done once, apart (``--only peer``), and joined to ours later.

    python benchmarks/real_renderings.py --renderings /tmp/scans --json real.json [--peer]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from egoloc.cli import setup_logging
from egoloc.data.ego4d.renderings import load_renderings
from egoloc.geometry.pose import pose_from_colmap
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.folder import folder_frames, known_centres, pose_folder
from egoloc.geometry.sfm.verify import verify_poses
from egoloc.utils.io import read_json, write_json

log = logging.getLogger("egoloc.bench")

WRONG_M = 0.05
"""A pose whose centre is farther than this from its ``geo.txt`` centre is wrong."""


def cpu_seconds() -> float:
    """User and system seconds of this process's threads and of its finished children."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        total += usage.ru_utime + usage.ru_stime
    return total


def scan_figures(
    images: int, errors: dict[str, float], flagged: set[str], seconds: float, cpu: float
) -> dict[str, Any]:
    """The figures of one pipeline on one scan.

    Args:
        images: the scan's images.
        errors: centre error (metres) of every posed image, by name.
        flagged: the posed images it flagged.
        seconds: its wall time.
        cpu: its CPU time (:func:`cpu_seconds` after less before).
    """
    kept = np.array([e for n, e in errors.items() if n not in flagged])

    def stat(q: float) -> float | None:
        return float(np.percentile(kept, q)) if len(kept) else None

    return {
        "images": images,
        "posed": len(errors),
        "flagged": len(flagged),
        "median_error_m": stat(50),
        "p90_error_m": stat(90),
        "max_error_m": stat(100),
        "wrong_unflagged": int(np.sum(kept > WRONG_M)),
        "wrong_flagged": sum(errors[n] > WRONG_M for n in flagged),
        "seconds": seconds,
        "cpu_seconds": cpu,
    }


def run_ours(scan: Path, work: Path, conf: SfMConfig) -> dict[str, Any]:
    frames = folder_frames(scan)
    known = known_centres(load_renderings(scan / "geo.txt"), frames, scan / "geo.txt")
    shutil.rmtree(work, ignore_errors=True)
    t, c = time.perf_counter(), cpu_seconds()
    result = pose_folder(frames, work, conf, known, WRONG_M)
    seconds, cpu = time.perf_counter() - t, cpu_seconds() - c
    names = result.names
    errors = {names[fn]: e for fn, e in result.centre_errors.items()}
    flagged = {names[fn] for fn in result.poses.unverified if names[fn] in errors}
    checks = verify_poses(dataclasses.replace(result.poses, unverified={}), conf).unverified
    by_checks = {names[fn] for fn in checks if names[fn] in errors}
    out = scan_figures(len(frames), errors, flagged, seconds, cpu)
    out["flagged_by_checks"] = len(by_checks)
    out["wrong_unflagged_by_checks"] = sum(
        e > WRONG_M for n, e in errors.items() if n not in by_checks
    )
    out["models"] = sorted({int(m) for m in result.poses.model_id[result.poses.posed]})
    out["per_image"] = {r["image"]: r for r in result.rows()}
    return out


def _colmap(*args: str) -> None:
    done = subprocess.run(["colmap", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"colmap {args[0]} failed: {done.stderr[-2000:]}")


def run_peer(scan: Path, work: Path, threads: int) -> dict[str, Any]:
    geo = dict(load_renderings(scan / "geo.txt"))
    shutil.rmtree(work, ignore_errors=True)
    (work / "sparse").mkdir(parents=True)
    (work / "list.txt").write_text("".join(f"{n}\n" for n in geo))
    db, th = str(work / "database.db"), str(threads)
    t, c = time.perf_counter(), cpu_seconds()
    _colmap("feature_extractor", "--database_path", db, "--image_path", str(scan),
            "--image_list_path", str(work / "list.txt"), "--SiftExtraction.use_gpu", "0",
            "--SiftExtraction.num_threads", th)  # fmt: skip
    _colmap("exhaustive_matcher", "--database_path", db, "--SiftMatching.use_gpu", "0",
            "--SiftMatching.num_threads", th)  # fmt: skip
    _colmap("mapper", "--database_path", db, "--image_path", str(scan), "--output_path",
            str(work / "sparse"), "--Mapper.num_threads", th)  # fmt: skip
    models = sorted((p for p in (work / "sparse").iterdir() if p.name.isdigit()),
                    key=lambda p: int(p.name))  # fmt: skip
    errors: dict[str, float] = {}
    for model in models:
        aligned = work / "aligned" / model.name
        aligned.mkdir(parents=True)
        try:
            _colmap("model_aligner", "--input_path", str(model), "--output_path", str(aligned),
                    "--ref_images_path", str(scan / "geo.txt"), "--ref_is_gps", "0",
                    "--robust_alignment", "1", "--alignment_type", "custom",
                    "--estimate_scale", "1", "--robust_alignment_max_error", "5")  # fmt: skip
            rec = pycolmap.Reconstruction(aligned)
        except (RuntimeError, ValueError) as e:
            log.warning("%s: model %s not aligned: %s", scan.name, model.name, e)
            continue
        for image in rec.images.values():
            if image.has_pose and image.name not in errors and image.name in geo:
                centre = pose_from_colmap(image)[:3, 3]
                errors[image.name] = float(np.linalg.norm(centre - geo[image.name]))
    seconds, cpu = time.perf_counter() - t, cpu_seconds() - c
    out = scan_figures(len(geo), errors, set(), seconds, cpu)
    out["models"] = len(models)
    return out


def summarise(scans: dict[str, dict[str, Any]], side: str) -> dict[str, Any]:
    rows = [s[side] for s in scans.values() if side in s]
    keys = (
        "images",
        "posed",
        "flagged",
        "wrong_unflagged",
        "wrong_flagged",
        "seconds",
        "cpu_seconds",
    )
    out: dict[str, Any] = {k: sum(r.get(k, 0) for r in rows) for k in keys}
    out["median_error_m_per_scan"] = [r["median_error_m"] for r in rows]
    if side == "ours":
        out["flagged_by_checks"] = sum(r["flagged_by_checks"] for r in rows)
        out["wrong_unflagged_by_checks"] = sum(r["wrong_unflagged_by_checks"] for r in rows)
    return out


def run_side(
    side: str, scan: Path, work: Path, settings: dict[str, Any], resume: bool, conf: SfMConfig
) -> dict[str, Any]:
    """One pipeline's figures of one scan, saved in ``work/figures.json`` with ``settings``;
    with ``resume``, figures saved before with the same settings are taken as they are."""
    saved = work / "figures.json"
    if resume and saved.is_file():
        record = read_json(saved)
        if record.get("settings") == settings:
            log.info("%s %s: figures of an earlier run (%s)", scan.name, side, saved)
            return dict(record["figures"])
    if side == "ours":
        figures = run_ours(scan, work, conf)
    else:
        figures = run_peer(scan, work, settings["threads"])
    write_json(saved, {"settings": settings, "figures": figures})
    return figures


def _mm(value: float | None) -> str:
    return "-" if value is None else f"{value * 1000:.1f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--renderings", type=Path, required=True, help="folder of scan folders")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--peer", action="store_true", help="also EgoLoc's COLMAP 3.8 commands")
    p.add_argument("--only", choices=("ours", "peer"), help="run this pipeline alone")
    p.add_argument(
        "--resume",
        action="store_true",
        help="take the saved figures of scans done before with the same settings",
    )
    p.add_argument("--seed", type=int, default=0, help="RANSAC and mapper seed (ours)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--max-image-size", type=int, default=-1, help="ours: longest side SIFT sees")
    p.add_argument("--work", type=Path, default=Path("work") / "bench_real_renderings")
    p.add_argument("--scans", nargs="*", help="only these scan folders (names), in this order")
    args = p.parse_args(argv)
    setup_logging()
    conf = SfMConfig(camera_model="SIMPLE_RADIAL", camera_per_image=True, matching="unordered",
                     max_image_size=args.max_image_size, num_threads=args.threads,
                     seed=args.seed)  # fmt: skip
    folders = sorted(d for d in args.renderings.iterdir() if (d / "geo.txt").is_file())
    if args.scans:  # in the order given
        folders = [args.renderings / name for name in args.scans]
    sides = ("ours", "peer") if args.peer else ("ours",)
    if args.only:
        sides = (args.only,)
    settings = {
        "ours": {"sfm": conf.fingerprint(), "threads": args.threads, "wrong_m": WRONG_M},
        "peer": {"colmap": _colmap_version() if "peer" in sides else None,
                 "threads": args.threads, "wrong_m": WRONG_M},
    }  # fmt: skip
    scans: dict[str, dict[str, Any]] = {}
    for scan in folders:
        scans[scan.name] = {}
        for side in sides:
            work = args.work / side / scan.name
            scans[scan.name][side] = run_side(side, scan, work, settings[side], args.resume, conf)
            write_json(args.json, {"scans": scans})  # what is done so far
    result = {
        "settings": {
            "seed": args.seed,
            "max_image_size": args.max_image_size,
            "threads": args.threads,
            "wrong_m": WRONG_M,
            "peer": settings["peer"]["colmap"],
        },
        "machine": f"{os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f} at the end",
        "scans": scans,
        "summary": {side: summarise(scans, side) for side in sides},
    }
    write_json(args.json, result)
    print(f"{'scan':<18} {'side':<5} {'images':>6} {'posed':>5} {'flagged':>7} "
          f"{'median mm':>9} {'p90 mm':>7} {'max mm':>8} {'wrong unfl.':>11} {'seconds':>8} "
          f"{'cpu s':>8}")  # fmt: skip
    for name, by_side in scans.items():
        for side, r in by_side.items():
            print(f"{name:<18} {side:<5} {r['images']:>6} {r['posed']:>5} {r['flagged']:>7} "
                  f"{_mm(r['median_error_m']):>9} {_mm(r['p90_error_m']):>7} "
                  f"{_mm(r['max_error_m']):>8} {r['wrong_unflagged']:>11} "
                  f"{r['seconds']:>8.1f} {r.get('cpu_seconds', float('nan')):>8.1f}")  # fmt: skip
    return 0


def _colmap_version() -> str:
    done = subprocess.run(["colmap", "help"], capture_output=True, text=True)
    first = (done.stdout or done.stderr).strip().splitlines()
    return first[0] if first else "unknown"


if __name__ == "__main__":
    sys.exit(main())
