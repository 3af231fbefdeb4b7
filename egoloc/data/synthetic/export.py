"""Write a synthetic world as an Ego4D VQ2D/VQ3D dataset with its ground truth.

Layout of a generated dataset folder (built in a hidden folder beside ``out_dir``, manifest
last, then renamed into place, so a dataset folder is either complete or absent)::

    manifest.json                         egoloc.data.manifest.Manifest (extra: generator settings)
    vq2d.json                             VQ2D annotations (val format, every key of the real file)
    vq3d.json                             VQ3D annotations, index-aligned with vq2d.json; the first
                                          annotation of each scene's first clip (when the clip has
                                          two or more) is 2D-only: a ``{}`` placeholder
    mapping.json                          VQ3D -> VQ2D query mapping ({} for placeholders)
    vq3d_template.json                    test-style template: same nesting, no 3D boxes
    intrinsics.json                       {scan_uid: {"('W', 'H')": {f, cx, cy, k1, k2}}}
    clips/{clip_uid}/{frame:06d}.jpg      clip frames (JPEG), 5 fps frame numbers from 0
    scans/{scan_uid}/renderings/*.jpg     reference renderings of the scan (clean, clip camera)
    scans/{scan_uid}/renderings.txt       "name X Y Z" camera centres, scan frame
    ground_truth/                         what Ego4D does not give; see egoloc.data.synthetic.truth

Each scene is one scan and one video; its clips are consecutive segments of that video
(``video_frame_number = video_start_frame + 6 * frame_number``: 30 fps video, 5 fps clips).
Every random stream is seeded from ``(seed, stream, scene, clip, ...)`` explicitly, and JPEG
and zip writing are deterministic, so a seed and settings give the same bytes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import os
import shutil
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from egoloc.data.ego4d import (
    Box3D,
    ClipInfo,
    FisheyeIntrinsics,
    FrameBox,
    write_intrinsics,
    write_renderings,
)
from egoloc.data.frames import FrameSource
from egoloc.data.manifest import MANIFEST_NAME, Manifest, Renderings
from egoloc.data.synthetic.queries import Query, QueryRules, select_queries
from egoloc.data.synthetic.render import Renderer, SensorState, apply_sensor
from egoloc.data.synthetic.scene import Scene, SceneSettings, make_scene
from egoloc.data.synthetic.trajectory import FPS, FloorGrid, MotionSettings, make_trajectory
from egoloc.data.synthetic.truth import TRUTH_FORMAT
from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import look_at, scan_to_annotation
from egoloc.utils.io import settings_hash, write_json

logger = logging.getLogger("egoloc.synthetic")

FRAME_PATTERN = "{clip_uid}/{frame_number:06d}.jpg"
VIDEO_FPS = 30.0
GENERATOR = "egoloc.data.synthetic"


@dataclass(frozen=True)
class Difficulty:
    """What ``easy``, ``medium`` and ``hard`` change.

    Attributes:
        motion: walking and head-turn speeds, glances.
        shutter: exposure time in seconds (motion blur length = angular speed x shutter).
        exposure_jitter: relative amplitude of the slow exposure drift.
        noise: read noise, 8-bit levels.
        vignetting: darkening at the corners.
        k1, k2: RADIAL_FISHEYE distortion of the clip camera.
    """

    motion: MotionSettings
    shutter: float
    exposure_jitter: float
    noise: float
    vignetting: float
    k1: float
    k2: float


DIFFICULTIES: dict[str, Difficulty] = {
    "easy": Difficulty(
        MotionSettings(walk_speed=0.5, max_turn_speed=60.0, glance_rate=0.05),
        shutter=1 / 250,
        exposure_jitter=0.05,
        noise=1.0,
        vignetting=0.1,
        k1=0.02,
        k2=0.0,
    ),
    "medium": Difficulty(
        MotionSettings(walk_speed=0.7, max_turn_speed=100.0, glance_rate=0.15),
        shutter=1 / 100,
        exposure_jitter=0.15,
        noise=2.0,
        vignetting=0.2,
        k1=0.06,
        k2=0.0,
    ),
    "hard": Difficulty(
        MotionSettings(walk_speed=1.0, max_turn_speed=200.0, glance_rate=0.3, turn_gain=0.8),
        shutter=1 / 40,
        exposure_jitter=0.3,
        noise=4.0,
        vignetting=0.3,
        k1=0.3,
        k2=0.2,
    ),
}


@dataclass(frozen=True)
class WorldSettings:
    """What :func:`generate_world` makes.

    Attributes:
        scenes: number of rooms (one scan and one video each).
        clips_per_scene: clips per video.
        frames: frames per clip (5 fps).
        queries_per_clip: VQ2D query sets per clip (grouped by 3 into annotations).
        difficulty: ``"easy"``, ``"medium"`` or ``"hard"`` (:data:`DIFFICULTIES`).
        width: frame width in pixels.
        height: frame height in pixels.
        renderings_per_scan: reference renderings of each scan.
        jpeg_quality: JPEG quality of frames and renderings.
        scene: room, furniture and object ranges.
        queries: visibility thresholds of response tracks and visual crops.
    """

    scenes: int = 1
    clips_per_scene: int = 2
    frames: int = 300
    queries_per_clip: int = 6
    difficulty: str = "medium"
    width: int = 480
    height: int = 360
    renderings_per_scan: int = 36
    jpeg_quality: int = 92
    scene: SceneSettings = field(default_factory=SceneSettings)
    queries: QueryRules = field(default_factory=QueryRules)

    def __post_init__(self) -> None:
        if self.difficulty not in DIFFICULTIES:
            raise InputError(
                "settings", "difficulty", f"one of {', '.join(DIFFICULTIES)}", self.difficulty
            )
        for name in ("scenes", "clips_per_scene", "frames", "width", "height"):
            if int(getattr(self, name)) < 1:
                raise InputError("settings", name, "a positive integer", getattr(self, name))
        for name in ("queries_per_clip", "renderings_per_scan"):
            if int(getattr(self, name)) < 0:
                raise InputError("settings", name, "a non-negative integer", getattr(self, name))
        if not 1 <= self.jpeg_quality <= 100:
            raise InputError(
                "settings", "jpeg_quality", "an integer in [1, 100]", self.jpeg_quality
            )


# random streams (first entry after the seed)
_SCENE, _VIDEO, _RENDERINGS, _TRAJECTORY, _SENSOR, _NOISE, _QUERIES, _JITTER = range(8)


def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), *map(int, keys)])


def _uid(rng: np.random.Generator) -> str:
    return str(uuid.UUID(bytes=rng.bytes(16), version=4))


def world_scene(seed: int, index: int, settings: WorldSettings) -> Scene:
    """Scene ``index`` of the world of ``seed`` (as :func:`generate_world` makes it)."""
    return make_scene(_rng(seed, _SCENE, index), settings.scene)


def clip_camera(settings: WorldSettings) -> Camera:
    """The clip camera: RADIAL_FISHEYE, focal half the width, centred principal point, the
    difficulty's distortion."""
    d = DIFFICULTIES[settings.difficulty]
    w, h = settings.width, settings.height
    return Camera.radial_fisheye(0.5 * w, w / 2.0, h / 2.0, d.k1, d.k2, w, h)


class NpzWriter:
    """An ``.npz`` written one array at a time (``np.load`` reads it), deflated (fast level),
    with fixed zip timestamps so the bytes depend on the arrays only."""

    def __init__(self, path: Path) -> None:
        self._zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED)

    def add(self, name: str, array: np.ndarray) -> None:
        """Store ``array`` under ``name``."""
        buf = io.BytesIO()
        np.lib.format.write_array(buf, np.ascontiguousarray(array), allow_pickle=False)
        info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
        self._zip.writestr(info, buf.getvalue(), zipfile.ZIP_DEFLATED, compresslevel=1)

    def close(self) -> None:
        """Finish the file."""
        self._zip.close()


def _write_jpeg(path: Path, rgb: np.ndarray, quality: int) -> None:
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError(f"JPEG encoding failed for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.tobytes())  # inside the build folder: atomic by its rename


def sensor_states(
    poses: np.ndarray, camera: Camera, difficulty: Difficulty, rng: np.random.Generator
) -> list[SensorState]:
    """Per-frame camera effects: a slow exposure drift and a motion blur along the image
    motion of the principal point.

    Args:
        poses: ``T_world_cam`` per frame, shape ``(F, 4, 4)``.
        camera: the clip camera.
        difficulty: the difficulty preset.
        rng: random source of the exposure drift.

    Returns:
        One :class:`SensorState` per frame.
    """
    n = len(poses)
    drift = np.cumsum(rng.normal(0.0, 1.0, n + 20))
    drift = np.convolve(drift - drift.mean(), np.ones(9) / 9, mode="same")[10 : 10 + n]
    drift = difficulty.exposure_jitter * drift / (np.abs(drift).max() + 1e-9)
    axis = poses[:, :3, 2]  # optical axis in the world
    states = []
    for i in range(n):
        R = poses[i, :3, :3]
        a, b = max(i - 1, 0), min(i + 1, n - 1)
        # where the neighbouring frames' optical axes land in this frame: pixels per frame
        pa, pb = camera.project(axis[a] @ R), camera.project(axis[b] @ R)
        flow = (pb - pa) / max(b - a, 1)
        if not (np.all(np.isfinite(flow)) and np.hypot(*flow) < camera.width):
            flow = np.zeros(2)  # a turn too fast to track the axis: no blur estimate
        blur = flow * difficulty.shutter * FPS
        states.append(
            SensorState(
                gain=float(np.exp(drift[i])),
                blur=(float(blur[0]), float(blur[1])),
                noise=difficulty.noise,
                vignetting=difficulty.vignetting,
            )
        )
    return states


def rendering_poses(scene: Scene, count: int, rng: np.random.Generator) -> np.ndarray:
    """Reference-rendering cameras: standing spots spread over the walkable floor at head
    heights, looking at walls and furniture.

    Args:
        scene: the scene.
        count: number of renderings.
        rng: random source.

    Returns:
        ``T_world_cam``, shape ``(count, 4, 4)``.
    """
    grid = FloorGrid(scene, wall_margin=0.4, furniture_margin=0.3)
    free = np.argwhere(grid.free)
    L, W, H = scene.room_size
    poses = []
    for k in range(count):
        spot = (
            grid.centre(tuple(free[int(rng.integers(0, len(free)))]))
            if len(free)
            else scene.room_size[:2] / 2
        )
        eye = np.array([spot[0], spot[1], rng.uniform(1.3, 1.8)])
        if scene.furniture and k % 2:
            f = scene.furniture[int(rng.integers(0, len(scene.furniture)))]
            x0, y0, x1, y1 = f.footprint
            target = np.array(
                [rng.uniform(x0, x1), rng.uniform(y0, y1), f.height * rng.uniform(0.5, 1.0)]
            )
        else:
            angle = 2 * np.pi * (k + rng.uniform(-0.3, 0.3)) / max(count, 1)
            target = eye + np.array([np.cos(angle), np.sin(angle), rng.uniform(-0.5, 0.1)])
            target = np.clip(target, [0.01, 0.01, 0.3], [L - 0.01, W - 0.01, H - 0.3])
        if np.linalg.norm(target[:2] - eye[:2]) < 0.3:
            target[:2] = eye[:2] + [0.5, 0.0]
        poses.append(look_at(eye, target))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def _frame_box(
    xyxy: np.ndarray, frame: int, info: dict[str, int], settings: WorldSettings
) -> dict[str, Any]:
    x1, y1, x2, y2 = (round(float(v), 2) for v in xyxy)
    box = FrameBox(
        frame,
        x1,
        y1,
        x2,
        y2,
        settings.width,
        settings.height,
        video_frame_number=info["video_start_frame"] + int(round(frame * VIDEO_FPS / FPS)),
    )
    return box.to_ego4d()


def _box3d(centre: np.ndarray, size: np.ndarray, yaw: float) -> Box3D:
    """A box in the annotation frame: the centre rotated, yaw +90 degrees (the frames differ
    by a rotation about z)."""
    yaw_a = (yaw + np.pi / 2 + np.pi) % (2 * np.pi) - np.pi
    return Box3D(scan_to_annotation(centre), np.array([0.0, 0.0, yaw_a]), np.asarray(size, float))


class _World:
    """Accumulates the annotation files while clips are rendered."""

    def __init__(self, seed: int, settings: WorldSettings) -> None:
        self.seed, self.settings = seed, settings
        self.vq2d_videos: list[dict[str, Any]] = []
        self.vq3d_videos: list[dict[str, Any]] = []
        self.template_videos: list[dict[str, Any]] = []
        self.mapping: dict[str, dict[str, Any]] = {}
        self.truth_queries: list[dict[str, Any]] = []

    def add_video(self, video_uid: str, scan_uid: str) -> None:
        self.vq2d_videos.append({"video_uid": video_uid, "split": "val", "clips": []})
        self.vq3d_videos.append(
            {"video_uid": video_uid, "split": "val", "scan_uid": scan_uid, "clips": []}
        )
        self.template_videos.append(
            {"video_uid": video_uid, "split": "val", "scan_uid": scan_uid, "clips": []}
        )
        self.mapping[video_uid] = {}

    def add_clip(
        self,
        info: dict[str, Any],
        scene: Scene,
        queries: list[Query],
        placeholder_first: bool,
        rng: np.random.Generator,
    ) -> None:
        """Append one clip's query sets to the VQ2D, VQ3D, mapping and template files."""
        s = self.settings
        clip_uid = info["clip_uid"]
        groups = [queries[i : i + 3] for i in range(0, len(queries), 3)]
        a2, a3, at = [], [], []
        mapping: dict[str, Any] = {}
        for ai, group in enumerate(groups):
            qsets2, qsets3, qsetst = {}, {}, {}
            only_2d = placeholder_first and ai == 0 and len(groups) >= 2
            for qi, q in enumerate(group):
                qid = str(qi + 1)
                obj = scene.objects[q.object_id - 1]
                qsets2[qid] = {
                    "is_valid": True,
                    "errors": [],
                    "warnings": [],
                    "query_frame": q.query_frame,
                    "query_video_frame": info["video_start_frame"]
                    + int(round(q.query_frame * VIDEO_FPS / FPS)),
                    "response_track": [
                        _frame_box(b, int(f), info, s)
                        for f, b in zip(q.track_frames, q.track_boxes, strict=True)
                    ],
                    "object_title": obj.title,
                    "visual_crop": _frame_box(q.crop_box, q.crop_frame, info, s),
                }
                truth = {
                    "clip_uid": clip_uid,
                    "annotation_index": ai,
                    "qset_id": qid,
                    "object_id": obj.object_id,
                    "vq3d": not only_2d,
                }
                self.truth_queries.append(truth)
                if only_2d:
                    continue
                box1 = _box3d(obj.centre, obj.size, obj.yaw)
                jitter_c = obj.centre + rng.normal(0.0, 0.02, 3)
                jitter_s = obj.size * np.clip(1.0 + rng.normal(0.0, 0.08, 3), 0.7, 1.3)
                box2 = _box3d(jitter_c, jitter_s, obj.yaw + rng.normal(0.0, 0.05))
                qsets3[qid] = {
                    "object_title": obj.title,
                    "3d_annotation_1": box1.to_ego4d(),
                    "3d_annotation_2": box2.to_ego4d(),
                }
                qsetst[qid] = {}
                mapping.setdefault(str(ai), {})[qid] = {"ai": ai, "qset_id": qid}
            a2.append({"query_sets": qsets2, "warnings": []})
            if only_2d:
                a3.append({})
                at.append({})
                mapping[str(ai)] = {}
            else:
                a3.append({"query_sets": qsets3})
                at.append({"query_sets": qsetst, "annotation_uid": _uid(rng)})
        self.vq2d_videos[-1]["clips"].append({**info, "annotations": a2})
        self.vq3d_videos[-1]["clips"].append({"clip_uid": clip_uid, "annotations": a3})
        self.template_videos[-1]["clips"].append({"clip_uid": clip_uid, "annotations": at})
        self.mapping[self.vq2d_videos[-1]["video_uid"]][clip_uid] = mapping

    def write(self, root: Path) -> None:
        date = "230101"
        manifest = f"synthetic://egoloc/seed-{self.seed}"
        write_json(
            root / "vq2d.json",
            {
                "version": "1",
                "date": date,
                "description": "VQ Annotations (synthetic val)",
                "manifest": manifest,
                "videos": self.vq2d_videos,
            },
        )
        write_json(
            root / "vq3d.json",
            {
                "version": "1",
                "date": date,
                "description": "VQ3D annotations (synthetic val)",
                "manifest": manifest,
                "videos": self.vq3d_videos,
            },
        )
        write_json(
            root / "vq3d_template.json",
            {
                "version": "1.0",
                "challenge": "ego4d_vq3d_challenge",
                "date": date,
                "description": "VQ3D annotations (synthetic val, unannotated)",
                "manifest": manifest,
                "videos": self.template_videos,
            },
        )
        write_json(root / "mapping.json", self.mapping)


def _clip_info(
    clip_uid: str, source_uid: str, index: int, settings: WorldSettings
) -> dict[str, Any]:
    """The clip-level keys of a VQ2D clip (clips of a video follow each other, 10 s apart)."""
    length = settings.frames / FPS
    start = index * (length + 10.0)
    info = ClipInfo(
        clip_uid,
        "",
        fps=FPS,
        clip_start_frame=0,
        clip_end_frame=int(round(length * VIDEO_FPS)),
        clip_start_sec=0.0,
        clip_end_sec=length,
        video_start_frame=int(round(start * VIDEO_FPS)),
        video_end_frame=int(round((start + length) * VIDEO_FPS)),
        video_start_sec=start,
        video_end_sec=start + length,
        source_clip_uid=source_uid,
    )
    return {**info.to_ego4d(), "annotation_complete": True}


def _object_json(o: Any) -> dict[str, Any]:
    return {
        "object_id": o.object_id,
        "title": o.title,
        "centre": o.centre.tolist(),
        "size": o.size.tolist(),
        "yaw": o.yaw,
        "support": o.support,
        "is_distractor": o.is_distractor,
        "lookalike_of": o.lookalike_of,
        "pattern": o.pattern,
    }


def world_hash(seed: int, settings: WorldSettings) -> str:
    """Fingerprint of what :func:`generate_world` would make (seed, settings, generator)."""
    return settings_hash(GENERATOR, 1, int(seed), settings)


def generate_world(
    out_dir: str | os.PathLike[str],
    seed: int,
    settings: WorldSettings = WorldSettings(),
    overwrite: bool = False,
) -> Manifest:
    """Generate a synthetic world and write it as an Ego4D-format dataset.

    A folder already holding a world made with the same seed and settings is reused as is.

    Args:
        out_dir: the dataset folder (created; its parent must be writable).
        seed: the world's seed.
        settings: what to generate.
        overwrite: replace a folder holding something else (otherwise an error).

    Returns:
        The dataset's :class:`~egoloc.data.manifest.Manifest`.

    Raises:
        InputError: when ``out_dir`` exists with other content and ``overwrite`` is False.
    """
    out = Path(out_dir)
    key = world_hash(seed, settings)
    if (out / MANIFEST_NAME).is_file():
        existing = Manifest.load(out)
        if existing.extra.get("world_hash") == key:
            logger.info("synthetic world %s already exists (same seed and settings)", out)
            return existing
    if out.exists() and not overwrite:
        raise InputError(out, None, "a new folder (or pass overwrite) for the synthetic world")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        _generate(tmp, seed, settings, key)
        if out.exists():
            trash = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, trash)
            shutil.rmtree(trash)
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(tmp)
        raise
    return Manifest.load(out)


def _generate(root: Path, seed: int, s: WorldSettings, key: str) -> None:
    difficulty = DIFFICULTIES[s.difficulty]
    camera = clip_camera(s)
    world = _World(seed, s)
    intrinsics: dict[str, list[FisheyeIntrinsics]] = {}
    renderings: dict[str, Renderings] = {}
    truth_scenes: list[dict[str, Any]] = []
    truth_clips: dict[str, Any] = {}
    total = s.scenes * (s.clips_per_scene * s.frames + s.renderings_per_scan)
    bar = tqdm(total=total, desc="synth", unit="frame", leave=False)
    for si in range(s.scenes):
        scene = world_scene(seed, si, s)
        scan_uid = f"synth_{scene.name}_{si}"
        video_uid = _uid(_rng(seed, _VIDEO, si))
        world.add_video(video_uid, scan_uid)
        renderer = Renderer(scene, camera)
        f, cx, cy, k1, k2 = camera.params
        intrinsics[scan_uid] = [FisheyeIntrinsics(f, cx, cy, k1, k2, s.width, s.height)]

        # reference renderings of the scan
        scan_dir = root / "scans" / scan_uid
        listing = []
        for k, T in enumerate(
            rendering_poses(scene, s.renderings_per_scan, _rng(seed, _RENDERINGS, si))
        ):
            res = renderer.render(T)
            name = f"geo_{k}.jpg"
            _write_jpeg(
                scan_dir / "renderings" / name,
                apply_sensor(res.image, SensorState(), _rng(seed, 0)),
                s.jpeg_quality,
            )
            listing.append((name, T[:3, 3]))
            bar.update(1)
        if listing:
            write_renderings(scan_dir / "renderings.txt", listing)
            renderings[scan_uid] = Renderings(
                scan_dir / "renderings.txt", scan_dir / "renderings", camera.to_dict()
            )

        clip_uids = []
        for ci in range(s.clips_per_scene):
            id_rng = _rng(seed, _VIDEO, si, ci + 1)
            clip_uid, source_uid = _uid(id_rng), _uid(id_rng)
            clip_uids.append(clip_uid)
            info = _clip_info(clip_uid, source_uid, ci, s)
            poses = make_trajectory(
                scene, s.frames, _rng(seed, _TRAJECTORY, si, ci), difficulty.motion
            )
            states = sensor_states(poses, camera, difficulty, _rng(seed, _SENSOR, si, ci))
            n_obj = len(scene.objects)
            boxes = np.full((s.frames, n_obj, 4), np.nan, np.float32)
            visible = np.zeros((s.frames, n_obj), np.int32)
            unoccluded = np.zeros((s.frames, n_obj), np.int32)
            gt_dir = root / "ground_truth" / clip_uid
            gt_dir.mkdir(parents=True, exist_ok=True)
            id_dtype = np.uint8 if n_obj < 256 else np.uint16
            depth_npz, ids_npz = NpzWriter(gt_dir / "depth.npz"), NpzWriter(gt_dir / "ids.npz")
            for fi in range(s.frames):
                res = renderer.render(poses[fi])
                image = apply_sensor(res.image, states[fi], _rng(seed, _NOISE, si, ci, fi))
                name = FRAME_PATTERN.format(clip_uid=clip_uid, frame_number=fi)
                _write_jpeg(root / "clips" / name, image, s.jpeg_quality)
                depth_npz.add(f"{fi:06d}", res.depth.astype(np.float16))
                ids_npz.add(f"{fi:06d}", res.ids.astype(id_dtype))
                boxes[fi], visible[fi], unoccluded[fi] = res.boxes, res.visible, res.unoccluded
                bar.update(1)
            depth_npz.close()
            ids_npz.close()
            fractions = visible / np.maximum(unoccluded, 1)
            npz = NpzWriter(gt_dir / "frames.npz")
            npz.add("T_world_cam", poses)
            npz.add("boxes", boxes)
            npz.add("visible_fraction", fractions.astype(np.float32))
            npz.add("visible_pixels", visible)
            npz.add("unoccluded_pixels", unoccluded)
            npz.add("exposure_gain", np.array([st.gain for st in states], np.float32))
            npz.add("blur", np.array([st.blur for st in states], np.float32))
            npz.close()
            targets = [o.object_id for o in scene.objects if not o.is_distractor]
            queries = select_queries(
                targets,
                boxes,
                fractions,
                s.queries_per_clip,
                min(s.width, s.height),
                _rng(seed, _QUERIES, si, ci),
                s.queries,
            )
            if len(queries) < s.queries_per_clip:
                logger.warning(
                    "clip %s: only %d of %d queries possible",
                    clip_uid,
                    len(queries),
                    s.queries_per_clip,
                )
            world.add_clip(
                info, scene, queries, placeholder_first=ci == 0, rng=_rng(seed, _JITTER, si, ci)
            )
            truth_clips[clip_uid] = {
                "scan_uid": scan_uid,
                "video_uid": video_uid,
                "scene_index": si,
                "n_frames": s.frames,
                "frames": f"{clip_uid}/frames.npz",
                "depth": f"{clip_uid}/depth.npz",
                "ids": f"{clip_uid}/ids.npz",
            }
        truth_scenes.append(
            {
                "scene_index": si,
                "scan_uid": scan_uid,
                "video_uid": video_uid,
                "name": scene.name,
                "room_size": scene.room_size.tolist(),
                "camera": camera.to_dict(),
                "objects": [_object_json(o) for o in scene.objects],
                "furniture": [
                    {
                        "name": fu.name,
                        "kind": fu.kind,
                        "footprint": list(fu.footprint),
                        "height": fu.height,
                    }
                    for fu in scene.furniture
                ],
                "lighting": {
                    "ambient": scene.lighting.ambient,
                    "sun": scene.lighting.sun.tolist(),
                    "sun_strength": scene.lighting.sun_strength,
                    "lamp": scene.lighting.lamp.tolist(),
                    "lamp_strength": scene.lighting.lamp_strength,
                },
                "clips": clip_uids,
            }
        )
    bar.close()
    world.write(root)
    write_intrinsics(root / "intrinsics.json", intrinsics)
    write_json(
        root / "ground_truth" / "world.json",
        {
            "format": TRUTH_FORMAT,
            "version": 1,
            "seed": int(seed),
            "settings": dataclasses.asdict(s),
            "scenes": truth_scenes,
            "clips": truth_clips,
            "queries": world.truth_queries,
        },
    )
    manifest = Manifest(
        root=root,
        vq2d=root / "vq2d.json",
        frames=FrameSource(root / "clips", FRAME_PATTERN),
        split="val",
        name=f"synthetic-{seed}-{s.difficulty}",
        vq3d=root / "vq3d.json",
        mapping=root / "mapping.json",
        template=root / "vq3d_template.json",
        intrinsics=root / "intrinsics.json",
        renderings=renderings,
        ground_truth=root / "ground_truth",
        extra={
            "generator": GENERATOR,
            "seed": int(seed),
            "settings": dataclasses.asdict(s),
            "world_hash": key,
        },
    )
    manifest.write()
