"""``egoloc poses``: pose a folder of photos (in no order, or a video's frames with
``--sequential``), check every pose, and with ``--geo`` register to known camera centres.

Intrinsics are unknown and refined by the mapper: each image's own by default (photos taken at
different zooms, renderings of different fields of view), or one camera shared by all with
``--cameras shared`` (the default with ``--sequential``: a video's frames).

Matching: every pair up to ``--exhaustive-max`` images (150 by default); beyond it each image
with its 30 most similar by a bag of SIFT words learnt from the folder itself
(:func:`egoloc.geometry.sfm.matching.retrieval_pairs`). ``--geo GEO.txt`` (``name X Y Z`` lines,
the images' camera centres, metres) registers each model by the robust Sim3 of the VQ3D
pipeline. OUT receives:

* ``poses.json`` / ``poses.npz``: the poses in the project's format
  (:class:`egoloc.geometry.sfm.record.ClipPoses`; frame ``k`` is image ``k`` of
  ``images.json``'s ``per_image``), the unverified ones listed with why;
* ``images.json`` and ``images.txt``: the counts, a row per image (posed, verified or why not,
  model, inliers, mean reprojection error, focal length, centre error with ``--geo``), the Sim3
  of each model and its residual;
* ``scene.ply``: the sparse points and the cameras (green: verified, red: flagged);
* ``sfm/``: the database and models (a rerun resumes from them).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

import numpy as np

from egoloc.data.ego4d.renderings import load_renderings
from egoloc.geometry.camera import MODELS
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.folder import FolderPoses, folder_frames, known_centres, pose_folder
from egoloc.report.ply import scene_extent, sphere_points, write_ply
from egoloc.utils.io import atomic_write, write_json

log = logging.getLogger("egoloc.poses")

VERIFIED_COLOR = (40, 200, 60)
FLAGGED_COLOR = (230, 30, 30)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``egoloc poses``."""
    parser.add_argument("--images", required=True, type=Path, help="the folder of images")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--geo", type=Path, help="'name X Y Z' lines: known camera centres")
    parser.add_argument(
        "--camera-model", default="SIMPLE_RADIAL", choices=tuple(MODELS),
        help="camera model of the (unknown) intrinsics",
    )  # fmt: skip
    parser.add_argument(
        "--cameras", choices=("per-image", "shared"),
        help="intrinsics of each image its own, or shared by all "
        "(default: per-image, shared with --sequential)",
    )  # fmt: skip
    parser.add_argument(
        "--sequential", action="store_true",
        help="the images are a video's frames in name order: match each with its successors",
    )  # fmt: skip
    parser.add_argument(
        "--exhaustive-max", type=int, default=150,
        help="match every pair up to this many images; beyond, retrieved pairs",
    )  # fmt: skip
    parser.add_argument(
        "--geo-max-error", type=float, default=0.05,
        help="metres: a registered centre farther from its --geo centre is flagged",
    )  # fmt: skip
    parser.add_argument(
        "--first-octave", type=int, choices=(-1, 0), default=-1,
        help="SIFT from the doubled image (-1, finer) or the image itself (0, about 4x faster)",
    )  # fmt: skip
    parser.add_argument(
        "--max-image-size", type=int, default=-1,
        help="longest side SIFT sees, pixels (-1: full size)",
    )  # fmt: skip
    parser.add_argument("--threads", type=int, default=2, help="threads for COLMAP")


def config(args: argparse.Namespace) -> SfMConfig:
    """The pose settings of the command's arguments."""
    return SfMConfig(
        camera_model=args.camera_model,
        camera_per_image=(args.cameras or ("shared" if args.sequential else "per-image"))
        == "per-image",
        matching="sequential" if args.sequential else "unordered",
        exhaustive_max_images=args.exhaustive_max,
        first_octave=args.first_octave,
        max_image_size=args.max_image_size,
        num_threads=args.threads,
    )


def run(args: argparse.Namespace) -> int:
    """``egoloc poses``: write OUT's files and print the per-image table."""
    frames = folder_frames(args.images)
    known = None
    if args.geo is not None:
        known = known_centres(load_renderings(args.geo), frames, args.geo)
    result = pose_folder(frames, args.out / "sfm", config(args), known, args.geo_max_error)
    print(write_outputs(result, args.out))
    return 0


def summary(result: FolderPoses, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The counts, errors and registrations of a result (JSON-friendly), ``rows`` its
    :meth:`FolderPoses.rows`."""
    errors = np.array([r["centre_error_m"] for r in rows if r["verified"]
                       and r["centre_error_m"] is not None])  # fmt: skip
    return {
        "images": len(rows),
        "posed": sum(r["posed"] for r in rows),
        "flagged": sum(r["posed"] and not r["verified"] for r in rows),
        "models": sorted({r["model"] for r in rows if r["posed"]}),
        "median_error_m": float(np.median(errors)) if len(errors) else None,
        "max_error_m": float(np.max(errors)) if len(errors) else None,
        "registrations": registrations(result),
        "failure": result.poses.failure,
        "timings": result.timings,
    }


def registrations(result: FolderPoses) -> list[dict[str, Any]]:
    """Each model's registration (JSON-friendly): its Sim3, residual, images and inliers."""
    return [
        {
            "model": r.model_id,
            "sim3": None if r.sim3 is None else r.sim3.to_dict(),
            "residual_m": r.residual,
            "images": len(r.names),
            "inliers": int(np.sum(r.inliers)),
            "failure": r.failure,
        }
        for r in result.registrations
    ]


def format_table(result: FolderPoses, rows: list[dict[str, Any]]) -> str:
    """The per-image table (``rows``, its :meth:`FolderPoses.rows`), then the registrations,
    as text."""
    lines = [
        f"{'image':<24} {'posed':>5} {'model':>5} {'inliers':>7} {'reproj px':>9} "
        f"{'focal px':>8} {'centre m':>9}  verified"
    ]
    for r in rows:
        err = "" if r["centre_error_m"] is None else f"{r['centre_error_m']:.4f}"
        reproj = "" if r["reprojection_error_px"] is None else f"{r['reprojection_error_px']:.2f}"
        model = "" if r["model"] is None else str(r["model"])
        focal = "" if r["focal_px"] is None else f"{r['focal_px']:.1f}"
        verdict = "yes" if r["verified"] else ("-" if not r["posed"] else f"no: {r['reason']}")
        lines.append(
            f"{r['image']:<24} {'yes' if r['posed'] else 'no':>5} {model:>5} {r['inliers']:>7} "
            f"{reproj:>9} {focal:>8} {err:>9}  {verdict}"
        )
    for reg in registrations(result):
        if reg["sim3"] is None:
            lines.append(f"model {reg['model']}: not registered ({reg['failure']})")
        else:
            lines.append(
                f"model {reg['model']}: Sim3 scale {reg['sim3']['scale']:.4f}, residual "
                f"{reg['residual_m']:.4f} m over {reg['inliers']} of {reg['images']} images"
            )
    if result.poses.failure:
        lines.append(f"failure: {result.poses.failure}")
    return "\n".join(lines)


def write_outputs(result: FolderPoses, out: Path) -> str:
    """Write OUT's files (module docstring), each atomically; returns the table of
    ``images.txt`` (the rows are made once: each reprojects every pose's points)."""
    out.mkdir(parents=True, exist_ok=True)
    result.poses.save(out)
    rows = result.rows()
    write_json(out / "images.json", {**summary(result, rows), "per_image": rows})
    table = format_table(result, rows)
    with atomic_write(out / "images.txt") as f:
        f.write(table + "\n")
    poses = result.poses
    centres = poses.T_world_cam[poses.posed, :3, 3].reshape(-1, 3)
    radius = 0.01 * scene_extent(poses.points3d, centres)
    parts, colors = [poses.points3d], [np.full((len(poses.points3d), 3), 160, np.uint8)]
    for i in np.flatnonzero(poses.posed):
        ball = sphere_points(poses.T_world_cam[i, :3, 3], radius, n=200)
        parts.append(ball)
        color = VERIFIED_COLOR if poses.verified[i] else FLAGGED_COLOR
        colors.append(np.tile(np.array(color, np.uint8), (len(ball), 1)))
    write_ply(out / "scene.ply", np.concatenate(parts), np.concatenate(colors))
    return table
