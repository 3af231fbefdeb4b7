"""Camera models with COLMAP's parameter order and definitions.

Conventions (this module owns them):

* Camera axes: x right, y down, z forward (OpenCV / COLMAP).
* Pixel coordinates follow COLMAP: the image covers ``[0, width] x [0, height]`` and the
  centre of the top-left pixel is ``(0.5, 0.5)``; a pixel ``(i, j)`` (column, row) has its
  centre at ``(i + 0.5, j + 0.5)``. With this convention resizing an image scales pixel
  coordinates exactly (:meth:`Camera.scaled`).
* Depths are z-depths (the distance along the optical axis), which is what depth maps store:
  ``unproject(pixel) * depth`` is the 3D point, because unprojected rays have ``z = 1``.
* "Normalised" coordinates are ``(x / z, y / z)`` before distortion ("undistorted") or after
  it ("distorted"); pixels are ``K @ [distorted, 1]``.

Models and their ``params`` (as in COLMAP's ``models.h``), with ``(u, v)`` undistorted
normalised coordinates and ``r^2 = u^2 + v^2``:

* ``SIMPLE_PINHOLE`` (f, cx, cy) and ``PINHOLE`` (fx, fy, cx, cy): no distortion.
* ``SIMPLE_RADIAL`` (f, cx, cy, k): ``(u, v) * (1 + k r^2)``.
* ``RADIAL`` (f, cx, cy, k1, k2): ``(u, v) * (1 + k1 r^2 + k2 r^4)``.
* ``OPENCV`` (fx, fy, cx, cy, k1, k2, p1, p2): radial as ``RADIAL`` plus tangential
  ``du = 2 p1 u v + p2 (r^2 + 2 u^2)``, ``dv = p1 (r^2 + 2 v^2) + 2 p2 u v``.
* ``RADIAL_FISHEYE`` (f, cx, cy, k1, k2), equidistant: ``theta = atan(r)``,
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4)``, distorted ``(theta_d / r) * (u, v)``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import pycolmap
from numpy.typing import ArrayLike

from egoloc.utils.checks import as_array, build_from_fields

MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "RADIAL_FISHEYE": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}
"""Supported models and the names of their parameters, in COLMAP's order."""

_UNDISTORT_ITERS = 100
_UNDISTORT_TOL = 1e-13  # converged: residual in normalised distorted coordinates
_UNDISTORT_FAIL = 1e-8  # not converged (no preimage, e.g. beyond a distortion fold): NaN


@dataclasses.dataclass(frozen=True, eq=False)
class Camera:
    """An intrinsic camera model.

    Attributes:
        model: one of :data:`MODELS`.
        width: image width in pixels.
        height: image height in pixels.
        params: the model's parameters in COLMAP's order, shape ``(P,)``.
    """

    model: str
    width: int
    height: int
    params: np.ndarray

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(
                f"Camera.model: expected one of {', '.join(MODELS)}, got {self.model!r}"
            )
        params = np.array(self.params, dtype=np.float64).reshape(-1)
        names = MODELS[self.model]
        if params.shape != (len(names),):
            raise ValueError(
                f"Camera.params: {self.model} expects {len(names)} params "
                f"({', '.join(names)}), got {params.size}"
            )
        if not np.all(np.isfinite(params)):
            raise ValueError(f"Camera.params: expected finite values, got {params.tolist()}")
        width, height = int(self.width), int(self.height)
        if width != self.width or height != self.height or width <= 0 or height <= 0:
            raise ValueError(
                f"Camera: expected positive integer width and height, got "
                f"{self.width} x {self.height}"
            )
        params.setflags(write=False)
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "height", height)
        object.__setattr__(self, "params", params)
        if np.any(self.focal <= 0):
            raise ValueError(f"Camera.params: expected positive focal lengths, got {self.focal}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.model == other.model
            and self.width == other.width
            and self.height == other.height
            and np.array_equal(self.params, other.params)
        )

    def __hash__(self) -> int:
        return hash((self.model, self.width, self.height, self.params.tobytes()))

    # ------------------------------------------------------------------ constructors

    @classmethod
    def pinhole(cls, fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> Camera:
        """A ``PINHOLE`` camera."""
        return cls("PINHOLE", width, height, np.array([fx, fy, cx, cy]))

    @classmethod
    def radial_fisheye(
        cls, f: float, cx: float, cy: float, k1: float, k2: float, width: int, height: int
    ) -> Camera:
        """A ``RADIAL_FISHEYE`` camera (the model of Ego4D's per-scan intrinsics)."""
        return cls("RADIAL_FISHEYE", width, height, np.array([f, cx, cy, k1, k2]))

    @classmethod
    def from_colmap(cls, cam: pycolmap.Camera) -> Camera:
        """Convert a ``pycolmap.Camera`` (its model must be one of :data:`MODELS`)."""
        model = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
        return cls(model, cam.width, cam.height, np.asarray(cam.params, dtype=np.float64))

    def to_colmap(self) -> pycolmap.Camera:
        """The equivalent ``pycolmap.Camera`` (camera id left unset)."""
        return pycolmap.Camera(
            model=self.model, width=self.width, height=self.height, params=self.params.tolist()
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form: ``{"model", "width", "height", "params": [...]}``."""
        return {
            "model": self.model,
            "width": self.width,
            "height": self.height,
            "params": self.params.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "camera") -> Camera:
        """Read the form written by :meth:`to_dict`.

        Args:
            data: the mapping.
            source: the file it came from, for error messages.

        Raises:
            InputError: when a field is missing or invalid.
        """
        return build_from_fields(
            data, ("model", "width", "height", "params"), source, "camera", cls, "a valid camera"
        )

    # ------------------------------------------------------------------ intrinsics

    @property
    def focal(self) -> np.ndarray:
        """Focal lengths ``(fx, fy)`` in pixels, shape ``(2,)`` (equal for one-focal models)."""
        p = self.params
        if MODELS[self.model][0] == "f":
            return np.array([p[0], p[0]])
        return p[:2].copy()

    @property
    def principal_point(self) -> np.ndarray:
        """Principal point ``(cx, cy)`` in pixels, shape ``(2,)``."""
        i = MODELS[self.model].index("cx")
        return self.params[i : i + 2].copy()

    @property
    def K(self) -> np.ndarray:
        """The linear part ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, shape ``(3, 3)``."""
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def _extra(self) -> np.ndarray:
        """The distortion parameters (after the principal point)."""
        return self.params[MODELS[self.model].index("cy") + 1 :]

    def scaled(self, width: int, height: int) -> Camera:
        """The camera of the same images resized to ``width x height``.

        Focal lengths and the principal point scale with the image; distortion (defined on
        normalised coordinates) is unchanged. One-focal models take the mean of the two
        scale factors, as COLMAP does.
        """
        sx, sy = width / self.width, height / self.height
        p = self.params.copy()
        names = MODELS[self.model]
        for i, name in enumerate(names):
            if name in ("fx", "cx"):
                p[i] *= sx
            elif name in ("fy", "cy"):
                p[i] *= sy
            elif name == "f":
                p[i] *= (sx + sy) / 2.0
        return Camera(self.model, width, height, p)

    # ------------------------------------------------------------------ distortion

    def distort(self, xy: ArrayLike) -> np.ndarray:
        """Normalised undistorted to normalised distorted coordinates.

        Args:
            xy: shape ``(..., 2)``.

        Returns:
            Shape ``(..., 2)``.
        """
        xy = as_array(xy, (2,), "xy")
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            return xy.copy()
        if self.model == "OPENCV":
            return self._distort_opencv(xy)[0]
        return xy * self._radial_factor(np.linalg.norm(xy, axis=-1, keepdims=True))

    def _radial_factor(self, r: np.ndarray) -> np.ndarray:
        """Distorted over undistorted radius for the radially symmetric models, at ``r``."""
        k = self._extra
        if self.model == "RADIAL_FISHEYE":
            theta = np.arctan(r)
            th2 = theta * theta
            theta_d = theta * (1.0 + k[0] * th2 + k[1] * th2 * th2)
            with np.errstate(divide="ignore", invalid="ignore"):
                return np.where(r > 1e-12, theta_d / np.where(r > 1e-12, r, 1.0), 1.0)
        r2 = r * r
        k2 = k[1] if len(k) > 1 else 0.0
        return 1.0 + k[0] * r2 + k2 * r2 * r2

    def _distort_opencv(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """OPENCV distortion of ``xy (..., 2)`` and its Jacobian ``(..., 2, 2)``."""
        k1, k2, p1, p2 = self._extra
        u, v = xy[..., 0], xy[..., 1]
        u2, v2, uv = u * u, v * v, u * v
        r2 = u2 + v2
        radial = 1.0 + k1 * r2 + k2 * r2 * r2
        d_radial = 2.0 * k1 + 4.0 * k2 * r2  # d radial / d (r^2) times 2
        xd = u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2)
        yd = v * radial + p1 * (r2 + 2.0 * v2) + 2.0 * p2 * uv
        J = np.empty(xy.shape[:-1] + (2, 2))
        J[..., 0, 0] = radial + u * d_radial * u + 2.0 * p1 * v + 6.0 * p2 * u
        J[..., 0, 1] = u * d_radial * v + 2.0 * p1 * u + 2.0 * p2 * v
        J[..., 1, 0] = v * d_radial * u + 2.0 * p1 * u + 2.0 * p2 * v
        J[..., 1, 1] = radial + v * d_radial * v + 6.0 * p1 * v + 2.0 * p2 * u
        return np.stack([xd, yd], axis=-1), J

    def undistort(self, xy_d: ArrayLike) -> np.ndarray:
        """Normalised distorted to normalised undistorted coordinates (inverse of
        :meth:`distort`).

        Radially symmetric models solve for the radius by 1D Newton (the fisheye model for the
        angle ``theta``, so rays up to 90 degrees off-axis are handled); ``OPENCV`` uses 2D
        Newton. Converges to ~1e-13 inside the field of view; points without a preimage (beyond
        a fold of the distortion polynomial) come back as NaN.

        Args:
            xy_d: shape ``(..., 2)``.

        Returns:
            Shape ``(..., 2)``; NaN where a point has no preimage.
        """
        xy_d = as_array(xy_d, (2,), "xy_d")
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            return xy_d.copy()
        if self.model == "OPENCV":
            return self._undistort_opencv(xy_d)
        r_d = np.linalg.norm(xy_d, axis=-1)
        k = self._extra
        k2 = k[1] if len(k) > 1 else 0.0
        # Solve g(s) = s (1 + k1 s^2 + k2 s^4) = r_d, with s = theta (fisheye) or r (radial).
        s = r_d.copy()
        for _ in range(_UNDISTORT_ITERS):
            s2 = s * s
            g = s * (1.0 + k[0] * s2 + k2 * s2 * s2) - r_d
            if np.all(~np.isfinite(g) | (np.abs(g) <= _UNDISTORT_TOL)):
                break
            dg = 1.0 + 3.0 * k[0] * s2 + 5.0 * k2 * s2 * s2
            with np.errstate(divide="ignore", invalid="ignore"):
                s = s - g / dg
            if self.model == "RADIAL_FISHEYE":
                s = np.clip(s, 0.0, np.pi / 2 - 1e-9)
        s2 = s * s
        failed = ~(np.abs(s * (1.0 + k[0] * s2 + k2 * s2 * s2) - r_d) <= _UNDISTORT_FAIL)
        r = np.tan(s) if self.model == "RADIAL_FISHEYE" else s
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(r_d > 1e-15, r / np.where(r_d > 1e-15, r_d, 1.0), 1.0)
        ratio = np.where(failed | (s < 0), np.nan, ratio)
        return xy_d * ratio[..., None]

    def _undistort_opencv(self, xy_d: np.ndarray) -> np.ndarray:
        xy = xy_d.copy()
        for _ in range(_UNDISTORT_ITERS):
            f, J = self._distort_opencv(xy)
            res = f - xy_d
            if np.all(~np.isfinite(res) | (np.abs(res) <= _UNDISTORT_TOL)):
                break
            # Newton step J^-1 res, with the 2x2 inverse written out (batched solve is slow).
            det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
            step = np.stack(
                [
                    J[..., 1, 1] * res[..., 0] - J[..., 0, 1] * res[..., 1],
                    J[..., 0, 0] * res[..., 1] - J[..., 1, 0] * res[..., 0],
                ],
                axis=-1,
            )
            with np.errstate(divide="ignore", invalid="ignore"):
                xy = xy - step / det[..., None]
        res = self._distort_opencv(xy)[0] - xy_d
        failed = ~(np.abs(res).max(axis=-1) <= _UNDISTORT_FAIL)
        return np.where(failed[..., None], np.nan, xy)

    # ------------------------------------------------------------------ projection

    def project(self, points_cam: ArrayLike) -> np.ndarray:
        """Project camera-frame points to pixels.

        Args:
            points_cam: shape ``(..., 3)``.

        Returns:
            Pixels, shape ``(..., 2)``; NaN for points with ``z <= 0``.
        """
        p = as_array(points_cam, (3,), "points_cam")
        z = p[..., 2:3]
        valid = z > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.where(valid, p[..., :2] / np.where(valid, z, 1.0), np.nan)
        return self.distort(xy) * self.focal + self.principal_point

    def unproject(self, pixels: ArrayLike) -> np.ndarray:
        """Rays through pixels, in camera coordinates with ``z = 1``.

        Args:
            pixels: shape ``(..., 2)``.

        Returns:
            Rays ``(x, y, 1)``, shape ``(..., 3)``; multiply by a z-depth to get the point.
            NaN where the pixel has no preimage under the distortion.
        """
        pixels = as_array(pixels, (2,), "pixels")
        xy = self.undistort((pixels - self.principal_point) / self.focal)
        return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)

    def in_image(self, pixels: ArrayLike) -> np.ndarray:
        """Whether pixels lie in the image ``[0, width] x [0, height]`` (NaN: False).

        Args:
            pixels: shape ``(..., 2)``.

        Returns:
            Boolean mask, shape ``(...)``.
        """
        pixels = as_array(pixels, (2,), "pixels")
        x, y = pixels[..., 0], pixels[..., 1]
        return (x >= 0) & (x <= self.width) & (y >= 0) & (y <= self.height)
