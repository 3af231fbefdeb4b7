"""The top-down map of a walk: the camera path seen from above with the query camera and the
object (:func:`topdown_figure`), and figures saved atomically (:func:`save_figure`).

Top-down map (this module owns its convention): the world is seen from above along an *up*
direction, in a frame centred on the query camera whose vertical page axis is the query
camera's viewing direction flattened onto the ground (``forward``) and whose horizontal axis is
``right = forward x up`` (the camera's right, flattened). So the page shows what the wearer
had in front of them at the top, and an object to their left on the left. Without a scan the
reconstruction has no known vertical: :func:`egoloc.geometry.pose.estimate_up` estimates it
from the cameras, which holds for head-worn and hand-held cameras kept roughly upright.

Figures use matplotlib's Agg canvas (no display needed).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from numpy.typing import ArrayLike

from egoloc.geometry.pose import camera_center, estimate_up
from egoloc.utils.checks import as_array
from egoloc.utils.io import atomic_path

_UNIT_LABEL = {"metres": "m", "reconstruction": "units"}


def unit_label(units: str) -> str:
    """Short label of a unit name: ``"metres" -> "m"``, ``"reconstruction" -> "units"``."""
    return _UNIT_LABEL.get(units, units)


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
        u = as_array(up, (3,), "up")
        u = u / np.linalg.norm(u)
        forward = T[:3, 2] - (T[:3, 2] @ u) * u
        if np.linalg.norm(forward) < 1e-6:  # looking straight down or up: use the camera's -y
            forward = -T[:3, 1] if T[:3, 2] @ u < 0 else T[:3, 1]
            forward = forward - (forward @ u) * u
        forward = forward / np.linalg.norm(forward)
        return cls(T[:3, 3].copy(), np.cross(forward, u), forward, u)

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
    clusters: ArrayLike | None = None,
    cluster_support: ArrayLike | None = None,
    up: ArrayLike | None = None,
    units: str = "reconstruction",
    title: str = "Top-down map",
) -> Figure:
    """The camera path seen from above, with the query camera and the object.

    Artists carry labels: ``"scene points"``, ``"camera path"``, ``"start"``,
    ``"query camera"``, ``"candidate clusters"``, ``"response views"``, ``"object"``,
    ``"truth"``.

    Args:
        T_world_cam: poses of the posed frames in time order, shape ``(F, 4, 4)``.
        query_pose: the query camera's pose ``(4, 4)`` (default: the last pose).
        target: ``(3,)`` the object's world position, if found.
        response_points: ``(N, 3)`` the per-view points that were fused into ``target``.
        truth: ``(3,)`` the true position, when known (synthetic world, annotations).
        points: ``(P, 3)`` sparse scene points, drawn faintly.
        clusters: ``(H, 3)`` the clip-level decision's candidate clusters (hypotheses),
            circles sized by ``cluster_support (H,)``.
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
        ax.scatter(cloud[:, 0], cloud[:, 1], s=1.5, c="0.6", alpha=0.35, lw=0, label="scene points")
    path = frame.project(camera_center(T))
    if len(path) > 1:
        segments = np.stack([path[:-1], path[1:]], axis=1)
        # matplotlib takes an (N, 2, 2) array of segments; its stubs ask for a sequence.
        lines = LineCollection(segments, cmap="viridis", lw=2.0, label="camera path")  # type: ignore[arg-type]
        lines.set_array(np.linspace(0, 1, len(segments)))
        ax.add_collection(lines)
    ax.plot(*path[0], "o", color="tab:purple", ms=6, label="start")
    parts = [path, np.zeros((1, 2))]
    ax.plot(0, 0, "^", color="tab:green", ms=11, label="query camera")
    if clusters is not None and len(np.asarray(clusters)):
        cp = frame.project(as_array(clusters, (3,), "clusters").reshape(-1, 3))
        support = np.ones(len(cp)) if cluster_support is None else np.asarray(cluster_support)
        size = 40 + 260 * support / max(float(support.max()), 1e-12)
        ax.scatter(
            cp[:, 0], cp[:, 1], s=size, facecolor="none", edgecolor="tab:blue", lw=1.2,
            label="candidate clusters",
        )  # fmt: skip
        parts.append(cp)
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
            (xy[0] / 2, xy[1] / 2),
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
