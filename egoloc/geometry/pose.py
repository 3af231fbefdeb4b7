"""Rigid poses, similarity transforms and the Ego4D world frames.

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
* A :class:`Sim3` maps points ``x -> s R x + t``; it is how a reconstruction (arbitrary scale)
  is registered to the scan frame (metres).

All functions take numpy arrays with any leading batch dimensions ``...`` and return float64.
Wrong shapes are programming errors and raise ``ValueError``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import pycolmap
from numpy.typing import ArrayLike

from egoloc.errors import InputError

# -90 degrees about z: [x, y, z] (annotation frame) -> [y, -x, z] (scan frame).
R_SCAN_FROM_ANNOTATION = np.array(
    [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=np.float64
)
R_SCAN_FROM_ANNOTATION.setflags(write=False)

_ROTATION_TOL = 1e-6
_RANSAC_CHUNK = 256  # samples scored at once (memory ~ chunk * N * 3 floats)


def as_array(x: ArrayLike, trailing: tuple[int, ...], name: str) -> np.ndarray:
    """Convert ``x`` to float64 and check that its last dimensions are ``trailing``.

    Shared shape check of the geometry modules.

    Args:
        x: array-like, shape ``(..., *trailing)``.
        trailing: the required trailing shape, e.g. ``(3,)`` for points, ``(4, 4)`` for poses.
        name: the argument's name, for the error message.

    Returns:
        ``x`` as a float64 array (no copy when it already is one).

    Raises:
        ValueError: when the trailing shape differs.
    """
    arr = np.asarray(x, dtype=np.float64)
    k = len(trailing)
    if arr.ndim < k or arr.shape[arr.ndim - k :] != trailing:
        want = ", ".join(["..."] + [str(d) for d in trailing])
        raise ValueError(f"{name}: expected shape ({want}), got {arr.shape}")
    return arr


def require_fields(
    data: object, fields: tuple[str, ...], source: str, what: str
) -> Mapping[str, Any]:
    """``data`` as a mapping that holds every one of ``fields``.

    Shared check of the geometry types' ``from_dict``.

    Args:
        data: the parsed JSON value.
        fields: the keys it must have.
        source: the file it came from, for error messages.
        what: the type's name in messages (``"camera"`` gives "a camera object {...}").

    Raises:
        InputError: when ``data`` is not a mapping or lacks a field.
    """
    form = "{" + ", ".join(fields) + "}"
    if not isinstance(data, Mapping):
        raise InputError(source, None, f"a {what} object {form}", data)
    for key in fields:
        if key not in data:
            raise InputError(source, key, f"a field of a {what} {form}")
    return data


def _check_rotation(R: np.ndarray, name: str) -> None:
    """Raise ``ValueError`` unless every ``R: (..., 3, 3)`` is a proper rotation."""
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(initial=0.0)
    if not np.isfinite(err) or err > _ROTATION_TOL or np.any(np.linalg.det(R) <= 0):
        raise ValueError(f"{name}: expected rotation matrices (orthonormal, det +1)")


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
    _check_rotation(T[:3, :3], "T_world_cam[:3, :3]")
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


@dataclasses.dataclass(frozen=True, eq=False)
class Sim3:
    """A similarity transform ``x -> scale * R @ x + t``.

    Attributes:
        scale: positive scale factor.
        R: rotation, shape ``(3, 3)``.
        t: translation, shape ``(3,)``.
    """

    scale: float
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        scale = float(self.scale)
        if not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"Sim3.scale: expected a positive finite number, got {scale}")
        R = np.array(as_array(self.R, (3, 3), "Sim3.R"), copy=True)
        t = np.array(as_array(self.t, (3,), "Sim3.t"), copy=True)
        if R.shape != (3, 3) or t.shape != (3,):
            raise ValueError("Sim3: expected R (3, 3) and t (3,)")
        _check_rotation(R, "Sim3.R")
        if not np.all(np.isfinite(t)):
            raise ValueError("Sim3.t: expected finite values")
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sim3):
            return NotImplemented
        return (
            self.scale == other.scale
            and np.array_equal(self.R, other.R)
            and np.array_equal(self.t, other.t)
        )

    def __hash__(self) -> int:
        return hash((self.scale, self.R.tobytes(), self.t.tobytes()))

    @classmethod
    def identity(cls) -> Sim3:
        """The identity transform."""
        return cls(1.0, np.eye(3), np.zeros(3))

    @property
    def matrix(self) -> np.ndarray:
        """The homogeneous matrix ``[[s R, t], [0, 1]]``, shape ``(4, 4)``."""
        return make_pose(self.scale * self.R, self.t)

    def apply(self, points: ArrayLike) -> np.ndarray:
        """Transform points.

        Args:
            points: shape ``(..., 3)``.

        Returns:
            ``s R p + t``, shape ``(..., 3)``.
        """
        points = as_array(points, (3,), "points")
        return self.scale * points @ self.R.T + self.t

    def apply_pose(self, T_world_cam: ArrayLike) -> np.ndarray:
        """The pose of a camera after its world is transformed by this Sim3.

        The camera keeps its orientation relative to the world (rotation ``R @ R_c``) and its
        centre moves to ``s R c + t``; the result is rigid, so camera-frame distances (e.g.
        depths) measured in the old world's units must be multiplied by ``scale``.

        Args:
            T_world_cam: poses in the old world, shape ``(..., 4, 4)``.

        Returns:
            Poses in the new world, shape ``(..., 4, 4)``.
        """
        T = as_array(T_world_cam, (4, 4), "T_world_cam")
        return make_pose(self.R @ T[..., :3, :3], self.apply(T[..., :3, 3]))

    def inverse(self) -> Sim3:
        """The inverse transform ``y -> (1/s) R^T (y - t)``."""
        inv_s = 1.0 / self.scale
        return Sim3(inv_s, self.R.T, -inv_s * (self.R.T @ self.t))

    def compose(self, other: Sim3) -> Sim3:
        """``self`` after ``other``: ``x -> self.apply(other.apply(x))``."""
        return Sim3(
            self.scale * other.scale,
            self.R @ other.R,
            self.scale * (self.R @ other.t) + self.t,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form: ``{"scale": s, "R": [[...] x3], "t": [x, y, z]}``."""
        return {"scale": self.scale, "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "sim3") -> Sim3:
        """Read the form written by :meth:`to_dict`.

        Args:
            data: the mapping.
            source: the file it came from, for error messages.

        Raises:
            InputError: when a field is missing or malformed.
        """
        data = require_fields(data, ("scale", "R", "t"), source, "Sim3")
        try:
            return cls(data["scale"], np.asarray(data["R"], float), np.asarray(data["t"], float))
        except (ValueError, TypeError) as e:
            raise InputError(
                source, None, "scale > 0, R a 3x3 rotation, t 3 numbers", str(e)
            ) from None


def _umeyama(
    src: np.ndarray, dst: np.ndarray, w: np.ndarray, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least-squares similarity ``dst ~ s R src + t`` for a batch of point sets.

    Args:
        src: shape ``(B, N, 3)``.
        dst: shape ``(B, N, 3)``.
        w: non-negative weights with positive sums, shape ``(B, N)``.
        with_scale: estimate the scale (else ``s = 1``).

    Returns:
        ``scale (B,)``, ``R (B, 3, 3)``, ``t (B, 3)`` and ``ok (B,)``: False where the set
        is degenerate (coincident or collinear points) and the estimate meaningless.
    """
    wn = w / w.sum(axis=-1, keepdims=True)
    mu_s = np.einsum("bn,bni->bi", wn, src)
    mu_d = np.einsum("bn,bni->bi", wn, dst)
    cs = src - mu_s[:, None]
    cd = dst - mu_d[:, None]
    cov = np.einsum("bn,bni,bnj->bij", wn, cd, cs)
    U, D, Vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    sign[sign == 0] = 1.0
    S = np.ones((len(src), 3))
    S[:, 2] = sign
    R = np.einsum("bij,bj,bjk->bik", U, S, Vt)
    var_s = np.einsum("bn,bni,bni->b", wn, cs, cs)
    spread_s = np.linalg.svd(np.sqrt(wn)[..., None] * cs, compute_uv=False)
    spread_d = np.linalg.svd(np.sqrt(wn)[..., None] * cd, compute_uv=False)
    ok = (spread_s[:, 1] > 1e-9 * np.maximum(spread_s[:, 0], 1e-300)) & (
        spread_d[:, 1] > 1e-9 * np.maximum(spread_d[:, 0], 1e-300)
    )
    ok &= (var_s > 0) & (D[:, 1] > 1e-12 * np.maximum(D[:, 0], 1e-300))
    if with_scale:
        scale = np.where(var_s > 0, (D * S).sum(axis=-1) / np.where(var_s > 0, var_s, 1.0), 0.0)
        ok &= scale > 0
    else:
        scale = np.ones(len(src))
    t = mu_d - scale[:, None] * np.einsum("bij,bj->bi", R, mu_s)
    return scale, R, t, ok


def _check_correspondences(src: ArrayLike, dst: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    src = as_array(src, (3,), "src")
    dst = as_array(dst, (3,), "dst")
    if src.ndim != 2 or src.shape != dst.shape:
        raise ValueError(f"src, dst: expected equal shapes (N, 3), got {src.shape}, {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"src, dst: a Sim3 needs at least 3 correspondences, got {len(src)}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("src, dst: expected finite coordinates")
    return src, dst


def estimate_sim3(
    src: ArrayLike, dst: ArrayLike, weights: ArrayLike | None = None, with_scale: bool = True
) -> Sim3:
    """Least-squares similarity with ``dst ~ s R src + t`` (Umeyama's method).

    Args:
        src: points, shape ``(N, 3)``, N >= 3.
        dst: corresponding points, shape ``(N, 3)``.
        weights: non-negative weights, shape ``(N,)``; ``None`` for equal weights.
        with_scale: estimate the scale; ``False`` gives a rigid transform (``scale = 1``).

    Returns:
        The :class:`Sim3` minimising ``sum_i w_i |dst_i - (s R src_i + t)|^2``.

    Raises:
        ValueError: on bad shapes, fewer than 3 points, or a degenerate configuration
            (coincident or collinear points, where the rotation is not determined).
    """
    src, dst = _check_correspondences(src, dst)
    if weights is None:
        w = np.ones(len(src))
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(src),):
            raise ValueError(f"weights: expected shape ({len(src)},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError("weights: expected finite, non-negative weights with a positive sum")
    scale, R, t, ok = _umeyama(src[None], dst[None], w[None], with_scale)
    if not ok[0]:
        raise ValueError(
            "estimate_sim3: degenerate correspondences (points coincident or collinear); "
            "the rotation is not determined"
        )
    return Sim3(float(scale[0]), R[0], t[0])


def _distinct_triples(n: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` uniformly random triples of distinct indices in ``[0, n)``, shape
    ``(count, 3)``, drawn without materialising a permutation of ``n``."""
    i = rng.integers(0, n, count)
    j = rng.integers(0, n - 1, count)
    j += j >= i
    k = rng.integers(0, n - 2, count)
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    k += k >= lo
    k += k >= hi
    return np.stack([i, j, k], axis=1)


def estimate_sim3_ransac(
    src: ArrayLike,
    dst: ArrayLike,
    threshold: float,
    iterations: int = 1000,
    min_inliers: int = 3,
    seed: int = 0,
    with_scale: bool = True,
) -> tuple[Sim3, np.ndarray, np.ndarray]:
    """Robust similarity ``dst ~ s R src + t`` from correspondences with outliers.

    Minimal 3-point samples are scored by their inlier count (residual < ``threshold``, in
    ``dst`` units; ties broken by the smaller inlier residual sum); the best model is refitted
    by least squares on its inliers until the inlier set stops changing.

    Args:
        src: points, shape ``(N, 3)``, N >= 3.
        dst: corresponding points, shape ``(N, 3)``.
        threshold: inlier distance in ``dst`` units, > 0.
        iterations: number of random minimal samples.
        min_inliers: fewest inliers accepted (>= 3).
        seed: random seed (the result is deterministic).
        with_scale: estimate the scale (else rigid).

    Returns:
        ``(sim3, inlier_mask (N,) bool, residuals (N,))``, residuals
        ``|dst - sim3.apply(src)|`` of every correspondence under the final model.

    Raises:
        ValueError: on bad arguments, or when no non-degenerate model has ``min_inliers``
            inliers.
    """
    src, dst = _check_correspondences(src, dst)
    if not threshold > 0:
        raise ValueError(f"threshold: expected > 0, got {threshold}")
    if min_inliers < 3:
        raise ValueError(f"min_inliers: expected >= 3, got {min_inliers}")
    if iterations < 1:
        raise ValueError(f"iterations: expected >= 1, got {iterations}")
    samples = _distinct_triples(len(src), iterations, np.random.default_rng(seed))
    scale, R, t, ok = _umeyama(src[samples], dst[samples], np.ones((iterations, 3)), with_scale)
    if not np.any(ok):
        raise ValueError("estimate_sim3_ransac: every sample was degenerate (collinear points)")
    scale, R, t = scale[ok], R[ok], t[ok]
    count = np.empty(len(scale), dtype=np.int64)
    cost = np.empty(len(scale))
    for lo in range(0, len(scale), _RANSAC_CHUNK):
        sl = slice(lo, lo + _RANSAC_CHUNK)
        pred = scale[sl, None, None] * np.einsum("bij,nj->bni", R[sl], src) + t[sl, None]
        res = np.linalg.norm(pred - dst[None], axis=-1)
        inl = res < threshold
        count[sl] = inl.sum(axis=1)
        cost[sl] = np.where(inl, res, 0.0).sum(axis=1)
    best = np.lexsort((cost, -count))[0]
    if count[best] < min_inliers:
        raise ValueError(
            f"estimate_sim3_ransac: best model has {count[best]} inliers "
            f"(< min_inliers={min_inliers}) at threshold {threshold}"
        )
    model = Sim3(float(scale[best]), R[best], t[best])
    mask = np.linalg.norm(model.apply(src) - dst, axis=-1) < threshold
    for _ in range(10):
        try:
            refit = estimate_sim3(src[mask], dst[mask], with_scale=with_scale)
        except ValueError:
            break
        residuals = np.linalg.norm(refit.apply(src) - dst, axis=-1)
        new_mask = residuals < threshold
        if new_mask.sum() < min_inliers:
            break
        model = refit
        if np.array_equal(new_mask, mask):
            break
        mask = new_mask
    residuals = np.linalg.norm(model.apply(src) - dst, axis=-1)
    return model, residuals < threshold, residuals
