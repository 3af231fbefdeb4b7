"""Rigid poses and the Ego4D world frames.

Conventions (this module owns them; every other module follows them):

* A pose is a 4x4 float64 camera-to-world matrix ``T_world_cam``: a point ``x_cam`` in camera
  coordinates (x right, y down, z forward) is ``x_world = T_world_cam @ [x_cam, 1]``. The
  camera centre is ``T_world_cam[:3, 3]``.
* COLMAP stores the opposite direction, ``cam_from_world``. It is converted only by
  :func:`pose_from_colmap` and :func:`pose_to_colmap`; no other code touches COLMAP poses.
* Ego4D has two world frames for a scan: the scan frame (of the Matterport mesh, of the
  registered camera poses and of predictions) and the annotation frame (of the 3D boxes).
  ``annotation_to_scan([x, y, z]) = [y, -x, z]``, a rotation of -90 degrees about z
  (:data:`R_SCAN_FROM_ANNOTATION`).
* Similarity transforms (a reconstruction registered to the scan frame) are
  :class:`egoloc.geometry.sim3.Sim3`.
* A reconstruction that is not registered has no known vertical: :func:`estimate_up` estimates
  the world's up direction from cameras held roughly upright.

All functions take numpy arrays with any leading batch dimensions ``...`` and return float64.
Wrong shapes are programming errors and raise ``ValueError``.
"""

from __future__ import annotations

import numpy as np
import pycolmap
from numpy.typing import ArrayLike

from egoloc.utils.checks import as_array, check_rotation

# -90 degrees about z: [x, y, z] (annotation frame) -> [y, -x, z] (scan frame).
R_SCAN_FROM_ANNOTATION = np.array(
    [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=np.float64
)
R_SCAN_FROM_ANNOTATION.setflags(write=False)


def make_pose(R: ArrayLike, t: ArrayLike) -> np.ndarray:
    """Build ``T_world_cam`` from a rotation and a translation (the camera centre).

    Args:
        R: rotation camera-to-world, shape ``(..., 3, 3)``.
        t: camera centre in world coordinates, shape ``(..., 3)``; leading dims broadcast
            with those of ``R``.

    Returns:
        Poses, shape ``(..., 4, 4)``.
    """
    R = as_array(R, (3, 3), "R")
    t = as_array(t, (3,), "t")
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T: ArrayLike) -> np.ndarray:
    """Invert rigid transforms, e.g. ``T_world_cam -> T_cam_world``.

    Args:
        T: rigid transforms, shape ``(..., 4, 4)``.

    Returns:
        Their inverses, shape ``(..., 4, 4)``.
    """
    T = as_array(T, (4, 4), "T")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform_points(T: ArrayLike, points: ArrayLike) -> np.ndarray:
    """Apply transforms to points: ``T @ [p, 1]``.

    Args:
        T: transforms, shape ``(4, 4)`` or ``(..., 4, 4)`` broadcasting with ``points``.
        points: shape ``(..., 3)``.

    Returns:
        Transformed points, shape ``(..., 3)`` (the broadcast batch shape).
    """
    T = as_array(T, (4, 4), "T")
    points = as_array(points, (3,), "points")
    return np.einsum("...ij,...j->...i", T[..., :3, :3], points) + T[..., :3, 3]


def camera_center(T_world_cam: ArrayLike) -> np.ndarray:
    """The camera centres of poses.

    Args:
        T_world_cam: shape ``(..., 4, 4)``.

    Returns:
        Centres in world coordinates, shape ``(..., 3)``.
    """
    return as_array(T_world_cam, (4, 4), "T_world_cam")[..., :3, 3].copy()


def pose_from_colmap(image_or_rigid: pycolmap.Image | pycolmap.Rigid3d) -> np.ndarray:
    """Convert a COLMAP pose (``cam_from_world``) to ``T_world_cam``.

    Args:
        image_or_rigid: a registered ``pycolmap.Image`` or its ``cam_from_world`` Rigid3d.

    Returns:
        ``T_world_cam``, shape ``(4, 4)``.

    Raises:
        ValueError: when the image has no pose.
    """
    if isinstance(image_or_rigid, pycolmap.Image):
        if not image_or_rigid.has_pose:
            raise ValueError(f"pycolmap image {image_or_rigid.name!r} has no pose")
        cam_from_world = image_or_rigid.cam_from_world
        # A method in pycolmap >= 3.12 (rigs), a property before.
        rigid = cam_from_world() if callable(cam_from_world) else cam_from_world
    elif isinstance(image_or_rigid, pycolmap.Rigid3d):
        rigid = image_or_rigid
    else:
        raise ValueError(
            f"expected a pycolmap.Image or pycolmap.Rigid3d, got {type(image_or_rigid).__name__}"
        )
    m = np.asarray(rigid.matrix(), dtype=np.float64)
    return invert_pose(make_pose(m[:, :3], m[:, 3]))


def pose_to_colmap(T_world_cam: ArrayLike) -> pycolmap.Rigid3d:
    """Convert ``T_world_cam`` to COLMAP's ``cam_from_world``.

    Args:
        T_world_cam: one pose, shape ``(4, 4)``.

    Returns:
        The ``pycolmap.Rigid3d`` mapping world points to camera coordinates.
    """
    T = as_array(T_world_cam, (4, 4), "T_world_cam")
    if T.ndim != 2:
        raise ValueError(f"T_world_cam: expected one pose (4, 4), got {T.shape}")
    check_rotation(T[:3, :3], "T_world_cam[:3, :3]")
    cam_from_world = invert_pose(T)
    return pycolmap.Rigid3d(
        pycolmap.Rotation3d(cam_from_world[:3, :3]), cam_from_world[:3, 3].copy()
    )


def rotation_angle_deg(R_a: ArrayLike, R_b: ArrayLike) -> np.ndarray:
    """Geodesic angle between rotations (the angle of ``R_a^T R_b``), accurate near 0 and 180.

    Args:
        R_a: shape ``(..., 3, 3)``.
        R_b: shape ``(..., 3, 3)``, broadcasting with ``R_a``.

    Returns:
        Angles in degrees in ``[0, 180]``, shape ``(...)``.
    """
    R_a = as_array(R_a, (3, 3), "R_a")
    R_b = as_array(R_b, (3, 3), "R_b")
    D = np.swapaxes(R_a, -1, -2) @ R_b
    cos = (np.trace(D, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack(
        [D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]],
        axis=-1,
    )
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def rotation_about_axis(axis: ArrayLike, angle_deg: ArrayLike) -> np.ndarray:
    """Rotation by ``angle_deg`` about ``axis`` (right-hand rule; Rodrigues' formula).

    Args:
        axis: rotation axes, shape ``(..., 3)``, any non-zero length.
        angle_deg: angles in degrees, shape ``(...)``, broadcasting with ``axis[..., 0]``.

    Returns:
        Rotation matrices, shape ``(..., 3, 3)``.
    """
    axis = as_array(axis, (3,), "axis")
    norm = np.linalg.norm(axis, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("axis: expected non-zero rotation axes")
    k = axis / norm
    angle = np.radians(np.asarray(angle_deg, dtype=np.float64))
    batch = np.broadcast_shapes(k.shape[:-1], angle.shape)
    k = np.broadcast_to(k, batch + (3,))
    c = np.cos(angle)[..., None, None]
    s = np.sin(angle)[..., None, None]
    zero = np.zeros(batch)
    K = np.stack(
        [
            np.stack([zero, -k[..., 2], k[..., 1]], axis=-1),
            np.stack([k[..., 2], zero, -k[..., 0]], axis=-1),
            np.stack([-k[..., 1], k[..., 0], zero], axis=-1),
        ],
        axis=-2,
    )
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> np.ndarray:
    """A camera at ``eye`` looking at ``target``, its image "up" (-y) towards ``up``.

    Args:
        eye: camera centres, shape ``(..., 3)``.
        target: looked-at points, shape ``(..., 3)``.
        up: the world's up direction, shape ``(..., 3)`` (default +z).

    Returns:
        ``T_world_cam``, shape ``(..., 4, 4)``: camera z points at the target, camera x is
        horizontal (perpendicular to ``up``), camera y points down-ish.

    Raises:
        ValueError: when ``eye == target`` or the viewing direction is parallel to ``up``.
    """
    eye = as_array(eye, (3,), "eye")
    target = as_array(target, (3,), "target")
    up = as_array(up, (3,), "up")
    forward = target - eye
    fn = np.linalg.norm(forward, axis=-1, keepdims=True)
    if np.any(fn < 1e-12):
        raise ValueError("look_at: eye and target coincide")
    z = forward / fn
    x = np.cross(z, up)
    xn = np.linalg.norm(x, axis=-1, keepdims=True)
    if np.any(xn < 1e-9 * np.linalg.norm(up, axis=-1, keepdims=True)) or np.any(xn == 0):
        raise ValueError("look_at: viewing direction is parallel to up")
    x = x / xn
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=-1), eye)


def annotation_to_scan(points: ArrayLike) -> np.ndarray:
    """Ego4D annotation frame to scan frame: ``[x, y, z] -> [y, -x, z]``.

    Args:
        points: shape ``(..., 3)``.

    Returns:
        Shape ``(..., 3)``.
    """
    return as_array(points, (3,), "points") @ R_SCAN_FROM_ANNOTATION.T


def scan_to_annotation(points: ArrayLike) -> np.ndarray:
    """Scan frame to Ego4D annotation frame: ``[x, y, z] -> [-y, x, z]``.

    Args:
        points: shape ``(..., 3)``.

    Returns:
        Shape ``(..., 3)``.
    """
    return as_array(points, (3,), "points") @ R_SCAN_FROM_ANNOTATION


def estimate_up(T_world_cam: ArrayLike) -> np.ndarray:
    """The world's up direction seen by cameras held roughly upright (little roll).

    Such cameras have horizontal x axes whatever their heading and pitch, and a walk keeps
    them near one eye height, so up is the direction most perpendicular to the cameras' x axes
    and to the spread of their centres: the eigenvector of the smallest eigenvalue of
    ``mean(x x^T) + cov(centres) / trace + 0.001 (I - u0 u0^T)``, where ``u0``, the normalised
    mean of the cameras' ``-y`` axes, breaks ties (all cameras facing one way) and gives the
    sign.

    Args:
        T_world_cam: camera-to-world poses, shape ``(F, 4, 4)`` (NaN rows are ignored).

    Returns:
        ``(3,)`` unit vector; world ``+z`` when no pose is finite.
    """
    T = as_array(T_world_cam, (4, 4), "T_world_cam").reshape(-1, 4, 4)
    T = T[np.all(np.isfinite(T), axis=(1, 2))]
    if not len(T):
        return np.array([0.0, 0.0, 1.0])
    x = T[:, :3, 0]
    u0 = -T[:, :3, 1].mean(axis=0)
    u0 = u0 / max(float(np.linalg.norm(u0)), 1e-12)
    centres = T[:, :3, 3] - T[:, :3, 3].mean(axis=0)
    spread = centres.T @ centres
    m = x.T @ x / len(T) + 0.001 * (np.eye(3) - np.outer(u0, u0))
    if np.trace(spread) > 0:
        m += spread / np.trace(spread)
    up = np.linalg.eigh(m)[1][:, 0]
    return up if up @ u0 >= 0 else -up
