"""Per-scan camera intrinsics files: ``{scan_uid: {"('W', 'H')": {f, cx, cy, k1, k2}}}``, the
COLMAP ``RADIAL_FISHEYE`` parameters of each scan's videos at each resolution."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from egoloc.data.ego4d.fields import PathLike, as_float, as_object, field_path, required
from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.utils.io import read_json, write_json


@dataclass(frozen=True)
class FisheyeIntrinsics:
    """COLMAP ``RADIAL_FISHEYE`` intrinsics of one scan's videos at one resolution.

    Attributes:
        f: focal length, pixels. cx, cy: principal point, pixels.
        k1, k2: radial distortion coefficients. width, height: image size, pixels.
    """

    f: float
    cx: float
    cy: float
    k1: float
    k2: float
    width: int
    height: int

    @property
    def colmap_params(self) -> np.ndarray:
        """``[f, cx, cy, k1, k2]``, shape ``(5,)``, in COLMAP RADIAL_FISHEYE order."""
        return np.array([self.f, self.cx, self.cy, self.k1, self.k2], dtype=np.float64)

    @property
    def camera(self) -> Camera:
        """The same camera as a :class:`~egoloc.geometry.camera.Camera`."""
        return Camera.radial_fisheye(
            self.f, self.cx, self.cy, self.k1, self.k2, self.width, self.height
        )

    def to_ego4d(self) -> dict[str, float]:
        """The file's ``{f, cx, cy, k1, k2}`` (the resolution is the key around it)."""
        return {"f": self.f, "cx": self.cx, "cy": self.cy, "k1": self.k1, "k2": self.k2}


_RESOLUTION = re.compile(r"\s*[(\[]?\s*['\"]?(\d+)['\"]?\s*[,x]\s*['\"]?(\d+)['\"]?\s*[)\]]?\s*")


def _resolution_key(width: int, height: int) -> str:
    return f"('{width}', '{height}')"


def load_intrinsics(path: PathLike) -> dict[str, dict[tuple[int, int], FisheyeIntrinsics]]:
    """Load per-scan intrinsics ``{scan_uid: {"('W', 'H')": {f, cx, cy, k1, k2}}}``.

    Resolution keys are read as two integers (``"('1920', '1080')"``, ``"(1920, 1080)"``,
    ``"1920x1080"`` all work).

    Returns:
        scan uid -> ``(width, height)`` -> intrinsics.
    """
    raw = as_object(read_json(path), path, None, "an object keyed by scan uid")
    out: dict[str, dict[tuple[int, int], FisheyeIntrinsics]] = {}
    for scan, resolutions in raw.items():
        sfield = field_path("", scan)
        resolutions = as_object(resolutions, path, sfield, "an object keyed by \"('W', 'H')\"")
        out[scan] = {}
        for key, params in resolutions.items():
            rfield = field_path(sfield, key)
            m = _RESOLUTION.fullmatch(key)
            if m is None:
                raise InputError(path, rfield, "a resolution key like \"('1920', '1080')\"", key)
            size = (int(m.group(1)), int(m.group(2)))
            params = as_object(params, path, rfield, "an object {f, cx, cy, k1, k2}")
            values = {
                k: as_float(
                    required(params, k, path, rfield, "a number"),
                    path,
                    field_path(rfield, k),
                    k == "f",
                )
                for k in ("f", "cx", "cy", "k1", "k2")
            }
            out[scan][size] = FisheyeIntrinsics(**values, width=size[0], height=size[1])
    return out


def write_intrinsics(path: PathLike, intrinsics: Mapping[str, Iterable[FisheyeIntrinsics]]) -> None:
    """Write per-scan intrinsics in the format :func:`load_intrinsics` reads (atomically)."""
    data = {
        scan: {_resolution_key(c.width, c.height): c.to_ego4d() for c in cams}
        for scan, cams in intrinsics.items()
    }
    write_json(path, data, indent=4)
