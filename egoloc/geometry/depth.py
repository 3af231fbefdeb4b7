"""Depth stage: the object's depth in a response frame, from one of several sources.

Conventions (this module owns them):

* A depth is a **z-depth**: the distance along the camera's optical axis (camera z, forward),
  as depth maps store it and as :meth:`egoloc.geometry.camera.Camera.unproject` expects it
  (``unproject(pixel) * depth`` is the 3D point). Units are those of the source: metres for the
  network, the synthetic world's truth and the random source; the units of the SfM world for
  :class:`SfMPointsDepth` (metres once the reconstruction is registered to a scan, otherwise
  reconstruction units).
* Boxes are ``x1, y1, x2, y2`` float pixels of the original frame, with COLMAP's pixel-centre
  convention (pixel ``(i, j)`` of an image, column ``i`` and row ``j``, has its centre at
  ``(i + 0.5, j + 0.5)``). A depth-map pixel belongs to a box when its centre lies inside it.
* ``shrink`` is the fraction of the box's width and height kept around its centre (1 = the
  whole box, 0.5 = its central half in each direction), which keeps background at the box's
  border out of the statistic. Every statistic is a median over valid values (finite, > 0).
* The SfM observations of a frame are in the pixels of ``clip_poses.camera``; when a frame image
  of another size is given they are rescaled to it before the box test.

Sources (:class:`DepthSource`: ``object_depth(frame_number, box_xyxy, image)``) here, the
pure ones (no network); :class:`egoloc.models.depth_net.NetworkDepth` is the monocular network's,
and :func:`egoloc.stages.depth.make_depth_source` builds any of them by name:

* ``sfm``: :class:`SfMPointsDepth`, the sparse SfM points observed in the frame inside the box.
* ``true``: :class:`TrueDepth`, the synthetic world's depth maps (an oracle for ablations).
* ``noisy:<inner>``: :class:`NoisyDepth`, any source with per-frame random scale and shift
  errors (the paper's robustness study).
* ``random``: :class:`RandomDepth`, a uniform random depth (a lower bound for ablations).

Scale: without a scan to register to, :func:`estimate_scale` measures how many metres one
reconstruction unit is, from a metric dense source at the sparse points of several frames.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike
from tqdm import tqdm

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import invert_pose, transform_points
from egoloc.utils.checks import as_array

logger = logging.getLogger("egoloc.geometry.depth")

_MIN_NOISY_DEPTH = 1e-3  # a noisy depth never goes below this (stays in front of the camera)


@dataclass(frozen=True)
class DepthEstimate:
    """The depth of an object in one frame.

    Attributes:
        depth: z-depth (metres, or reconstruction units for SfM depth of an unregistered clip).
        support: how many values the median was taken over (SfM points or depth-map pixels;
            0 for sources that measure nothing, such as :class:`RandomDepth`).
        source: the name of the source that produced it, e.g. ``"sfm"`` or ``"noisy:true"``.
    """

    depth: float
    support: int
    source: str


class DepthSource(Protocol):
    """Anything that gives an object's depth in a frame."""

    name: str

    def object_depth(
        self, frame_number: int, box_xyxy: ArrayLike, image: np.ndarray | None = None
    ) -> DepthEstimate | None:
        """The depth of the object in ``box_xyxy`` (4,) of frame ``frame_number``, or ``None``
        when the source cannot tell; ``image`` is the frame, (H, W, 3) RGB uint8, for sources
        that look at it."""
        ...


@runtime_checkable
class DenseDepthSource(DepthSource, Protocol):
    """A source that also gives a whole depth map (needed by :func:`estimate_scale`)."""

    def depth_map(self, frame_number: int, image: np.ndarray | None = None) -> np.ndarray | None:
        """(H, W) float32 z-depth of the frame (NaN or <= 0 where unknown), or ``None``."""
        ...


class ClipPosesLike(Protocol):
    """The members of the SfM result (``ClipPoses``) the depth stage uses.

    Attributes:
        camera: the camera the observations' pixels refer to (its ``width`` and ``height``);
            ``None`` only when no frame has a pose.
        points3d: (P, 3) sparse points in the SfM world.
    """

    camera: Camera | None
    points3d: np.ndarray

    def pose(self, frame_number: int) -> np.ndarray | None:
        """(4, 4) ``T_world_cam`` of the frame, or ``None`` when it has no pose."""
        ...

    def observations(self, frame_number: int) -> tuple[np.ndarray, np.ndarray]:
        """The sparse points seen in the frame: pixels (M, 2) and row indices (M,) into
        ``points3d``."""
        ...


def _check_box(box_xyxy: ArrayLike) -> np.ndarray:
    box = as_array(box_xyxy, (4,), "box_xyxy")
    if box.ndim != 1 or not np.all(np.isfinite(box)):
        raise ValueError(f"box_xyxy must be 4 finite numbers x1, y1, x2, y2, got {box}")
    return box


def shrink_box(box_xyxy: ArrayLike, shrink: float) -> np.ndarray:
    """The central part of a box.

    Args:
        box_xyxy: (4,) ``x1, y1, x2, y2``.
        shrink: fraction of the width and height kept around the centre, in (0, 1].

    Returns:
        (4,) the shrunk box (same centre).
    """
    if not 0.0 < shrink <= 1.0:
        raise ValueError(f"shrink must be in (0, 1], got {shrink}")
    return scale_box(box_xyxy, shrink)


def scale_box(box_xyxy: ArrayLike, factor: float) -> np.ndarray:
    """A box scaled about its centre: ``(4,)`` -> ``(4,)``, width and height times ``factor``."""
    box = _check_box(box_xyxy)
    if not factor > 0.0:
        raise ValueError(f"a box scale factor must be > 0, got {factor}")
    centre = (box[:2] + box[2:]) / 2.0
    half = np.abs(box[2:] - box[:2]) * factor / 2.0
    return np.concatenate([centre - half, centre + half])


def widen_box(box_xyxy: ArrayLike, side: float) -> np.ndarray:
    """A box widened about its centre to at least ``side`` pixels in each direction:
    ``(4,)`` -> ``(4,)`` (sides already longer are kept)."""
    box = _check_box(box_xyxy)
    centre = (box[:2] + box[2:]) / 2.0
    half = np.maximum(np.abs(box[2:] - box[:2]), side) / 2.0
    return np.concatenate([centre - half, centre + half])


def box_pixel_mask(box_xyxy: ArrayLike, shape: tuple[int, int], shrink: float = 1.0) -> np.ndarray:
    """The pixels of an image whose centres lie inside the (shrunk) box.

    When no pixel centre does (a box thinner than a pixel) the pixel containing the box's
    centre is used, if it is inside the image.

    Args:
        box_xyxy: (4,) ``x1, y1, x2, y2`` pixels.
        shape: ``(H, W)`` of the image.
        shrink: see :func:`shrink_box`.

    Returns:
        (H, W) bool mask (all False when the box is outside the image).
    """
    x1, y1, x2, y2 = shrink_box(box_xyxy, shrink)
    h, w = shape
    mask = np.zeros((h, w), dtype=bool)
    # centres i + 0.5 in [x1, x2]  <=>  i in [ceil(x1 - 0.5), floor(x2 - 0.5)]
    c0, c1 = max(int(np.ceil(x1 - 0.5)), 0), min(int(np.floor(x2 - 0.5)), w - 1)
    r0, r1 = max(int(np.ceil(y1 - 0.5)), 0), min(int(np.floor(y2 - 0.5)), h - 1)
    if c0 <= c1 and r0 <= r1:
        mask[r0 : r1 + 1, c0 : c1 + 1] = True
        return mask
    col, row = int(np.floor((x1 + x2) / 2.0)), int(np.floor((y1 + y2) / 2.0))
    if 0 <= col < w and 0 <= row < h:
        mask[row, col] = True
    return mask


def median_depth(values: np.ndarray, min_count: int, source: str) -> DepthEstimate | None:
    """The median of the valid (finite, > 0) values of ``values`` (N,) as the estimate of
    ``source``, or ``None`` with fewer than ``min_count`` of them."""
    values = values[np.isfinite(values) & (values > 0)]
    if values.size < max(min_count, 1):
        return None
    return DepthEstimate(float(np.median(values)), int(values.size), source)


def check_depth_map(depth: np.ndarray, image: np.ndarray | None, source: str) -> np.ndarray:
    """``depth`` as an (H, W) float32 map; :class:`InputError` (naming ``source``) when it is not
    2-D or not of the size of ``image`` (H, W, 3), if given."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise InputError(source, "depth map", "an (H, W) array", depth.shape)
    if image is not None and image.shape[:2] != depth.shape:
        raise InputError(source, "depth map", f"the frame's size {image.shape[:2]}", depth.shape)
    return depth


def point_depths(clip_poses: ClipPosesLike, frame_number: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (M, 2) and camera z-depths (M,) of the sparse points observed in a frame
    (empty when the frame has no pose)."""
    T_world_cam = clip_poses.pose(frame_number)
    if T_world_cam is None:
        return np.zeros((0, 2)), np.zeros(0)
    pixels, ids = clip_poses.observations(frame_number)
    pixels = as_array(pixels, (2,), "observation pixels").reshape(-1, 2)
    ids = np.asarray(ids).reshape(-1)
    if ids.shape[0] != pixels.shape[0]:
        raise ValueError(f"{pixels.shape[0]} observation pixels but {ids.shape[0]} point ids")
    points3d = as_array(clip_poses.points3d, (3,), "points3d").reshape(-1, 3)
    if ids.size and (ids.min() < 0 or ids.max() >= len(points3d)):
        raise ValueError(
            f"observation point ids must index points3d (0..{len(points3d) - 1}), "
            f"got {ids.min()}..{ids.max()}"
        )
    z = transform_points(invert_pose(T_world_cam), points3d[ids.astype(np.int64)])[:, 2]
    return pixels, z


def _scale_pixels(pixels: np.ndarray, camera: Camera, shape: tuple[int, int]) -> np.ndarray:
    """Pixels of ``camera``'s image size rescaled to an image of ``shape`` (H, W)."""
    h, w = shape
    if (w, h) == (camera.width, camera.height):
        return pixels
    return pixels * np.array([w / camera.width, h / camera.height])


class SfMPointsDepth:
    """Median camera z-depth of the sparse SfM points seen in the frame inside the box.

    Needs no weights and no image; its units are those of the SfM world.

    A small or textureless object may hold fewer than ``min_points`` points: the box is then
    enlarged about its centre by each factor of ``grow`` in turn (the surface the object rests
    on is at nearly its depth) until enough points fall inside; ``support`` says how many. An
    enlarged box is at least ``min_window`` of the frame's longer side wide and tall: tripling a
    box of a few pixels still holds no point.

    Args:
        clip_poses: the clip's SfM result.
        min_points: fewer points inside the box than this gives ``None``.
        shrink: part of the box the points must fall in (see :func:`shrink_box`).
        grow: enlargement factors tried in order when the box holds too few points (``()``:
            none).
        min_window: smallest side of an enlarged box, a fraction of the frame's longer side.
    """

    name = "sfm"

    def __init__(
        self,
        clip_poses: ClipPosesLike,
        min_points: int = 3,
        shrink: float = 1.0,
        grow: tuple[float, ...] = (2.0, 3.0),
        min_window: float = 0.1,
    ):
        self.clip_poses = clip_poses
        self.min_points = int(min_points)
        self.shrink = float(shrink)
        self.grow = tuple(float(g) for g in grow)
        self.min_window = float(min_window)

    def object_depth(
        self, frame_number: int, box_xyxy: ArrayLike, image: np.ndarray | None = None
    ) -> DepthEstimate | None:
        """See :class:`DepthSource`; ``image`` only gives the frame's size, if given."""
        box = shrink_box(box_xyxy, self.shrink)
        pixels, z = point_depths(self.clip_poses, frame_number)
        if len(z) == 0:
            return None
        camera = self.clip_poses.camera
        assert camera is not None  # a posed frame has intrinsics
        if image is not None:
            pixels = _scale_pixels(pixels, camera, image.shape[:2])
        longer = max(image.shape[:2]) if image is not None else max(camera.width, camera.height)
        for factor in (1.0, *self.grow):
            x1, y1, x2, y2 = scale_box(box, factor)
            if factor > 1.0:
                x1, y1, x2, y2 = widen_box((x1, y1, x2, y2), self.min_window * longer)
            inside = (
                (pixels[:, 0] >= x1)
                & (pixels[:, 0] <= x2)
                & (pixels[:, 1] >= y1)
                & (pixels[:, 1] <= y2)
            )
            estimate = median_depth(z[inside], self.min_points, self.name)
            if estimate is not None:
                return estimate
        return None


class TrueDepth:
    """The synthetic world's true depth (an oracle).

    With an object-id map and the query's object id, the median is over the box's pixels that
    show that object; without them, or when no pixel in the box shows it (the box is on
    something else), over the box's central part.

    Args:
        depth_fn: ``depth_fn(frame_number) -> (H, W) float32`` z-depth in metres.
        ids_fn: ``ids_fn(frame_number) -> (H, W)`` integer object-id map, optional.
        object_id: the object whose pixels count, with ``ids_fn``.
        shrink: central part of the box used without object pixels (see :func:`shrink_box`).
    """

    name = "true"

    def __init__(
        self,
        depth_fn: Callable[[int], np.ndarray],
        ids_fn: Callable[[int], np.ndarray] | None = None,
        object_id: int | None = None,
        shrink: float = 0.5,
    ):
        if (ids_fn is None) != (object_id is None):
            raise ValueError("TrueDepth needs both ids_fn and object_id, or neither")
        self.depth_fn = depth_fn
        self.ids_fn = ids_fn
        self.object_id = object_id
        self.shrink = float(shrink)

    def depth_map(self, frame_number: int, image: np.ndarray | None = None) -> np.ndarray:
        """(H, W) float32 true depth of the frame (``image`` only checks the size)."""
        return check_depth_map(self.depth_fn(frame_number), image, "true depth map")

    def object_depth(
        self, frame_number: int, box_xyxy: ArrayLike, image: np.ndarray | None = None
    ) -> DepthEstimate | None:
        """See :class:`DepthSource`."""
        depth = self.depth_map(frame_number, image)
        if self.ids_fn is not None:
            ids = np.asarray(self.ids_fn(frame_number))
            if ids.shape != depth.shape:
                raise InputError("object-id map", None, f"shape {depth.shape}", ids.shape)
            mask = box_pixel_mask(box_xyxy, depth.shape) & (ids == self.object_id)
            estimate = median_depth(depth[mask], 1, self.name)
            if estimate is not None:
                return estimate
        mask = box_pixel_mask(box_xyxy, depth.shape, self.shrink)
        return median_depth(depth[mask], 1, self.name)


def _frame_rng(seed: int, frame_number: int) -> np.random.Generator:
    """A generator determined by (seed, frame): the same frame always draws the same values,
    whatever the order frames are asked in."""
    return np.random.default_rng([int(seed), int(frame_number)])


class NoisyDepth:
    """Another source's depth with a random scale and shift error per frame.

    ``depth' = depth * (1 + scale_sigma * e1) + shift_sigma * e2`` with ``e1, e2`` standard
    normal, drawn from ``(seed, frame_number)`` (so a frame's error does not depend on the order
    of the queries), clipped below at 1 mm so the object stays in front of the camera.

    Args:
        source: the source whose depths are perturbed.
        scale_sigma: standard deviation of the relative scale error.
        shift_sigma: standard deviation of the additive error (the source's units).
        seed: the random seed.
    """

    def __init__(self, source: DepthSource, scale_sigma: float, shift_sigma: float, seed: int = 0):
        if scale_sigma < 0 or shift_sigma < 0:
            raise ValueError("noise standard deviations must be >= 0")
        self.source = source
        self.scale_sigma = float(scale_sigma)
        self.shift_sigma = float(shift_sigma)
        self.seed = int(seed)
        self.name = f"noisy:{source.name}"

    def object_depth(
        self, frame_number: int, box_xyxy: ArrayLike, image: np.ndarray | None = None
    ) -> DepthEstimate | None:
        """See :class:`DepthSource`."""
        clean = self.source.object_depth(frame_number, box_xyxy, image)
        if clean is None:
            return None
        e_scale, e_shift = _frame_rng(self.seed, frame_number).standard_normal(2)
        depth = clean.depth * (1.0 + self.scale_sigma * e_scale) + self.shift_sigma * e_shift
        return DepthEstimate(max(float(depth), _MIN_NOISY_DEPTH), clean.support, self.name)


class RandomDepth:
    """A depth drawn uniformly in ``[low, high)`` per frame from ``(seed, frame_number)``.

    Args:
        low: smallest depth (metres), > 0.
        high: largest depth (metres), > low.
        seed: the random seed.
    """

    name = "random"

    def __init__(self, low: float = 0.3, high: float = 5.0, seed: int = 0):
        if not 0 < low < high:
            raise ValueError(f"need 0 < low < high, got low={low}, high={high}")
        self.low = float(low)
        self.high = float(high)
        self.seed = int(seed)

    def object_depth(
        self, frame_number: int, box_xyxy: ArrayLike, image: np.ndarray | None = None
    ) -> DepthEstimate | None:
        """See :class:`DepthSource` (the box and image are not looked at)."""
        depth = _frame_rng(self.seed, frame_number).uniform(self.low, self.high)
        return DepthEstimate(float(depth), 0, self.name)


def estimate_scale(
    clip_poses: ClipPosesLike,
    depth_source: DepthSource,
    frames: Iterable[tuple[int, np.ndarray | None]],
    min_points: int = 20,
) -> tuple[float | None, int]:
    """How many metres one SfM unit is, from a metric dense depth source.

    At every sparse point observed in the given frames, the metric depth (the source's depth
    map at the point's pixel) is divided by the point's camera z-depth in the SfM world; the
    scale is the median of these ratios, robust to points on depth edges and to outliers.

    Args:
        clip_poses: the clip's SfM result (unregistered: reconstruction units).
        depth_source: a metric source with ``depth_map`` (the network, or the truth).
        frames: ``(frame_number, image)`` pairs; the image may be ``None`` for sources that do
            not look at it. Frames without a pose are skipped. They must all belong to one
            reconstruction (one ``model_id`` of the clip): separate models have separate
            scales.
        min_points: fewer valid points than this gives no scale.

    Returns:
        ``(scale, n)``: metres per reconstruction unit (``metric = scale * sfm``) and the number
        of points it rests on; ``scale`` is ``None`` (with a warning) when ``n < min_points``.

    Raises:
        ValueError: when ``depth_source`` has no ``depth_map``.
    """
    if not isinstance(depth_source, DenseDepthSource):
        raise ValueError(f"estimate_scale needs a source with depth_map, got {depth_source!r}")
    ratios: list[np.ndarray] = []
    for frame_number, image in tqdm(frames, desc="depth scale", unit="frame", leave=False):
        pixels, z = point_depths(clip_poses, frame_number)
        if len(z) == 0:
            continue
        depth = depth_source.depth_map(frame_number, image)
        if depth is None:
            continue
        h, w = depth.shape
        assert clip_poses.camera is not None  # a posed frame has intrinsics
        cols, rows = np.floor(_scale_pixels(pixels, clip_poses.camera, (h, w))).T
        ok = (z > 0) & (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
        metric = depth[rows[ok].astype(np.int64), cols[ok].astype(np.int64)]
        z = z[ok]
        good = np.isfinite(metric) & (metric > 0)
        ratios.append(metric[good] / z[good])
    joined = np.concatenate(ratios) if ratios else np.zeros(0)
    n = int(joined.size)
    if n < min_points:
        logger.warning("depth scale: only %d valid points (need %d): no scale", n, min_points)
        return None, n
    scale = float(np.median(joined))
    logger.info("depth scale: %.4g metres per reconstruction unit from %d points", scale, n)
    return scale, n
