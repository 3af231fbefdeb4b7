"""The cameras of a synthetic world: the clip camera's model, its per-frame sensor effects
along a trajectory, and the viewpoints of a scan's reference renderings."""

from __future__ import annotations

import numpy as np

from egoloc.data.synthetic.render import SensorState
from egoloc.data.synthetic.scene import Scene
from egoloc.data.synthetic.settings import DIFFICULTIES, Difficulty, WorldSettings
from egoloc.data.synthetic.trajectory import FPS, FloorGrid
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import look_at


def clip_camera(settings: WorldSettings) -> Camera:
    """The clip camera: RADIAL_FISHEYE, focal half the width, centred principal point, the
    difficulty's distortion."""
    d = DIFFICULTIES[settings.difficulty]
    w, h = settings.width, settings.height
    return Camera.radial_fisheye(0.5 * w, w / 2.0, h / 2.0, d.k1, d.k2, w, h)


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
