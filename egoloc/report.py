"""Reports a person looks at: a top-down map, response frames with their boxes, a PLY of the
sparse scene with the object marked, and an HTML page that puts them together.

The pieces are independent so that the VQ3D inference report and ``egoloc locate`` share them
(the score-signal plot is :mod:`egoloc.retrieval.plot`'s).

Top-down map (this module owns its convention): the world is seen from above along an *up*
direction, in a frame centred on the query camera whose vertical page axis is the query
camera's viewing direction flattened onto the ground (``forward``) and whose horizontal axis is
``right = forward x up`` (the camera's right, flattened). So the page shows what the wearer
had in front of them at the top, and an object to their left on the left. Without a scan the
reconstruction has no known vertical: :func:`estimate_up` takes the mean of the cameras' up
axes (camera ``-y``), which holds for head-worn and hand-held cameras kept roughly upright.

PLY: binary little-endian, one ``vertex`` element with ``float x, y, z`` and ``uchar red,
green, blue`` (MeshLab, CloudCompare, Blender and Open3D read it). Points keep their world
coordinates; the object, the query camera and the camera path are added as coloured markers
(:data:`MARKER_COLORS`).

Every file is written atomically (:mod:`egoloc.utils.io`); figures use matplotlib's Agg canvas
(no display needed).
"""

from __future__ import annotations

import html
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from numpy.typing import ArrayLike

from egoloc.errors import InputError
from egoloc.geometry.pose import as_array, camera_center
from egoloc.utils.io import atomic_path, atomic_write

log = logging.getLogger("egoloc.report")

MARKER_COLORS: dict[str, tuple[int, int, int]] = {
    "object": (230, 30, 30),
    "query camera": (30, 200, 60),
    "camera path": (40, 110, 230),
}
"""RGB colours of the markers added to a PLY scene."""

BOX_COLOR = (255, 80, 0)
"""RGB colour of boxes drawn on frames."""

_PLY_VERTEX = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
)
_UNIT_LABEL = {"metres": "m", "reconstruction": "units"}


def unit_label(units: str) -> str:
    """Short label of a unit name: ``"metres" -> "m"``, ``"reconstruction" -> "units"``."""
    return _UNIT_LABEL.get(units, units)


# ------------------------------------------------------------------------------ map frame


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


@dataclass(frozen=True)
class MapFrame:
    """The top-down frame of a query camera (see the module docstring).

    Attributes:
        origin: ``(3,)`` the query camera's centre (world).
        right: ``(3,)`` unit vector, the page's x axis.
        forward: ``(3,)`` unit vector, the page's y axis.
        up: ``(3,)`` unit vector towards the viewer of the map.
    """

    origin: np.ndarray
    right: np.ndarray
    forward: np.ndarray
    up: np.ndarray

    @classmethod
    def of_camera(cls, T_world_cam: ArrayLike, up: ArrayLike) -> MapFrame:
        """The frame of a camera pose ``(4, 4)`` with a world up direction ``(3,)``."""
        T = as_array(T_world_cam, (4, 4), "T_world_cam")
        up = as_array(up, (3,), "up")
        up = up / np.linalg.norm(up)
        forward = T[:3, 2] - (T[:3, 2] @ up) * up
        if np.linalg.norm(forward) < 1e-6:  # looking straight down or up: use the camera's -y
            forward = -T[:3, 1] if T[:3, 2] @ up < 0 else T[:3, 1]
            forward = forward - (forward @ up) * up
        forward = forward / np.linalg.norm(forward)
        return cls(T[:3, 3].copy(), np.cross(forward, up), forward, up)

    def project(self, points: ArrayLike) -> np.ndarray:
        """Map coordinates ``(..., 2)`` (right, forward) of world points ``(..., 3)``."""
        d = as_array(points, (3,), "points") - self.origin
        return np.stack([d @ self.right, d @ self.forward], axis=-1)

    def height(self, points: ArrayLike) -> np.ndarray:
        """Height ``(...)`` of world points ``(..., 3)`` above the query camera, along up."""
        return (as_array(points, (3,), "points") - self.origin) @ self.up


def _limits(parts: Sequence[np.ndarray], cloud: np.ndarray | None, margin: float = 0.12):
    """Square map limits around the important parts plus the bulk (5-95 %) of the cloud."""
    xy = np.concatenate([p.reshape(-1, 2) for p in parts if p.size], axis=0)
    if cloud is not None and len(cloud) >= 20:
        lo, hi = np.percentile(cloud, [5, 95], axis=0)
        xy = np.concatenate([xy, lo[None], hi[None]])
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    span = max(float((hi - lo).max()), 1e-3)
    centre = (lo + hi) / 2
    half = span * (0.5 + margin)
    return (centre[0] - half, centre[0] + half), (centre[1] - half, centre[1] + half)


def topdown_figure(
    T_world_cam: ArrayLike,
    *,
    query_pose: ArrayLike | None = None,
    target: ArrayLike | None = None,
    response_points: ArrayLike | None = None,
    truth: ArrayLike | None = None,
    points: ArrayLike | None = None,
    up: ArrayLike | None = None,
    units: str = "reconstruction",
    title: str = "Top-down map",
) -> Figure:
    """The camera path seen from above, with the query camera and the object.

    Artists carry labels: ``"scene points"``, ``"camera path"``, ``"start"``,
    ``"query camera"``, ``"response views"``, ``"object"``, ``"truth"``.

    Args:
        T_world_cam: poses of the posed frames in time order, shape ``(F, 4, 4)``.
        query_pose: the query camera's pose ``(4, 4)`` (default: the last pose).
        target: ``(3,)`` the object's world position, if found.
        response_points: ``(N, 3)`` the per-view points that were fused into ``target``.
        truth: ``(3,)`` the true position, when known (synthetic world, annotations).
        points: ``(P, 3)`` sparse scene points, drawn faintly.
        up: ``(3,)`` the world's up direction (default: :func:`estimate_up`).
        units: ``"metres"`` or ``"reconstruction"`` (axis labels, distance).
        title: the figure title.
    """
    T = as_array(T_world_cam, (4, 4), "T_world_cam").reshape(-1, 4, 4)
    T = T[np.all(np.isfinite(T), axis=(1, 2))]
    if not len(T):
        raise ValueError("topdown_figure: no posed camera")
    qpose = T[-1] if query_pose is None else as_array(query_pose, (4, 4), "query_pose")
    frame = MapFrame.of_camera(qpose, estimate_up(T) if up is None else up)
    label = unit_label(units)
    fig = Figure(figsize=(6.4, 6.4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    cloud = None
    if points is not None and len(np.asarray(points)):
        cloud = frame.project(as_array(points, (3,), "points").reshape(-1, 3))
        ax.scatter(*cloud.T, s=1.5, c="0.6", alpha=0.35, lw=0, label="scene points")
    path = frame.project(camera_center(T))
    if len(path) > 1:
        segments = np.stack([path[:-1], path[1:]], axis=1)
        lines = LineCollection(segments, cmap="viridis", lw=2.0, label="camera path")
        lines.set_array(np.linspace(0, 1, len(segments)))
        ax.add_collection(lines)
    ax.plot(*path[0], "o", color="tab:purple", ms=6, label="start")
    parts = [path, np.zeros((1, 2))]
    ax.plot(0, 0, "^", color="tab:green", ms=11, label="query camera")
    if response_points is not None and len(np.asarray(response_points)):
        rp = frame.project(as_array(response_points, (3,), "response_points").reshape(-1, 3))
        ax.plot(*rp.T, "x", color="tab:orange", ms=6, label="response views")
        parts.append(rp)
    if truth is not None:
        tp = frame.project(as_array(truth, (3,), "truth"))
        ax.plot(*tp, "o", mfc="none", mec="tab:green", mew=2, ms=14, label="truth")
        parts.append(tp[None])
    if target is not None:
        xy = frame.project(as_array(target, (3,), "target"))
        ax.plot([0, xy[0]], [0, xy[1]], "--", color="tab:red", lw=1.2)
        ax.plot(*xy, "*", color="tab:red", ms=18, mec="k", mew=0.6, label="object")
        dist = float(np.linalg.norm(np.asarray(target, float) - frame.origin))
        normal = np.array([-xy[1], xy[0]]) / max(float(np.linalg.norm(xy)), 1e-12)
        ax.annotate(
            f"{dist:.2f} {label}",
            xy / 2,
            textcoords="offset points",
            xytext=tuple(14 * normal),
            ha="center",
            va="center",
            color="tab:red",
            fontsize=10,
        )
        parts.append(xy[None])
    xlim, ylim = _limits(parts, cloud)
    # the query camera's field of view: a 60 degree wedge, 8 % of the map wide
    r = 0.08 * (xlim[1] - xlim[0])
    ax.plot(*(r * np.array([[-0.5, 0.87], [0.0, 0.0], [0.5, 0.87]])).T, color="tab:green", lw=1.5)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.set_xlabel(f"right of the query camera ({label})")
    ax.set_ylabel(f"ahead of the query camera ({label})")
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=8, framealpha=0.85)
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | os.PathLike[str], dpi: int | None = None) -> Path:
    """Write a figure atomically, the format from the suffix (``.png``, ``.svg``, ``.pdf``)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=dpi)
    return path


# ------------------------------------------------------------------------------ images


def draw_box(
    image: np.ndarray,
    box_xyxy: ArrayLike,
    label: str | None = None,
    color: tuple[int, int, int] = BOX_COLOR,
) -> np.ndarray:
    """A copy of an RGB image ``(H, W, 3)`` with a box ``(4,)`` (``x1, y1, x2, y2`` pixels)
    and an optional label drawn on it. A non-finite box draws nothing."""
    out = np.ascontiguousarray(image, dtype=np.uint8).copy()
    box = np.asarray(box_xyxy, dtype=np.float64).reshape(-1)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        return out
    h, w = out.shape[:2]
    thick = max(1, round(max(h, w) / 240))
    x1, y1, x2, y2 = (int(round(v)) for v in box)
    cv2.rectangle(out, (x1, y1), (x2, y2), color, thick, cv2.LINE_AA)
    if label:
        scale = max(0.35, max(h, w) / 900)
        (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        ty = y1 - 4 if y1 - th - base - 4 >= 0 else min(y2 + th + 4, h - base)
        tx = min(max(x1, 0), max(w - tw, 0))
        cv2.rectangle(out, (tx, ty - th - base), (tx + tw, ty + base), color, -1)
        cv2.putText(
            out, label, (tx, ty), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA
        )
    return out


def fit_image(image: np.ndarray, max_side: int, enlarge: bool = False) -> np.ndarray:
    """An RGB image ``(H, W, 3)`` shrunk so that its longer side is at most ``max_side``
    (with ``enlarge``, a smaller image is also scaled up to it, e.g. a tiny crop for display)."""
    h, w = image.shape[:2]
    if max(h, w) == max_side or (max(h, w) < max_side and not enlarge):
        return image
    s = max_side / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC)


def save_image(path: str | os.PathLike[str], image: np.ndarray, quality: int = 90) -> Path:
    """Write an RGB uint8 image ``(H, W, 3)`` atomically (JPEG or PNG from the suffix)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        params = (
            [cv2.IMWRITE_JPEG_QUALITY, quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
        )
        if not cv2.imwrite(os.fspath(tmp), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params):
            raise OSError(f"could not write image {path}")
    return path


# ------------------------------------------------------------------------------ PLY


def write_ply(
    path: str | os.PathLike[str], points: ArrayLike, colors: ArrayLike | None = None
) -> Path:
    """Write a coloured point cloud as a binary little-endian PLY file, atomically.

    Args:
        path: the output file (``.ply``).
        points: ``(N, 3)`` positions (stored as float32).
        colors: ``(N, 3)`` RGB uint8 (default: grey).

    Returns:
        ``path``.
    """
    pts = as_array(points, (3,), "points").reshape(-1, 3)
    n = len(pts)
    rgb = np.full((n, 3), 160, np.uint8) if colors is None else np.asarray(colors, np.uint8)
    if rgb.shape != (n, 3):
        raise ValueError(f"write_ply: colors must be ({n}, 3), got {rgb.shape}")
    vertex = np.empty(n, dtype=_PLY_VERTEX)
    vertex["x"], vertex["y"], vertex["z"] = pts.T
    vertex["r"], vertex["g"], vertex["b"] = rgb.T
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by egoloc\n"
        f"element vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with atomic_write(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())
    return Path(path)


def read_ply(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY file written by :func:`write_ply`.

    Returns:
        ``(points (N, 3) float32, colors (N, 3) uint8)``.

    Raises:
        InputError: a file of another layout (not binary little-endian ``x y z red green
            blue`` vertices).
    """
    blob = Path(path).read_bytes()
    end = blob.find(b"end_header\n")
    header = blob[: max(end, 0)].decode("ascii", "replace").splitlines()
    props = [line.split()[1:] for line in header if line.startswith("property")]
    expected = [["float", "x"], ["float", "y"], ["float", "z"]]
    expected += [["uchar", c] for c in ("red", "green", "blue")]
    counts = [line.split()[-1] for line in header if line.startswith("element vertex")]
    if end < 0 or header[:2] != ["ply", "format binary_little_endian 1.0"] or props != expected:
        raise InputError(path, "header", "a binary PLY of x, y, z, red, green, blue vertices")
    n = int(counts[0]) if counts else -1
    start = end + len("end_header\n")
    if n < 0 or len(blob) - start != n * _PLY_VERTEX.itemsize:
        found = (len(blob) - start) / _PLY_VERTEX.itemsize
        raise InputError(path, "element vertex", f"{n} vertices", round(found, 2))
    data = np.frombuffer(blob, dtype=_PLY_VERTEX, offset=start)
    points = np.stack([data["x"], data["y"], data["z"]], axis=1)
    return points, np.stack([data["r"], data["g"], data["b"]], axis=1)


def sphere_points(center: ArrayLike, radius: float, n: int = 400, seed: int = 0) -> np.ndarray:
    """``(n, 3)`` points filling a ball (a marker that shows in any point viewer)."""
    c = as_array(center, (3,), "center")
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return c + d * radius * rng.uniform(0, 1, (n, 1)) ** (1 / 3)


def polyline_points(vertices: ArrayLike, step: float) -> np.ndarray:
    """Points every ``step`` along a polyline ``(V, 3)`` (its vertices included): ``(M, 3)``."""
    v = as_array(vertices, (3,), "vertices").reshape(-1, 3)
    if len(v) < 2 or step <= 0:
        return v.copy()
    out = [v[:1]]
    for a, b in zip(v[:-1], v[1:], strict=True):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, k + 1)[:, None] / k))
    return np.concatenate(out)


def scene_cloud(
    points: ArrayLike,
    colors: ArrayLike | None,
    camera_centers: ArrayLike,
    *,
    target: ArrayLike | None = None,
    query_center: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The sparse scene with markers: the object (a red ball), the query camera (green) and
    the camera path (blue), sized to 1.5 % (markers) and 0.2 % (path spacing) of the scene.

    Args:
        points: ``(P, 3)`` scene points; ``colors``: ``(P, 3)`` uint8 or ``None`` (grey).
        camera_centers: ``(F, 3)`` camera centres in time order.
        target: ``(3,)`` the object, if found; ``query_center``: ``(3,)`` the query camera.

    Returns:
        ``(points (N, 3), colors (N, 3) uint8)``, the scene first, markers after.
    """
    pts = as_array(points, (3,), "points").reshape(-1, 3)
    rgb = np.full((len(pts), 3), 160, np.uint8) if colors is None else np.asarray(colors, np.uint8)
    path = as_array(camera_centers, (3,), "camera_centers").reshape(-1, 3)
    both = np.concatenate([pts, path]) if len(pts) else path
    if len(both) >= 20:
        lo, hi = np.percentile(both, [2, 98], axis=0)
    else:
        lo, hi = both.min(axis=0), both.max(axis=0)
    extent = max(float(np.linalg.norm(hi - lo)), 1e-3)
    parts, cols = [pts, polyline_points(path, 0.002 * extent)], [rgb]
    cols.append(np.tile(MARKER_COLORS["camera path"], (len(parts[1]), 1)))
    for name, where in (("query camera", query_center), ("object", target)):
        if where is not None:
            ball = sphere_points(where, 0.015 * extent)
            parts.append(ball)
            cols.append(np.tile(MARKER_COLORS[name], (len(ball), 1)))
    return np.concatenate(parts), np.concatenate(cols).astype(np.uint8)


def sparse_point_colors(
    num_points: int,
    observations: Callable[[int], tuple[np.ndarray, np.ndarray]],
    frames: Sequence[int],
    read_image: Callable[[int], np.ndarray],
    pixel_scale: tuple[float, float] = (1.0, 1.0),
) -> np.ndarray:
    """The colour of every sparse point, from the first listed frame that observes it.

    Args:
        num_points: ``P``, the number of points.
        observations: ``observations(frame) -> (pixels (M, 2), point ids (M,))`` (e.g.
            ``ClipPoses.observations``), pixels with the centre of the top-left pixel at
            ``(0.5, 0.5)``.
        frames: the frames to look in, in order of preference.
        read_image: ``read_image(frame) -> (H, W, 3)`` RGB uint8.
        pixel_scale: image pixels per observation pixel (x, y), when the images are resized.

    Returns:
        ``(P, 3)`` uint8; grey for points no listed frame observes.
    """
    colors = np.full((num_points, 3), 160, np.uint8)
    todo = np.ones(num_points, dtype=bool)
    for frame in frames:
        if not todo.any():
            break
        pixels, ids = observations(frame)
        keep = todo[ids] if len(ids) else np.zeros(0, bool)
        if not keep.any():
            continue
        image = read_image(frame)
        h, w = image.shape[:2]
        cols = np.clip((pixels[keep, 0] * pixel_scale[0]).astype(np.int64), 0, w - 1)
        rows = np.clip((pixels[keep, 1] * pixel_scale[1]).astype(np.int64), 0, h - 1)
        colors[ids[keep]] = image[rows, cols]
        todo[ids[keep]] = False
    return colors


# ------------------------------------------------------------------------------ HTML page

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;background:#f4f5f7;
color:#1d2330}
main{max-width:1180px;margin:0 auto;padding:24px}
h1{font-size:26px;margin:0 0 12px}
h2{font-size:18px;margin:28px 0 10px}
.headline{background:#fff;border-left:6px solid #2f7d4f;padding:16px 20px;font-size:21px;
line-height:1.45;border-radius:6px;box-shadow:0 1px 3px #0002}
.headline.failed{border-left-color:#b3261e}
.sub{color:#505a6b;font-size:15px;margin-top:6px}
.warn{background:#fff6d6;border:1px solid #e6c65c;border-radius:6px;padding:10px 14px;
margin:12px 0;font-size:15px}
.row{display:flex;flex-wrap:wrap;gap:16px}
figure{margin:0;background:#fff;border-radius:6px;padding:8px;box-shadow:0 1px 3px #0002}
figure img{display:block;max-width:100%;height:auto}
figcaption{font-size:13px;color:#505a6b;margin-top:6px}
.big{flex:1 1 520px}
.gallery figure{flex:0 1 260px}
table{border-collapse:collapse;background:#fff;box-shadow:0 1px 3px #0002;border-radius:6px;
font-size:14px}
td,th{padding:6px 12px;border-bottom:1px solid #e3e6eb;text-align:left;vertical-align:top}
th{background:#eef0f4}
a{color:#1f5fbf}
"""


@dataclass
class ReportPage:
    """An HTML report page; images are referred to by paths relative to the page.

    Attributes:
        title: the page title.
        headline: the answer in one or two sentences (plain text).
        subline: a smaller line under it (plain text).
        failed: draw the headline as a failure.
        warnings: plain-text notes shown in yellow boxes.
        figures: rows of ``(image path, caption)`` shown large, side by side.
        galleries: ``(heading, [(image path, caption), ...])`` grids of thumbnails.
        tables: ``(heading, [(name, value), ...])`` tables.
        links: ``(href, text)`` links to the other files of the report.
    """

    title: str
    headline: str
    subline: str = ""
    failed: bool = False
    warnings: list[str] = field(default_factory=list)
    figures: list[list[tuple[str, str]]] = field(default_factory=list)
    galleries: list[tuple[str, list[tuple[str, str]]]] = field(default_factory=list)
    tables: list[tuple[str, list[tuple[str, str]]]] = field(default_factory=list)
    links: list[tuple[str, str]] = field(default_factory=list)

    def to_html(self) -> str:
        """The page as a self-contained HTML document (styles inline, images by path)."""
        e = html.escape

        def fig(src: str, caption: str, cls: str = "") -> str:
            klass = f' class="{cls}"' if cls else ""
            return (
                f'<figure{klass}><img src="{e(src)}" alt="{e(caption)}">'
                f"<figcaption>{e(caption)}</figcaption></figure>"
            )

        out = [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            f"<title>{e(self.title)}</title><style>{_CSS}</style></head><body><main>",
            f"<h1>{e(self.title)}</h1>",
            f'<div class="headline{" failed" if self.failed else ""}">{e(self.headline)}'
            + (f'<div class="sub">{e(self.subline)}</div>' if self.subline else "")
            + "</div>",
        ]
        out += [f'<div class="warn">{e(w)}</div>' for w in self.warnings]
        for row in self.figures:
            out.append('<div class="row" style="margin-top:16px">')
            out += [fig(src, cap, "big") for src, cap in row]
            out.append("</div>")
        for heading, items in self.galleries:
            out.append(f'<h2>{e(heading)}</h2><div class="row gallery">')
            out += [fig(src, cap) for src, cap in items]
            out.append("</div>")
        for heading, rows in self.tables:
            out.append(f"<h2>{e(heading)}</h2><table>")
            out += [f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in rows]
            out.append("</table>")
        if self.links:
            out.append("<h2>Files</h2><ul>")
            out += [f'<li><a href="{e(href)}">{e(text)}</a></li>' for href, text in self.links]
            out.append("</ul>")
        out.append("</main></body></html>")
        return "\n".join(out) + "\n"

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write the page atomically; returns ``path``."""
        with atomic_write(path) as f:
            f.write(self.to_html())
        return Path(path)
