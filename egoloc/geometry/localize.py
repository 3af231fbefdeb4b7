"""From detections to 3D: back-projection, query-frame vectors and triangulation.

A response frame with pose ``T_world_cam``, a detection box and the object's z-depth gives a
world point ``T_world_cam @ (unproject(box_center) * depth)`` (the camera model's real
distortion is inverted, so fisheye frames are handled). The answer to a visual query is that
point expressed in the query frame's camera coordinates, ``inverse(T_world_query) @ point``
(EgoLoc's Eq. 1); see :func:`to_camera_frame`. Pose, pixel and depth conventions are those of
:mod:`egoloc.geometry.pose` and :mod:`egoloc.geometry.camera`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import invert_pose, transform_points
from egoloc.utils.checks import as_array

_GN_ITERS = 10


def backproject(
    pixels: ArrayLike, depth: ArrayLike, camera: Camera, T_world_cam: ArrayLike
) -> np.ndarray:
    """World points seen at ``pixels`` at z-depth ``depth``.

    Args:
        pixels: pixel coordinates, shape ``(..., 2)``.
        depth: z-depths, shape ``(...)`` (broadcasting with ``pixels[..., 0]``).
        camera: the intrinsics of the frames.
        T_world_cam: camera-to-world pose, shape ``(4, 4)`` or ``(..., 4, 4)``.

    Returns:
        World points, shape ``(..., 3)``; NaN where the depth is not a positive finite number
        or the pixel has no ray in front of the camera.
    """
    pixels = as_array(pixels, (2,), "pixels")
    depth = np.asarray(depth, dtype=np.float64)
    T = as_array(T_world_cam, (4, 4), "T_world_cam")
    try:
        np.broadcast_shapes(pixels.shape[:-1], depth.shape, T.shape[:-2])
    except ValueError:
        raise ValueError(
            f"backproject: pixels {pixels.shape}, depth {depth.shape} and T_world_cam "
            f"{T.shape} do not broadcast (expected (..., 2), (...), (..., 4, 4))"
        ) from None
    valid = np.isfinite(depth) & (depth > 0)
    points_cam = camera.unproject(pixels) * np.where(valid, depth, np.nan)[..., None]
    return transform_points(T, points_cam)


def to_camera_frame(points_world: ArrayLike, T_world_cam: ArrayLike) -> np.ndarray:
    """Express world points in a camera's frame (x right, y down, z forward).

    With the query frame's pose this is the query-frame vector of the benchmark.

    Args:
        points_world: shape ``(..., 3)``.
        T_world_cam: camera-to-world pose, shape ``(4, 4)`` or ``(..., 4, 4)``.

    Returns:
        Camera-frame coordinates, shape ``(..., 3)``.
    """
    points_world = as_array(points_world, (3,), "points_world")
    return transform_points(invert_pose(as_array(T_world_cam, (4, 4), "T_world_cam")), points_world)


def box_center(xyxy: ArrayLike) -> np.ndarray:
    """Centres of boxes ``x1, y1, x2, y2``.

    Args:
        xyxy: shape ``(..., 4)``.

    Returns:
        ``((x1 + x2) / 2, (y1 + y2) / 2)``, shape ``(..., 2)``.
    """
    xyxy = as_array(xyxy, (4,), "xyxy")
    return (xyxy[..., :2] + xyxy[..., 2:]) / 2.0


def _reprojection(
    point: np.ndarray, pixels: np.ndarray, cameras: Sequence[Camera], T_cam_world: np.ndarray
) -> np.ndarray:
    """Pixel residuals ``project_i(point) - pixels_i`` of one or more points.

    Args:
        point: shape ``(..., 3)``.
        pixels: shape ``(N, 2)``.
        cameras: N cameras.
        T_cam_world: world-to-camera transforms, shape ``(N, 4, 4)``.

    Returns:
        Shape ``(..., N, 2)``.
    """
    p_cam = transform_points(T_cam_world, point[..., None, :])
    proj = np.stack([cam.project(p_cam[..., i, :]) for i, cam in enumerate(cameras)], axis=-2)
    return proj - pixels


def triangulate(
    pixels: ArrayLike,
    cameras: Camera | Sequence[Camera],
    T_world_cams: ArrayLike,
    min_parallax_deg: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate one point from N views.

    Linear triangulation (DLT) on the undistorted rays, then Gauss-Newton on the pixel
    reprojection error through the full camera models.

    Args:
        pixels: the point's pixel in each view, shape ``(N, 2)``, N >= 2.
        cameras: one camera shared by all views, or N cameras.
        T_world_cams: camera-to-world poses, shape ``(N, 4, 4)``.
        min_parallax_deg: the largest angle between two viewing rays at the point must be at
            least this, or the depth along the rays is not determined.

    Returns:
        ``(point (3,), errors (N,))``: the world point and its reprojection error in pixels in
        each view.

    Raises:
        ValueError: on bad shapes, fewer than two views, a pixel without a ray, insufficient
            baseline or parallax, or a point that ends up behind a camera.
    """
    pixels = as_array(pixels, (2,), "pixels")
    T = as_array(T_world_cams, (4, 4), "T_world_cams")
    if pixels.ndim != 2 or T.shape != (len(pixels), 4, 4):
        raise ValueError(
            f"triangulate: expected pixels (N, 2) and T_world_cams (N, 4, 4), got "
            f"{pixels.shape} and {T.shape}"
        )
    n = len(pixels)
    if n < 2:
        raise ValueError(f"triangulate: needs at least 2 views, got {n}")
    cams = [cameras] * n if isinstance(cameras, Camera) else list(cameras)
    if len(cams) != n:
        raise ValueError(f"triangulate: {n} views but {len(cams)} cameras")
    rays = np.stack([cam.unproject(px) for cam, px in zip(cams, pixels, strict=True)])
    if not np.all(np.isfinite(rays)):
        raise ValueError("triangulate: a pixel has no viewing ray (outside the camera model)")
    centers = T[:, :3, 3]
    origin = centers.mean(axis=0)
    baseline = np.linalg.norm(centers - origin, axis=-1).max()
    if baseline < 1e-12 * max(1.0, np.abs(origin).max()):
        raise ValueError("triangulate: insufficient baseline (all camera centres coincide)")
    # DLT in a frame centred on the cameras and scaled by the baseline, for conditioning.
    T_cam_world = invert_pose(T)
    P = T_cam_world[:, :3, :].copy()
    P[:, :, 3] += P[:, :, :3] @ origin
    P[:, :, :3] *= baseline
    A = np.concatenate(
        [
            rays[:, 0:1] * P[:, 2] - P[:, 0],
            rays[:, 1:2] * P[:, 2] - P[:, 1],
        ]
    )
    X = np.linalg.svd(A)[2][-1]
    if abs(X[3]) < 1e-12 * np.linalg.norm(X[:3]):
        raise ValueError("triangulate: the rays are parallel (point at infinity)")
    point = origin + baseline * X[:3] / X[3]
    depths = transform_points(T_cam_world, point)[:, 2]
    if np.any(depths <= 0):
        raise ValueError("triangulate: the rays do not meet in front of every camera")
    dirs = point - centers
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    parallax = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1.0, 1.0))).max()
    if parallax < min_parallax_deg:
        raise ValueError(
            f"triangulate: insufficient baseline: parallax {parallax:.3g} deg "
            f"< {min_parallax_deg} deg"
        )
    point = _refine(point, pixels, cams, T_cam_world, baseline)
    errors = np.linalg.norm(_reprojection(point, pixels, cams, T_cam_world), axis=-1)
    return point, errors


def _refine(
    point: np.ndarray,
    pixels: np.ndarray,
    cams: Sequence[Camera],
    T_cam_world: np.ndarray,
    scale: float,
) -> np.ndarray:
    """Gauss-Newton on the summed squared reprojection error; steps that do not lower it are
    rejected. Central-difference Jacobian with a step relative to ``scale``."""
    h = 1e-6 * scale
    steps = np.concatenate([np.eye(3), -np.eye(3)]) * h
    res = _reprojection(point, pixels, cams, T_cam_world).reshape(-1)
    cost = res @ res
    for _ in range(_GN_ITERS):
        around = _reprojection(point + steps, pixels, cams, T_cam_world).reshape(6, -1)
        J = ((around[:3] - around[3:]) / (2 * h)).T
        if not np.all(np.isfinite(J)):
            break
        delta = np.linalg.lstsq(J, -res, rcond=None)[0]
        cand = point + delta
        cand_res = _reprojection(cand, pixels, cams, T_cam_world).reshape(-1)
        cand_cost = cand_res @ cand_res
        if not np.isfinite(cand_cost) or cand_cost >= cost:
            break
        point, res, cost = cand, cand_res, cand_cost
        if np.linalg.norm(delta) < 1e-12 * scale:
            break
    return point
