"""From detections to 3D: back-projection, query-frame vectors and triangulation.

A response frame with pose ``T_world_cam``, a detection box and the object's z-depth gives a
world point ``T_world_cam @ (unproject(box_center) * depth)`` (the camera model's real
distortion is inverted, so fisheye frames are handled). The answer to a visual query is that
point expressed in the query frame's camera coordinates, ``inverse(T_world_query) @ point``
(EgoLoc's Eq. 1); see :func:`to_camera_frame`. Pose, pixel and depth conventions are those of
:mod:`egoloc.geometry.pose` and :mod:`egoloc.geometry.camera`.
"""

from __future__ import annotations

from dataclasses import dataclass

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


def box_extent(xyxy: ArrayLike, depth: ArrayLike, focal: ArrayLike) -> np.ndarray:
    """What boxes span in world units at their depths: the sides times depth over focal length
    (the inverse of projecting an extent at that depth).

    Args:
        xyxy: boxes ``x1, y1, x2, y2`` in pixels, shape ``(..., 4)``.
        depth: their camera z-depths, shape ``(...)``.
        focal: focal lengths ``(fx, fy)`` in pixels, shape ``(2,)``.

    Returns:
        ``(width, height)`` in the depth's units, shape ``(..., 2)``.
    """
    xyxy = as_array(xyxy, (4,), "xyxy")
    depth = np.asarray(depth, dtype=np.float64)
    return (xyxy[..., 2:] - xyxy[..., :2]) * depth[..., None] / np.asarray(focal, dtype=np.float64)


def _reprojection(
    points: np.ndarray, pixels: np.ndarray, camera: Camera, T_cam_world: np.ndarray
) -> np.ndarray:
    """Pixel residuals ``project(point in view i) - pixels_i`` of candidate points.

    Args:
        points: ``S`` candidates for each of ``K`` points, shape ``(K, S, 3)``.
        pixels: each point's pixel in its ``N`` views, shape ``(K, N, 2)``.
        camera: the views' camera.
        T_cam_world: world-to-camera transforms of the views, shape ``(K, N, 4, 4)``.

    Returns:
        Shape ``(K, S, N, 2)``.
    """
    p_cam = np.einsum("knij,ksj->ksni", T_cam_world[..., :3, :3], points)
    p_cam += T_cam_world[:, None, :, :3, 3]
    return camera.project(p_cam) - pixels[:, None]


@dataclass(frozen=True)
class Triangulation:
    """Points triangulated by :func:`triangulate_many`.

    Attributes:
        points: world points, shape ``(K, 3)`` (meaningless where ``failure`` is set).
        errors: reprojection error of each point in each view, pixels, shape ``(K, N)``.
        failure: 0 where the point was triangulated, else why not (a key of ``FAILURES``),
            shape ``(K,)``.
        parallax_deg: the largest angle between two of its viewing rays, shape ``(K,)``.
    """

    points: np.ndarray
    errors: np.ndarray
    failure: np.ndarray
    parallax_deg: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """Shape ``(K,)``: the points triangulated."""
        return self.failure == 0


FAILURES = {
    1: "a pixel has no viewing ray (outside the camera model)",
    2: "insufficient baseline (all camera centres coincide)",
    3: "the rays are parallel (point at infinity)",
    4: "the rays do not meet in front of every camera",
    5: "insufficient baseline: parallax below the minimum",
}
"""Why :func:`triangulate_many` could not triangulate a point, by failure code."""


def triangulate_many(
    pixels: ArrayLike, camera: Camera, T_world_cams: ArrayLike, min_parallax_deg: float = 1.0
) -> Triangulation:
    """Triangulate ``K`` points, each seen in ``N >= 2`` views of one camera, all at once.

    Per point: linear triangulation (DLT) on the undistorted rays in a frame centred on its
    cameras and scaled by their spread (for conditioning), then Gauss-Newton on the pixel
    reprojection error through the full camera model (a step that does not lower it ends the
    point's refinement).

    Args:
        pixels: each point's pixel in each of its views, shape ``(K, N, 2)``.
        camera: the views' camera.
        T_world_cams: camera-to-world poses of those views, shape ``(K, N, 4, 4)``.
        min_parallax_deg: the largest angle between two viewing rays at a point must be at
            least this, or its depth along the rays is not determined.

    Returns:
        The points, their errors and why any could not be triangulated.

    Raises:
        ValueError: on bad shapes or fewer than two views.
    """
    pixels = as_array(pixels, (2,), "pixels")
    T = as_array(T_world_cams, (4, 4), "T_world_cams")
    if pixels.ndim != 3 or T.shape != pixels.shape[:2] + (4, 4):
        raise ValueError(
            f"triangulate: expected pixels (K, N, 2) and T_world_cams (K, N, 4, 4), got "
            f"{pixels.shape} and {T.shape}"
        )
    k, n = pixels.shape[:2]
    if n < 2:
        raise ValueError(f"triangulate: needs at least 2 views, got {n}")
    failure = np.zeros(k, dtype=np.int64)

    def fail(code: int, where: np.ndarray) -> None:
        failure[(failure == 0) & where] = code

    rays = camera.unproject(pixels)
    fail(1, ~np.all(np.isfinite(rays), axis=(1, 2)))
    rays = np.where(np.isfinite(rays), rays, 0.0)
    centers = T[..., :3, 3]
    origin = centers.mean(axis=1)
    baseline = np.linalg.norm(centers - origin[:, None], axis=-1).max(axis=1)
    fail(2, baseline < 1e-12 * np.maximum(1.0, np.abs(origin).max(axis=-1)))
    scale = np.where(failure == 0, baseline, 1.0)
    T_cam_world = invert_pose(T)
    P = T_cam_world[..., :3, :].copy()
    P[..., 3] += np.einsum("knij,kj->kni", P[..., :3], origin)
    P[..., :3] *= scale[:, None, None, None]
    A = np.concatenate(
        [
            rays[..., 0:1] * P[..., 2, :] - P[..., 0, :],
            rays[..., 1:2] * P[..., 2, :] - P[..., 1, :],
        ],
        axis=1,
    )
    X = np.linalg.svd(A)[2][:, -1]
    fail(3, np.abs(X[:, 3]) < 1e-12 * np.linalg.norm(X[:, :3], axis=-1))
    w = np.where(failure == 0, X[:, 3], 1.0)
    point = origin + scale[:, None] * X[:, :3] / w[:, None]
    depths = np.einsum("knj,kj->kn", T_cam_world[..., 2, :3], point) + T_cam_world[..., 2, 3]
    fail(4, np.any(depths <= 0, axis=1))
    dirs = point[:, None] - centers
    dirs /= np.maximum(np.linalg.norm(dirs, axis=-1, keepdims=True), 1e-300)
    cosines = np.clip(np.einsum("kai,kbi->kab", dirs, dirs), -1.0, 1.0)
    parallax = np.degrees(np.arccos(cosines)).max(axis=(1, 2))
    fail(5, parallax < min_parallax_deg)
    ok = failure == 0
    if ok.any():
        point[ok] = _refine(point[ok], pixels[ok], camera, T_cam_world[ok], scale[ok])
    errors = np.linalg.norm(_reprojection(point[:, None], pixels, camera, T_cam_world), axis=-1)
    return Triangulation(point, errors[:, 0], failure, parallax)


def triangulate(
    pixels: ArrayLike,
    camera: Camera,
    T_world_cams: ArrayLike,
    min_parallax_deg: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate one point from N views (:func:`triangulate_many` of one point).

    Args:
        pixels: the point's pixel in each view, shape ``(N, 2)``, N >= 2.
        camera: the views' camera.
        T_world_cams: camera-to-world poses, shape ``(N, 4, 4)``.
        min_parallax_deg: see :func:`triangulate_many`.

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
    result = triangulate_many(pixels[None], camera, T[None], min_parallax_deg)
    code = int(result.failure[0])
    if code == 5:
        raise ValueError(
            f"triangulate: insufficient baseline: parallax {result.parallax_deg[0]:.3g} deg "
            f"< {min_parallax_deg} deg"
        )
    if code:
        raise ValueError(f"triangulate: {FAILURES[code]}")
    return result.points[0], result.errors[0]


def _refine(
    point: np.ndarray,
    pixels: np.ndarray,
    camera: Camera,
    T_cam_world: np.ndarray,
    scale: np.ndarray,
) -> np.ndarray:
    """Gauss-Newton on each point's summed squared reprojection error (shapes as in
    :func:`triangulate_many`, ``point`` ``(K, 3)``, ``scale`` ``(K,)``); a step that does not
    lower it ends that point's refinement. Central-difference Jacobian with a step relative to
    ``scale``."""
    k = len(point)
    h = 1e-6 * scale
    steps = np.concatenate([np.eye(3), -np.eye(3)])[None] * h[:, None, None]
    res = _reprojection(point[:, None], pixels, camera, T_cam_world).reshape(k, -1)
    cost = np.einsum("ki,ki->k", res, res)
    active = np.ones(k, dtype=bool)
    for _ in range(_GN_ITERS):
        around = _reprojection(point[:, None] + steps, pixels, camera, T_cam_world)
        around = around.reshape(k, 6, -1)
        J = np.swapaxes((around[:, :3] - around[:, 3:]) / (2 * h[:, None, None]), 1, 2)
        active &= np.all(np.isfinite(J), axis=(1, 2))
        if not active.any():
            break
        J = np.where(active[:, None, None], J, 0.0)
        delta = -np.einsum("kij,kj->ki", np.linalg.pinv(J), res)
        cand = point + delta
        cand_res = _reprojection(cand[:, None], pixels, camera, T_cam_world).reshape(k, -1)
        cand_cost = np.einsum("ki,ki->k", cand_res, cand_res)
        better = active & np.isfinite(cand_cost) & (cand_cost < cost)
        point = np.where(better[:, None], cand, point)
        res = np.where(better[:, None], cand_res, res)
        cost = np.where(better, cand_cost, cost)
        active = better & (np.linalg.norm(delta, axis=-1) >= 1e-12 * scale)
    return point
