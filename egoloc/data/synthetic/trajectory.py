"""Egocentric camera paths through a :class:`~egoloc.data.synthetic.scene.Scene`.

A wearer walks between *places* (standing spots in front of tables, counters, shelves and
floor objects, plus a few spots for looking around), pauses there looking down at the
objects, and revisits places, so objects are seen several times. Walking follows shortest
paths on an occupancy grid of the floor (walls and furniture inflated by a margin), so the
camera never enters furniture. The head is a yaw/pitch controller that turns towards a gaze
target at a bounded angular speed (fast head turns are glances at something aside), with
head bob and a little roll while walking. One pose per frame at the clip rate (5 fps, like
Ego4D clips); poses are ``T_world_cam`` (:mod:`egoloc.geometry.pose`).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from egoloc.data.synthetic.scene import Scene
from egoloc.geometry.pose import look_at, rotation_about_axis

FPS = 5.0
"""Clip frame rate (Ego4D clips are 5 fps)."""

_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class MotionSettings:
    """How the wearer moves.

    Attributes:
        walk_speed: walking speed in m/s.
        max_turn_speed: fastest head turn in degrees per second.
        turn_gain: share of the remaining angle turned per frame (before the speed cap).
        glance_rate: glances aside per second while walking.
        dwell_frames: range of frames spent at a place.
        gaze_frames: range of frames spent on one gaze target while dwelling.
        eye_height: range of the wearer's eye height in metres.
        bob: vertical head bob amplitude in metres.
    """

    walk_speed: float = 0.7
    max_turn_speed: float = 90.0
    turn_gain: float = 0.6
    glance_rate: float = 0.15
    dwell_frames: tuple[int, int] = (8, 18)
    gaze_frames: tuple[int, int] = (2, 5)
    eye_height: tuple[float, float] = (1.5, 1.7)
    bob: float = 0.02


@dataclass(frozen=True)
class Place:
    """Where the wearer stops: a standing spot and what is looked at from it.

    Attributes:
        spot: floor position, shape ``(2,)``.
        targets: gaze points, shape ``(K, 3)``.
        name: what the place is for (furniture name, ``"floor"`` or ``"view"``).
    """

    spot: np.ndarray
    targets: np.ndarray
    name: str


class FloorGrid:
    """Walkable cells of the floor.

    Args:
        scene: the scene.
        cell: cell size in metres.
        wall_margin: closest distance of the eye to a wall.
        furniture_margin: closest distance to a furniture footprint or floor object.
    """

    def __init__(
        self,
        scene: Scene,
        cell: float = 0.1,
        wall_margin: float = 0.45,
        furniture_margin: float = 0.4,
    ) -> None:
        L, W = float(scene.room_size[0]), float(scene.room_size[1])
        self.cell = cell
        nx, ny = int(L / cell), int(W / cell)
        xs = (np.arange(nx) + 0.5) * cell
        ys = (np.arange(ny) + 0.5) * cell
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        free = (X > wall_margin) & (X < L - wall_margin) & (Y > wall_margin) & (Y < W - wall_margin)
        rects = [f.footprint for f in scene.furniture]
        rects += [
            (o.centre[0] - r, o.centre[1] - r, o.centre[0] + r, o.centre[1] + r)
            for o in scene.objects
            if o.support == "floor"
            for r in [float(np.hypot(o.size[0], o.size[1]) / 2)]
        ]
        for x0, y0, x1, y1 in rects:
            m = furniture_margin
            free &= ~((X > x0 - m) & (X < x1 + m) & (Y > y0 - m) & (Y < y1 + m))
        self.free = self._largest_component(free)

    @staticmethod
    def _largest_component(free: np.ndarray) -> np.ndarray:
        labels, n = ndimage.label(free)
        if n == 0:
            return free
        sizes = np.bincount(labels.ravel())[1:]
        return labels == 1 + int(np.argmax(sizes))

    def cell_of(self, p: np.ndarray) -> tuple[int, int]:
        """Grid index of a floor point ``(2,)``, clipped to the grid."""
        i = int(np.clip(p[0] // self.cell, 0, self.free.shape[0] - 1))
        j = int(np.clip(p[1] // self.cell, 0, self.free.shape[1] - 1))
        return i, j

    def is_free(self, p: np.ndarray) -> bool:
        """Whether a floor point ``(2,)`` is walkable."""
        return bool(self.free[self.cell_of(p)])

    def centre(self, ij: tuple[int, int]) -> np.ndarray:
        """Floor point of a cell's centre, shape ``(2,)``."""
        return (np.array(ij, float) + 0.5) * self.cell

    def line_free(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the straight walk from ``a`` to ``b`` (floor points) stays walkable."""
        n = max(2, int(np.linalg.norm(b - a) / (self.cell / 2)) + 1)
        return all(self.is_free(a + s * (b - a)) for s in np.linspace(0.0, 1.0, n))

    def path(self, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        """Shortest walkable polyline from ``a`` to ``b`` (A* over 8-connected cells, then
        shortcut by line of sight), shape ``(K, 2)``; None when unreachable."""
        start, goal = self.cell_of(a), self.cell_of(b)
        if not (self.free[start] and self.free[goal]):
            return None
        steps = [
            (di, dj, float(np.hypot(di, dj))) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj
        ]
        best = {start: 0.0}
        parent: dict[tuple[int, int], tuple[int, int]] = {}
        heap = [(0.0, start)]
        nx, ny = self.free.shape
        while heap:
            _, cur = heapq.heappop(heap)
            if cur == goal:
                break
            for di, dj, cost in steps:
                nb = (cur[0] + di, cur[1] + dj)
                if not (0 <= nb[0] < nx and 0 <= nb[1] < ny) or not self.free[nb]:
                    continue
                g = best[cur] + cost
                if g < best.get(nb, np.inf):
                    best[nb] = g
                    parent[nb] = cur
                    heapq.heappush(
                        heap, (g + float(np.hypot(goal[0] - nb[0], goal[1] - nb[1])), nb)
                    )
        if goal not in best:
            return None
        cells = [goal]
        while cells[-1] != start:
            cells.append(parent[cells[-1]])
        pts = [a] + [self.centre(c) for c in reversed(cells[1:-1])] + [b]
        out = [pts[0]]
        k = 0
        while k < len(pts) - 1:
            far = len(pts) - 1
            while far > k + 1 and not self.line_free(pts[k], pts[far]):
                far -= 1
            out.append(pts[far])
            k = far
        return np.array(out)


def find_places(scene: Scene, grid: FloorGrid, rng: np.random.Generator) -> list[Place]:
    """Standing spots in front of every usable surface and floor object, plus a few spots
    in the open for looking around.

    Args:
        scene: the scene.
        grid: its walkable floor.
        rng: random source (for the looking-around spots and surface gaze points).

    Returns:
        Reachable places (each spot on a free cell).
    """
    places: list[Place] = []
    by_support: dict[str, list[np.ndarray]] = {}
    for o in scene.objects:
        by_support.setdefault(o.support, []).append(o.centre)
    for f in scene.furniture:
        x0, y0, x1, y1 = f.footprint
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        top = f.surfaces[0] if f.surfaces else None
        for out in top.approach if top is not None else []:
            half = abs(out[0]) * (x1 - x0) / 2 + abs(out[1]) * (y1 - y0) / 2
            along = np.array([-out[1], out[0]])
            extent = abs(along[0]) * (x1 - x0) / 2 + abs(along[1]) * (y1 - y0) / 2
            for offset in (0.0, -0.5, 0.5):
                spot = centre + out * (half + 0.5) + along * offset * extent
                if grid.is_free(spot):
                    break
            else:
                continue
            pts = [np.asarray(c) for c in by_support.get(f.name, [])]
            for s in f.surfaces:
                px = rng.uniform(s.rect[0], s.rect[2])
                py = rng.uniform(s.rect[1], s.rect[3])
                pts.append(np.array([px, py, s.z]))
            places.append(Place(spot, np.array(pts), f.name))
    for o in scene.objects:
        if o.support != "floor":
            continue
        for angle in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            spot = o.centre[:2] + 0.9 * np.array([np.cos(angle), np.sin(angle)])
            if grid.is_free(spot):
                places.append(Place(spot, o.centre[None], "floor"))
                break
    free = np.argwhere(grid.free)
    L, W, H = scene.room_size
    for _ in range(2):
        if not len(free):
            break
        spot = grid.centre(tuple(free[int(rng.integers(0, len(free)))]))
        walls = np.array(
            [
                [0.0, W * rng.uniform(0.2, 0.8)],
                [L, W * rng.uniform(0.2, 0.8)],
                [L * rng.uniform(0.2, 0.8), 0.0],
                [L * rng.uniform(0.2, 0.8), W],
            ]
        )
        targets = np.concatenate([walls, np.full((4, 1), H * rng.uniform(0.4, 0.6))], axis=1)
        places.append(Place(spot, targets, "view"))
    return places


def _yaw_pitch(direction: np.ndarray) -> tuple[float, float]:
    return float(np.arctan2(direction[1], direction[0])), float(
        np.arctan2(direction[2], np.hypot(direction[0], direction[1]))
    )


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


class _Head:
    """Yaw/pitch head controller with a bounded angular speed."""

    def __init__(self, yaw: float, pitch: float, max_step: float, gain: float) -> None:
        self.yaw, self.pitch = yaw, pitch
        self.max_step, self.gain = max_step, gain

    def turn_to(self, eye: np.ndarray, target: np.ndarray) -> None:
        ty, tp = _yaw_pitch(target - eye)
        tp = float(np.clip(tp, np.radians(-70), np.radians(25)))
        dy, dp = _wrap(ty - self.yaw), tp - self.pitch
        step = np.array([dy, dp]) * self.gain
        norm = float(np.hypot(*step))
        if norm > self.max_step:
            step *= self.max_step / norm
        self.yaw = _wrap(self.yaw + step[0])
        self.pitch += float(step[1])

    def pose(self, eye: np.ndarray, roll_deg: float) -> np.ndarray:
        cp = np.cos(self.pitch)
        forward = np.array([cp * np.cos(self.yaw), cp * np.sin(self.yaw), np.sin(self.pitch)])
        T = look_at(eye, eye + forward, _UP)
        T[:3, :3] = T[:3, :3] @ rotation_about_axis((0.0, 0.0, 1.0), roll_deg)
        return T


def make_trajectory(
    scene: Scene, n_frames: int, rng: np.random.Generator, motion: MotionSettings = MotionSettings()
) -> np.ndarray:
    """An egocentric walk through the scene.

    Args:
        scene: the scene.
        n_frames: number of frames (at :data:`FPS`).
        rng: random source.
        motion: how the wearer moves.

    Returns:
        ``T_world_cam`` per frame, shape ``(n_frames, 4, 4)``.

    Raises:
        ValueError: when the scene has no reachable place.
    """
    grid = FloorGrid(scene)
    places = find_places(scene, grid, rng)
    if not places:
        raise ValueError("make_trajectory: the scene has no reachable place")
    dt = 1.0 / FPS
    eye_h = rng.uniform(*motion.eye_height)
    current = int(rng.integers(0, len(places)))
    pos = places[current].spot.copy()
    first = places[current].targets[0]
    head = _Head(
        *_yaw_pitch(first - np.append(pos, eye_h)),
        np.radians(motion.max_turn_speed) * dt,
        motion.turn_gain,
    )
    poses: list[np.ndarray] = []
    phase = rng.uniform(0, 2 * np.pi)
    visits = np.zeros(len(places), int)

    def emit(eye: np.ndarray, target: np.ndarray, roll: float) -> None:
        head.turn_to(eye, target)
        poses.append(head.pose(eye, roll))

    def dwell(place: Place) -> None:
        n = int(rng.integers(motion.dwell_frames[0], motion.dwell_frames[1] + 1))
        order = rng.permutation(len(place.targets))
        k = 0
        while n > 0 and len(poses) < n_frames:
            target = place.targets[order[k % len(order)]]
            for _ in range(int(rng.integers(motion.gaze_frames[0], motion.gaze_frames[1] + 1))):
                if n <= 0 or len(poses) >= n_frames:
                    break
                sway = rng.normal(0.0, 0.01, 3)
                emit(np.append(pos, eye_h) + sway, target, float(rng.normal(0.0, 0.7)))
                n -= 1
            k += 1

    dwell(places[current])
    visits[current] += 1
    while len(poses) < n_frames:
        # next place: prefer unvisited ones, sometimes go back to a visited one
        candidates = [i for i in range(len(places)) if i != current] or [current]
        unvisited = [i for i in candidates if visits[i] == 0]
        if unvisited and rng.random() > 0.3:
            nxt = int(rng.choice(unvisited))
        else:
            weights = 1.0 / (1.0 + visits[candidates])
            nxt = int(rng.choice(candidates, p=weights / weights.sum()))
        path = grid.path(pos, places[nxt].spot)
        if path is None:
            visits[nxt] += 1
            continue
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        total = float(seg.sum())
        n_walk = max(1, int(np.ceil(total / (motion.walk_speed * dt))))
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        glance_left = 0
        glance_target: np.ndarray | None = None
        for k in range(1, n_walk + 1):
            if len(poses) >= n_frames:
                break
            s = total * (0.5 - 0.5 * np.cos(np.pi * k / n_walk))  # ease in and out
            pos = np.array([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])])
            ahead = min(total, s + 1.5)
            look = np.array([np.interp(ahead, cum, path[:, 0]), np.interp(ahead, cum, path[:, 1])])
            if np.linalg.norm(look - pos) < 0.3:
                look = places[nxt].targets[0][:2]
            phase += 2 * np.pi * 1.8 * dt * 0.5 + rng.normal(0.0, 0.3)
            eye = np.array([pos[0], pos[1], eye_h + motion.bob * np.sin(phase)])
            if glance_left == 0 and rng.random() < motion.glance_rate * dt:
                glance_left = int(rng.integers(2, 5))
                pick = places[int(rng.integers(0, len(places)))]
                glance_target = pick.targets[int(rng.integers(0, len(pick.targets)))]
            if glance_left > 0:
                assert glance_target is not None  # set with glance_left
                target = glance_target
                glance_left -= 1
            else:
                target = np.array([look[0], look[1], eye_h - 0.5])
            emit(eye, target, 1.5 * np.sin(phase / 2))
        current = nxt
        visits[current] += 1
        dwell(places[current])
    return np.stack(poses[:n_frames])
