"""Which poses of a result can be trusted: :func:`verify_poses` flags the poses that a check
refuses, with the reason, in ``ClipPoses.unverified``; :meth:`ClipPoses.trusted` then drops them
before anything answers from them.

A pose is checked against the sparse points it observes (its 2D-3D inliers, reprojected
through its own pose and intrinsics (``ClipPoses.camera_of``), pixels as in
:mod:`egoloc.geometry.camera`):

* support: at least ``SfMConfig.verify_min_points`` observed points;
* spread: its observations occupy at least ``SfMConfig.verify_min_cells`` cells of a 4x4 grid
  over the image (points bunched in one corner fix the pose's position poorly);
* fit: its mean reprojection error is at most ``SfMConfig.verify_error_ratio`` times the
  median of the mean errors of its model's poses (and above ``SfMConfig.verify_error_floor``
  pixels: an error that small is never refused). Bundle adjustment spreads the misfit of a
  block of views placed wrongly (repeated structure, a wrong join of two parts of the scene)
  over that block, so its views fit their points visibly worse than the rest of the model.

With known positions of some images (``geo.txt`` lines in scan frame metres, registered by a
Sim3), a pose whose centre lands more than a given distance from its known one is flagged too
(:func:`flag_far_from_known`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from egoloc.geometry.pose import invert_pose, transform_points
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.record import ClipPoses

GRID = 4
"""The spread check's grid: ``GRID x GRID`` cells over the image."""


@dataclasses.dataclass(frozen=True)
class PoseFit:
    """How one posed frame fits the points it observes.

    Attributes:
        points: observed points (its 2D-3D inliers).
        mean_error: their mean reprojection error, pixels (NaN without points).
        cells: grid cells of the image its observations occupy (of ``GRID**2``).
    """

    points: int
    mean_error: float
    cells: int


def pose_fits(poses: ClipPoses) -> dict[int, PoseFit]:
    """The :class:`PoseFit` of every posed frame, by frame number (empty without a camera)."""
    out: dict[int, PoseFit] = {}
    for i in np.flatnonzero(poses.posed):
        fn = int(poses.frame_numbers[i])
        camera = poses.camera_of(fn)
        if camera is None:
            continue
        pixels, ids = poses.observations(fn)
        if not len(ids):
            out[fn] = PoseFit(0, float("nan"), 0)
            continue
        in_cam = transform_points(invert_pose(poses.T_world_cam[i]), poses.points3d[ids])
        error = np.linalg.norm(camera.project(in_cam) - pixels, axis=1)
        col = np.clip((pixels[:, 0] * GRID / camera.width).astype(np.int64), 0, GRID - 1)
        row = np.clip((pixels[:, 1] * GRID / camera.height).astype(np.int64), 0, GRID - 1)
        cells = len(np.unique(row * GRID + col))
        mean = float(np.nanmean(error)) if np.isfinite(error).any() else float("inf")
        out[fn] = PoseFit(len(ids), mean, cells)
    return out


def verify_poses(poses: ClipPoses, conf: SfMConfig) -> ClipPoses:
    """Flag the poses the checks of this module's docstring refuse.

    Args:
        poses: a result (any units).
        conf: ``verify`` (off: nothing flagged), ``verify_min_points``, ``verify_min_cells``,
            ``verify_error_ratio``, ``verify_error_floor``.

    Returns:
        ``poses`` with ``unverified`` holding the refused frames and why (flags set before are
        kept), and ``report["verification"]`` each posed frame's fit.
    """
    if not conf.verify:
        return poses
    fits = pose_fits(poses)
    model = {int(fn): int(m) for fn, m in zip(poses.frame_numbers, poses.model_id, strict=True)}
    medians: dict[int, float] = {}
    for m in set(model[fn] for fn in fits):
        errors = [f.mean_error for fn, f in fits.items() if model[fn] == m]
        medians[m] = float(np.nanmedian(errors)) if np.isfinite(errors).any() else float("nan")
    flags = dict(poses.unverified)
    for fn, fit in fits.items():
        limit = max(conf.verify_error_ratio * medians[model[fn]], conf.verify_error_floor)
        if fit.points < conf.verify_min_points:
            why = f"supported by {fit.points} points (verify_min_points {conf.verify_min_points})"
        elif fit.cells < conf.verify_min_cells:
            why = (
                f"its {fit.points} points lie in {fit.cells} of {GRID * GRID} image cells "
                f"(verify_min_cells {conf.verify_min_cells})"
            )
        elif not fit.mean_error <= limit:
            why = (
                f"reprojection error {fit.mean_error:.2f} px, over {limit:.2f} px "
                f"({conf.verify_error_ratio:g} x its model's median "
                f"{medians[model[fn]]:.2f} px)"
            )
        else:
            continue
        flags.setdefault(fn, why)
    report = {
        str(fn): {
            "points": f.points,
            "mean_error_px": f.mean_error if np.isfinite(f.mean_error) else None,
            "cells": f.cells,
        }
        for fn, f in sorted(fits.items())
    }
    return dataclasses.replace(
        poses, unverified=flags, report={**poses.report, "verification": report}
    )


def flag_far_from_known(
    poses: ClipPoses, known: Mapping[int, np.ndarray], max_error: float
) -> tuple[ClipPoses, dict[int, float]]:
    """Flag the registered poses whose centres land over ``max_error`` from their known ones.

    Args:
        poses: a registered result (scan frame, metres).
        known: frame number -> known camera centre, shape ``(3,)``, metres.
        max_error: metres.

    Returns:
        ``(poses with those flagged, centre error of every posed frame with a known centre)``.
    """
    errors: dict[int, float] = {}
    flags = dict(poses.unverified)
    for i in np.flatnonzero(poses.posed):
        fn = int(poses.frame_numbers[i])
        if fn not in known:
            continue
        err = float(np.linalg.norm(poses.T_world_cam[i, :3, 3] - np.asarray(known[fn])))
        errors[fn] = err
        if err > max_error:
            flags.setdefault(
                fn, f"its centre is {err:.3f} m from the given one (over {max_error:g} m)"
            )
    return dataclasses.replace(poses, unverified=flags), errors
