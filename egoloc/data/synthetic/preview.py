"""``egoloc show-world``: a picture of a synthetic dataset's clip.

Left, a top-down map of the room (scan frame, metres): furniture footprints, every object
(queried ones starred, look-alike distractors outlined in orange; an object that moves during
the clip has its later places dashed, arrows in order), the clip's camera path
coloured by time with viewing directions, and the reference renderings' camera centres.
Right, a few frames of the clip with the ground-truth boxes of visible objects and, last,
the depth map of one of them.

Example::

    egoloc show-world data/synth --out world.png [--clip CLIP_UID] [--frames 6]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from egoloc.data.ego4d.renderings import load_renderings  # noqa: E402
from egoloc.data.manifest import Manifest  # noqa: E402
from egoloc.data.synthetic.truth import ClipTruth, load_clip_truth, load_world  # noqa: E402
from egoloc.errors import InputError  # noqa: E402
from egoloc.utils.io import atomic_path  # noqa: E402

_KIND_COLOURS = {"table": "#b08050", "counter": "#8a8f99", "shelf": "#7a5a3a"}


def _footprint(centre: np.ndarray, size: np.ndarray, yaw: float) -> np.ndarray:
    """Corners of a yawed box's footprint, shape ``(4, 2)``."""
    c, s = np.cos(yaw), np.sin(yaw)
    half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * size[:2] / 2
    return centre[:2] + half @ np.array([[c, s], [-s, c]])


def draw_map(
    ax: plt.Axes, scene: dict, truth: ClipTruth, queried: set[int], rendering_centres: np.ndarray
) -> None:
    """The top-down map of one scene with one clip's path."""
    L, W, _ = scene["room_size"]
    ax.add_patch(Rectangle((0, 0), L, W, fill=False, lw=2.5, color="k"))
    for f in scene["furniture"]:
        x0, y0, x1, y1 = f["footprint"]
        ax.add_patch(
            Rectangle(
                (x0, y0), x1 - x0, y1 - y0, color=_KIND_COLOURS.get(f["kind"], "grey"), alpha=0.6
            )
        )
        ax.text(
            (x0 + x1) / 2, (y0 + y1) / 2, f["name"], fontsize=6, ha="center", va="center", color="k"
        )
    for o in truth.objects:
        poly = _footprint(o.centre, o.size, o.yaw)
        edge = "#ff8c00" if o.is_distractor else "k"
        face = "#ffd08a" if o.is_distractor else "#5fb85f"
        ax.add_patch(Polygon(poly, closed=True, facecolor=face, edgecolor=edge, lw=1.0, zorder=3))
        if o.object_id in queried:
            ax.plot(*o.centre[:2], marker="*", ms=13, color="red", mec="k", zorder=5)
        ax.text(
            o.centre[0], o.centre[1] + 0.12, str(o.object_id), fontsize=6, ha="center", zorder=6
        )
        for a, b in zip(o.placements[:-1], o.placements[1:], strict=True):
            poly = _footprint(b.centre, o.size, b.yaw)
            ax.add_patch(Polygon(poly, closed=True, fill=False, ls="--", lw=1.0, zorder=3))
            (xa, ya), (xb, yb) = a.centre[:2], b.centre[:2]
            ax.annotate("", (xb, yb), (xa, ya), arrowprops={"arrowstyle": "->", "lw": 0.8})
    eye = truth.T_world_cam[:, :3, 3]
    t = np.arange(len(eye))
    ax.plot(eye[:, 0], eye[:, 1], color="0.6", lw=0.8, zorder=2)
    pts = ax.scatter(eye[:, 0], eye[:, 1], c=t, cmap="viridis", s=8, zorder=4)
    step = max(1, len(eye) // 40)
    fwd = truth.T_world_cam[::step, :3, 2]
    ax.quiver(
        eye[::step, 0],
        eye[::step, 1],
        fwd[:, 0],
        fwd[:, 1],
        t[::step],
        cmap="viridis",
        scale=18,
        width=0.004,
        zorder=4,
    )
    if len(rendering_centres):
        ax.scatter(
            rendering_centres[:, 0],
            rendering_centres[:, 1],
            marker="^",
            s=22,
            color="#3070ff",
            edgecolor="k",
            lw=0.4,
            zorder=4,
        )
    handles = [
        Line2D([], [], marker="s", ls="", mfc="#5fb85f", mec="k", label="object"),
        Line2D([], [], marker="s", ls="", mfc="#ffd08a", mec="#ff8c00", label="look-alike"),
        Line2D([], [], marker="*", ls="", ms=11, color="red", mec="k", label="queried"),
        Line2D([], [], marker="s", ls="", mfc="none", mec="k", label="moved there later"),
        Line2D([], [], marker="o", ls="-", ms=4, color="#21918c", label="camera path"),
        Line2D([], [], marker="^", ls="", mfc="#3070ff", mec="k", label="reference rendering"),
    ]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=7)
    plt.colorbar(pts, ax=ax, fraction=0.035, pad=0.02, label="frame")
    ax.set_xlim(-0.3, L + 0.3)
    ax.set_ylim(-0.3, W + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, scan frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        f"{scene['scan_uid']}: {L:.1f} x {W:.1f} x {scene['room_size'][2]:.1f} m, "
        f"{len(truth.objects)} objects ({sum(o.is_distractor for o in truth.objects)} look-alikes)",
        fontsize=9,
    )


def draw_frame(
    ax: plt.Axes, image: np.ndarray, truth: ClipTruth, frame: int, queried: set[int]
) -> None:
    """One frame with the boxes of its visible objects."""
    ax.imshow(image)
    for oid, (box, frac) in truth.boxes(frame).items():
        o = truth.object(oid)
        colour = "red" if oid in queried else ("#ff8c00" if o.is_distractor else "#40ff40")
        x1, y1, x2, y2 = box
        ax.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, color=colour, lw=1.0))
        if frac >= 0.5:
            ax.text(x1, y1 - 1, f"{oid}", color=colour, fontsize=6, va="bottom")
    ax.set_title(f"frame {frame}", fontsize=8)
    ax.axis("off")


def show_world(
    root: str | os.PathLike[str],
    out: str | os.PathLike[str],
    clip_uid: str | None = None,
    n_frames: int = 6,
) -> Path:
    """Draw the picture of one clip of a synthetic dataset into a PNG.

    Args:
        root: the dataset folder (or its manifest).
        out: the PNG to write (atomically).
        clip_uid: the clip (default: the first).
        n_frames: how many frames to show.

    Returns:
        The PNG's path.
    """
    manifest = Manifest.load(root)
    world = load_world(manifest)
    clip_uid = clip_uid or next(iter(world["clips"]), None)
    if clip_uid is None or clip_uid not in world["clips"]:
        raise InputError(manifest.root, "clip", f"one of {sorted(world['clips'])}", clip_uid)
    truth = load_clip_truth(manifest, clip_uid)
    scene = world["scenes"][int(world["clips"][clip_uid]["scene_index"])]
    queried = {int(q["object_id"]) for q in world["queries"] if q["clip_uid"] == clip_uid}
    renderings = manifest.renderings.get(truth.scan_uid)
    centres = (
        np.array([c for _, c in load_renderings(renderings.list_path)])
        if renderings
        else np.zeros((0, 3))
    )

    cols = 3
    rows = -(-(n_frames + 1) // cols)
    fig = plt.figure(figsize=(7 + 3.2 * cols, max(6.5, 2.6 * rows)))
    grid = fig.add_gridspec(rows, cols + 2)
    draw_map(fig.add_subplot(grid[:, :2]), scene, truth, queried, centres)
    frames = np.linspace(0, truth.n_frames - 1, n_frames).round().astype(int)
    for i, f in enumerate(frames):
        ax = fig.add_subplot(grid[i // cols, 2 + i % cols])
        draw_frame(ax, manifest.frames.read(clip_uid, int(f)), truth, int(f), queried)
    ax = fig.add_subplot(grid[n_frames // cols, 2 + n_frames % cols])
    im = ax.imshow(truth.depth(int(frames[0])), cmap="magma")
    plt.colorbar(im, ax=ax, fraction=0.04, label="z-depth (m)")
    ax.set_title(f"depth, frame {frames[0]}", fontsize=8)
    ax.axis("off")
    fig.suptitle(
        f"clip {clip_uid} ({truth.n_frames} frames at 5 fps): green objects, orange look-alikes, "
        "red queried",
        fontsize=10,
    )
    fig.tight_layout()
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``egoloc show-world``."""
    parser.add_argument("dataset", help="synthetic dataset folder (from egoloc synth)")
    parser.add_argument("--out", required=True, help="PNG to write")
    parser.add_argument("--clip", default=None, help="clip uid (default: the first)")
    parser.add_argument("--frames", type=int, default=6, help="frames to show")


def run(args: argparse.Namespace) -> int:
    """Draw the picture and print where it is."""
    path = show_world(args.dataset, args.out, args.clip, args.frames)
    print(f"picture: {path}")
    return 0
