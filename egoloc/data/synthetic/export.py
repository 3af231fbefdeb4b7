"""Write a synthetic world as an Ego4D VQ2D/VQ3D dataset with its ground truth.

Layout of a generated dataset folder (built in a hidden folder beside ``out_dir``, manifest
last, then renamed into place, so a dataset folder is either complete or absent)::

    manifest.json                         egoloc.data.manifest.Manifest (extra: generator settings)
    vq2d.json, vq3d.json, mapping.json,   the annotation files (egoloc.data.synthetic.annotations)
    vq3d_template.json
    intrinsics.json                       {scan_uid: {"('W', 'H')": {f, cx, cy, k1, k2}}}
    clips/{clip_uid}/{frame:06d}.jpg      clip frames (JPEG), 5 fps frame numbers from 0
    scans/{scan_uid}/renderings/*.jpg     reference renderings of the scan (clean, clip camera)
    scans/{scan_uid}/renderings.txt       "name X Y Z" camera centres, scan frame
    ground_truth/                         what Ego4D does not give; see egoloc.data.synthetic.truth

Each scene is one scan and one video; its clips are consecutive segments of that video.
Every random stream is seeded from ``(seed, stream, scene, clip, ...)`` explicitly, and JPEG
and zip writing are deterministic, so a seed and settings give the same bytes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from egoloc.data.ego4d.intrinsics import FisheyeIntrinsics, write_intrinsics
from egoloc.data.ego4d.records import ClipInfo
from egoloc.data.ego4d.renderings import write_renderings
from egoloc.data.frames import FrameSource
from egoloc.data.manifest import MANIFEST_NAME, Manifest, Renderings
from egoloc.data.synthetic.annotations import SPLIT, WorldAnnotations, clip_info, random_uid
from egoloc.data.synthetic.cameras import clip_camera, rendering_poses, sensor_states
from egoloc.data.synthetic.moves import (
    MovePlan,
    Placement,
    clip_placements,
    interleave,
    moved_queries,
    plan_moves,
)
from egoloc.data.synthetic.queries import select_queries
from egoloc.data.synthetic.render import Renderer, SensorState, apply_sensor
from egoloc.data.synthetic.scene import Scene, make_scene
from egoloc.data.synthetic.settings import DIFFICULTIES, WorldSettings
from egoloc.data.synthetic.trajectory import make_trajectory
from egoloc.data.synthetic.truth import (
    NpzWriter,
    placements_truth,
    scene_truth,
    write_clip_frames,
    write_world,
)
from egoloc.errors import InputError
from egoloc.utils.io import settings_hash

logger = logging.getLogger("egoloc.synthetic")

FRAME_PATTERN = "{clip_uid}/{frame_number:06d}.jpg"
GENERATOR = "egoloc.data.synthetic"

_DEFAULT_SETTINGS = WorldSettings()

# random streams (first entry after the seed)
_SCENE, _VIDEO, _RENDERINGS, _TRAJECTORY, _SENSOR, _NOISE, _QUERIES, _JITTER, _MOVES = range(9)


def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), *map(int, keys)])


def world_scene(seed: int, index: int, settings: WorldSettings) -> Scene:
    """Scene ``index`` of the world of ``seed`` (as :func:`generate_world` makes it)."""
    return make_scene(_rng(seed, _SCENE, index), settings.scene)


def world_hash(seed: int, settings: WorldSettings) -> str:
    """Fingerprint of what :func:`generate_world` would make (seed, settings, generator); a
    world whose objects move (its difficulty's ``moved_fraction``) also hashes that, so no
    world made before objects moved is taken for it."""
    moved = DIFFICULTIES[settings.difficulty].moved_fraction
    extra = [{"moved_fraction": moved}] if moved else []
    return settings_hash(GENERATOR, 1, int(seed), settings, *extra)


def generate_world(
    out_dir: str | os.PathLike[str],
    seed: int,
    settings: WorldSettings = _DEFAULT_SETTINGS,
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


def _write_jpeg(path: Path, rgb: np.ndarray, quality: int) -> None:
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError(f"JPEG encoding failed for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.tobytes())  # inside the build folder: atomic by its rename


class _Generation:
    """One run of :func:`generate_world` into ``root``: the scenes rendered one after the
    other, the files written as they come (annotations, intrinsics and truth at the end)."""

    def __init__(self, root: Path, seed: int, settings: WorldSettings) -> None:
        self.root, self.seed, self.settings = root, seed, settings
        self.difficulty = DIFFICULTIES[settings.difficulty]
        self.camera = clip_camera(settings)
        self.annotations = WorldAnnotations(seed, settings)
        self.intrinsics: dict[str, list[FisheyeIntrinsics]] = {}
        self.renderings: dict[str, Renderings] = {}
        self.truth_scenes: list[dict[str, Any]] = []
        self.truth_clips: dict[str, Any] = {}
        s = settings
        total = s.scenes * (s.clips_per_scene * s.frames + s.renderings_per_scan)
        self.bar = tqdm(total=total, desc="synth", unit="frame", leave=False)

    def scene(self, si: int) -> None:
        """Render scene ``si``: its scan's renderings, then its clips."""
        s, seed = self.settings, self.seed
        scene = world_scene(seed, si, s)
        scan_uid = f"synth_{scene.name}_{si}"
        video_uid = random_uid(_rng(seed, _VIDEO, si))
        renderer = Renderer(scene, self.camera)
        f, cx, cy, k1, k2 = self.camera.params
        self.intrinsics[scan_uid] = [FisheyeIntrinsics(f, cx, cy, k1, k2, s.width, s.height)]
        self._renderings(scene, renderer, si, scan_uid)
        clip_uids = []
        for ci in range(s.clips_per_scene):
            id_rng = _rng(seed, _VIDEO, si, ci + 1)
            clip_uid, source_uid = random_uid(id_rng), random_uid(id_rng)
            clip_uids.append(clip_uid)
            info = clip_info(clip_uid, video_uid, source_uid, ci, s)
            self._clip(scene, renderer, si, ci, info, scan_uid)
        self.truth_scenes.append(
            scene_truth(scene, si, scan_uid, video_uid, self.camera, clip_uids)
        )

    def _renderings(self, scene: Scene, renderer: Renderer, si: int, scan_uid: str) -> None:
        """The scan's reference renderings and their ``renderings.txt``."""
        s, seed = self.settings, self.seed
        scan_dir = self.root / "scans" / scan_uid
        listing = []
        poses = rendering_poses(scene, s.renderings_per_scan, _rng(seed, _RENDERINGS, si))
        for k, T in enumerate(poses):
            res = renderer.render(T)
            name = f"geo_{k}.jpg"
            _write_jpeg(
                scan_dir / "renderings" / name,
                apply_sensor(res.image, SensorState(), _rng(seed, 0)),
                s.jpeg_quality,
            )
            listing.append((name, T[:3, 3]))
            self.bar.update(1)
        if listing:
            write_renderings(scan_dir / "renderings.txt", listing)
            self.renderings[scan_uid] = Renderings(
                scan_dir / "renderings.txt", scan_dir / "renderings", self.camera.to_dict()
            )

    def _clip(
        self, scene: Scene, renderer: Renderer, si: int, ci: int, info: ClipInfo, scan_uid: str
    ) -> None:
        """Clip ``ci`` of the scene: its moves, frames and ground truth, then its queries."""
        s, seed, clip_uid = self.settings, self.seed, info.clip_uid
        poses = make_trajectory(
            scene, s.frames, _rng(seed, _TRAJECTORY, si, ci), self.difficulty.motion
        )
        n_moved = int(round(self.difficulty.moved_fraction * s.queries_per_clip))
        plans = plan_moves(
            scene, poses, self.camera, n_moved, _rng(seed, _MOVES, si, ci, 0), s.queries
        )
        placements = clip_placements(scene, s.frames, plans)
        gt_dir = self.root / "ground_truth" / clip_uid
        gt_dir.mkdir(parents=True, exist_ok=True)
        boxes, fractions = self._frames(renderer, poses, plans, si, ci, clip_uid, gt_dir)
        side = min(s.width, s.height)
        moves_rng = _rng(seed, _MOVES, si, ci, 1)
        moved = moved_queries(plans, boxes, fractions, side, moves_rng, s.queries)
        carried = {p.object_id for p in plans}
        targets = [
            o.object_id for o in scene.objects if not o.is_distractor and o.object_id not in carried
        ]
        queries = select_queries(
            targets,
            boxes,
            fractions,
            s.queries_per_clip - len(moved),
            side,
            _rng(seed, _QUERIES, si, ci),
            s.queries,
        )
        queries = interleave(moved, queries, moves_rng)
        if len(queries) < s.queries_per_clip:
            logger.warning(
                "clip %s: only %d of %d queries possible",
                clip_uid,
                len(queries),
                s.queries_per_clip,
            )
        self.annotations.add_clip(
            info,
            scan_uid,
            scene,
            queries,
            placements,
            placeholder_first=ci == 0,
            rng=_rng(seed, _JITTER, si, ci),
        )
        self.truth_clips[clip_uid] = {
            "scan_uid": scan_uid,
            "video_uid": info.video_uid,
            "scene_index": si,
            "n_frames": s.frames,
            "frames": f"{clip_uid}/frames.npz",
            "depth": f"{clip_uid}/depth.npz",
            "ids": f"{clip_uid}/ids.npz",
        }
        if self.difficulty.moved_fraction:
            self.truth_clips[clip_uid]["placements"] = placements_truth(placements)

    def _frames(
        self,
        renderer: Renderer,
        poses: np.ndarray,
        plans: list[MovePlan],
        si: int,
        ci: int,
        clip_uid: str,
        gt_dir: Path,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render a clip's frames with its objects where they are at each frame, write them,
        their depth and id maps and ``frames.npz``; return the boxes ``(F, N, 4)`` and visible
        fractions ``(F, N)``."""
        s, seed = self.settings, self.seed
        states = sensor_states(poses, self.camera, self.difficulty, _rng(seed, _SENSOR, si, ci))
        moves: dict[int, list[tuple[int, Placement]]] = {}
        for plan in plans:
            for p in plan.placements[1:]:
                moves.setdefault(p.start, []).append((plan.object_id, p))
        n_obj = len(renderer.scene.objects)
        boxes = np.full((s.frames, n_obj, 4), np.nan, np.float32)
        visible = np.zeros((s.frames, n_obj), np.int32)
        unoccluded = np.zeros((s.frames, n_obj), np.int32)
        id_dtype = np.uint8 if n_obj < 256 else np.uint16
        depth_npz, ids_npz = NpzWriter(gt_dir / "depth.npz"), NpzWriter(gt_dir / "ids.npz")
        for fi in range(s.frames):
            for oid, p in moves.get(fi, ()):
                renderer.place(oid, p.centre, p.yaw)
            res = renderer.render(poses[fi])
            image = apply_sensor(res.image, states[fi], _rng(seed, _NOISE, si, ci, fi))
            name = FRAME_PATTERN.format(clip_uid=clip_uid, frame_number=fi)
            _write_jpeg(self.root / "clips" / name, image, s.jpeg_quality)
            depth_npz.add(f"{fi:06d}", res.depth.astype(np.float16))
            ids_npz.add(f"{fi:06d}", res.ids.astype(id_dtype))
            boxes[fi], visible[fi], unoccluded[fi] = res.boxes, res.visible, res.unoccluded
            self.bar.update(1)
        depth_npz.close()
        ids_npz.close()
        for plan in plans:  # the next clip starts with the scan's layout
            first = plan.placements[0]
            renderer.place(plan.object_id, first.centre, first.yaw)
        fractions = visible / np.maximum(unoccluded, 1)
        write_clip_frames(
            gt_dir,
            {
                "T_world_cam": poses,
                "boxes": boxes,
                "visible_fraction": fractions.astype(np.float32),
                "visible_pixels": visible,
                "unoccluded_pixels": unoccluded,
                "exposure_gain": np.array([st.gain for st in states], np.float32),
                "blur": np.array([st.blur for st in states], np.float32),
            },
        )
        return boxes, fractions

    def finish(self, key: str) -> None:
        """Write the annotation files, the intrinsics, the ground truth, the manifest last."""
        self.bar.close()
        root, s, seed = self.root, self.settings, int(self.seed)
        self.annotations.write(root)
        write_intrinsics(root / "intrinsics.json", self.intrinsics)
        settings = dataclasses.asdict(s)
        write_world(
            root / "ground_truth",
            seed,
            settings,
            self.truth_scenes,
            self.truth_clips,
            self.annotations.truth_queries,
        )
        manifest = Manifest(
            root=root,
            vq2d=root / "vq2d.json",
            frames=FrameSource(root / "clips", FRAME_PATTERN),
            split=SPLIT,
            name=f"synthetic-{seed}-{s.difficulty}",
            vq3d=root / "vq3d.json",
            mapping=root / "mapping.json",
            template=root / "vq3d_template.json",
            intrinsics=root / "intrinsics.json",
            renderings=self.renderings,
            ground_truth=root / "ground_truth",
            extra={"generator": GENERATOR, "seed": seed, "settings": settings, "world_hash": key},
        )
        manifest.write()


def _generate(root: Path, seed: int, settings: WorldSettings, key: str) -> None:
    generation = _Generation(root, seed, settings)
    for si in range(settings.scenes):
        generation.scene(si)
    generation.finish(key)
