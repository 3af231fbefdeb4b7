"""Similarity transforms and their estimation from point correspondences.

A :class:`Sim3` maps points ``x -> s R x + t`` (``s > 0``, ``R`` a rotation); it is how a
reconstruction (arbitrary scale) is registered to the scan frame (metres), and how a pose
``T_world_cam`` (:mod:`egoloc.geometry.pose`) moves with its world (:meth:`Sim3.apply_pose`).
:func:`estimate_sim3` fits one by least squares (Umeyama's method), :func:`estimate_sim3_ransac`
robustly from correspondences with outliers, :func:`estimate_sim3_from_poses` from cameras
posed in both worlds (two suffice: their orientations fix the rotation).

Arrays are float64 with any leading batch dimensions ``...``; wrong shapes raise
``ValueError``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import pycolmap
from numpy.typing import ArrayLike

from egoloc.geometry.pose import make_pose, rotation_angle_deg
from egoloc.utils.checks import as_array, build_from_fields, check_rotation

_RANSAC_CHUNK = 256  # samples scored at once (memory ~ chunk * N * 3 floats)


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
        check_rotation(R, "Sim3.R")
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

    @classmethod
    def from_colmap(cls, s: pycolmap.Sim3d) -> Sim3:
        """Convert a pycolmap ``Sim3d`` (``x -> s R x + t``)."""
        return cls(
            float(np.asarray(s.scale)), np.asarray(s.rotation.matrix()), np.asarray(s.translation)
        )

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
        """Read the form written by :meth:`to_dict` (``source``: the file it came from, for
        error messages); :class:`~egoloc.errors.InputError` when a field is missing or
        malformed."""
        return build_from_fields(
            data,
            ("scale", "R", "t"),
            source,
            "Sim3",
            lambda scale, R, t: cls(scale, np.asarray(R, float), np.asarray(t, float)),
            "scale > 0, R a 3x3 rotation, t 3 numbers",
        )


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


def estimate_sim3_from_poses(
    T_src: ArrayLike, T_dst: ArrayLike
) -> tuple[Sim3, np.ndarray, np.ndarray]:
    """Least-squares similarity that moves cameras posed in one world onto their poses in
    another: ``sim3.apply_pose(T_src[i]) ~ T_dst[i]``.

    The rotation is the chordal mean of ``R_dst_i R_src_i^T``; the scale and translation then
    fit the camera centres by least squares under it, so two cameras with distinct centres
    determine it (three centres are needed without orientations).

    Args:
        T_src: ``T_world_cam`` in the source world, shape ``(N, 4, 4)``, N >= 2.
        T_dst: the same cameras in the destination world, shape ``(N, 4, 4)``.

    Returns:
        ``(sim3, centre residuals (N,), rotation residuals (N,))``: the distance of each
        moved centre to its destination (destination units) and the angle between each
        moved orientation and its destination (degrees).

    Raises:
        ValueError: on bad shapes, fewer than 2 cameras, non-finite poses, or coincident
            centres (the scale is not determined).
    """
    T_src = as_array(T_src, (4, 4), "T_src")
    T_dst = as_array(T_dst, (4, 4), "T_dst")
    if T_src.ndim != 3 or T_src.shape != T_dst.shape:
        raise ValueError(
            f"T_src, T_dst: expected equal shapes (N, 4, 4), got {T_src.shape}, {T_dst.shape}"
        )
    if len(T_src) < 2:
        raise ValueError(f"T_src, T_dst: expected at least 2 cameras, got {len(T_src)}")
    if not (np.all(np.isfinite(T_src)) and np.all(np.isfinite(T_dst))):
        raise ValueError("T_src, T_dst: expected finite poses")
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", T_dst[:, :3, :3], T_src[:, :3, :3]))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    c_src, c_dst = T_src[:, :3, 3], T_dst[:, :3, 3]
    d_src = (c_src - c_src.mean(axis=0)) @ R.T
    d_dst = c_dst - c_dst.mean(axis=0)
    spread = float(np.sum(d_src * d_src))
    if spread <= 1e-18 * max(float(np.sum(c_src * c_src)), 1e-300):
        raise ValueError(
            "estimate_sim3_from_poses: coincident centres; the scale is not determined"
        )
    scale = float(np.sum(d_src * d_dst)) / spread
    if scale <= 0:
        raise ValueError("estimate_sim3_from_poses: the centres fit only a negative scale")
    sim3 = Sim3(scale, R, c_dst.mean(axis=0) - scale * R @ c_src.mean(axis=0))
    moved = sim3.apply_pose(T_src)
    centre = np.linalg.norm(moved[:, :3, 3] - c_dst, axis=1)
    return sim3, centre, rotation_angle_deg(moved[:, :3, :3], T_dst[:, :3, :3])
