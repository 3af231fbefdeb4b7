"""Objects that move: the wearer carries some queried objects elsewhere during a clip.

"Where did I leave it?" is about things that get carried around. In a world whose difficulty
has a ``moved_fraction`` (:mod:`~egoloc.data.synthetic.settings`), that share of each clip's
queries asks for an object that rests at three places in turn (:class:`MovePlan`):

1. its place in the scan (the scene's), where the clip sees it first;
2. a second place, from a frame before its response track: the response track is the
   object's last visible run there before the query frame, and the VQ3D answer is this place;
3. a third place, from a frame after the query frame, where the visual crop shows it, so
   neither the crop's frame nor the older sighting gives the answer.

The other objects stay where the scan has them. Each clip starts with every object at its
place in the scan. New places are resting poses like the scene's own
(:func:`~egoloc.data.synthetic.scene.resting_pose`: on a surface that suits the object, clear
of furniture, of every object's place in the scan and of the other moves' places), at least
:data:`MIN_SHIFT` from the object's other places; a floor place also keeps clear of the
wearer's path. An object moves at a frame ``m`` where, at both its old and its new place, its
box is outside the camera's view in frames ``m - 1`` and ``m`` (the renderer's own view test,
so no rendered frame shows the move).

Moves are planned before the clip is rendered, on a rendering of the clip at a lower
resolution with the objects where the scan has them, into which each candidate place is
probed (:meth:`~egoloc.data.synthetic.render.Renderer.probe`). The queries of moved objects
are then drawn from the clip's final rendering (:func:`moved_queries`), so they follow the
rules of :mod:`~egoloc.data.synthetic.queries` exactly; a plan the final rendering does not
bear out gives no query (its object still moves).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egoloc.data.synthetic.queries import (
    Query,
    QueryRules,
    candidate_queries,
    crop_mask,
    draw_query,
    visible_mask,
)
from egoloc.data.synthetic.render import Renderer, edge_points
from egoloc.data.synthetic.scene import OBJECT_CATEGORIES, Box, Scene, SceneObject, resting_pose
from egoloc.geometry.camera import Camera

MIN_SHIFT = 1.0
"""Least distance in metres between the centres of an object's places."""

CANDIDATES = 8
"""Candidate places drawn per object."""

PROBE_SCALE = 2
"""The planning rendering is this many times smaller than the clip's frames, each side."""

SURE_FRAMES = 3
"""A plan wants the second place seen in this many frames before the second move, and the
third place good for a visual crop in this many frames after it (the planning rendering's
estimates are rough)."""

FLOOR_MARGIN = 0.4
"""Least distance of a floor place's footprint to the camera's path (the walker's margin to
furniture and floor objects)."""


@dataclass(frozen=True, eq=False)
class Placement:
    """Where an object rests during frames ``[start, stop)`` of a clip.

    Attributes:
        start: first frame.
        stop: frame after the last.
        centre: box centre in the scan frame, shape ``(3,)``.
        yaw: rotation about +z, radians.
        support: what it rests on (a furniture name or ``"floor"``).
    """

    start: int
    stop: int
    centre: np.ndarray
    yaw: float
    support: str


@dataclass(frozen=True, eq=False)
class MovePlan:
    """An object carried twice during a clip.

    Attributes:
        object_id: the object.
        placements: its three placements in frame order, the first the scene's.
    """

    object_id: int
    placements: tuple[Placement, Placement, Placement]

    @property
    def moves(self) -> tuple[int, int]:
        """The frames of the two moves (each the first frame at the new place)."""
        return self.placements[1].start, self.placements[2].start


def clip_placements(
    scene: Scene, n_frames: int, plans: list[MovePlan]
) -> list[tuple[Placement, ...]]:
    """Every object's placements during a clip: the plans' for moved objects, the scene's
    place for the whole clip for the others; entry ``k`` is object id ``k + 1``."""
    moved = {p.object_id: p.placements for p in plans}
    return [
        moved.get(o.object_id) or (Placement(0, n_frames, o.centre, o.yaw, o.support),)
        for o in scene.objects
    ]


def placement_at(placements: tuple[Placement, ...], frame: int) -> Placement:
    """The placement holding ``frame`` (the last one past the clip's end)."""
    for p in placements:
        if frame < p.stop:
            return p
    return placements[-1]


def _occupied(obj: SceneObject) -> tuple[np.ndarray, float, str]:
    """An object's entry in :func:`resting_pose`'s ``placed`` list."""
    foot = np.array([obj.centre[0], obj.centre[1], obj.centre[2] - obj.size[2] / 2.0])
    return foot, float(np.hypot(obj.size[0], obj.size[1]) / 2.0), obj.support


def _clash(a: tuple[np.ndarray, float, str], b: tuple[np.ndarray, float, str]) -> bool:
    """Two footprints that :func:`resting_pose` would not let share a surface."""
    (ca, ra, _), (cb, rb, _) = a, b
    return bool(np.hypot(*(ca[:2] - cb[:2])) < ra + rb + 0.02 and abs(ca[2] - cb[2]) < 0.05)


@dataclass(frozen=True, eq=False)
class _Place:
    """A candidate place of one object: its pose and its footprint entry."""

    centre: np.ndarray
    yaw: float
    support: str
    footprint: tuple[np.ndarray, float, str]

    def placement(self, start: int, stop: int) -> Placement:
        """This place during frames ``[start, stop)``."""
        return Placement(start, stop, self.centre, self.yaw, self.support)


def _candidates(
    scene: Scene, obj: SceneObject, eyes: np.ndarray, rng: np.random.Generator
) -> list[_Place]:
    """Up to :data:`CANDIDATES` new places for ``obj`` (module docstring), the scan's place
    first."""
    placed = [_occupied(o) for o in scene.objects]
    footprints = [f.footprint for f in scene.furniture]
    kinds = OBJECT_CATEGORIES[obj.title][1]
    surfaces = [s for s in scene.surfaces if s.kind in kinds]
    places = [_Place(obj.centre, obj.yaw, obj.support, _occupied(obj))]
    for _ in range(3 * CANDIDATES):
        if len(places) > CANDIDATES:
            break
        spot = resting_pose(rng, obj.size, surfaces, list(placed), footprints)
        if spot is None:
            continue
        centre, yaw, surface = spot
        radius = float(np.hypot(obj.size[0], obj.size[1]) / 2.0)
        if np.linalg.norm(centre - obj.centre) < MIN_SHIFT:
            continue
        if (
            surface.kind == "floor"
            and np.min(np.hypot(*(eyes[:, :2] - centre[:2]).T)) < radius + FLOOR_MARGIN
        ):
            continue
        foot = (np.array([centre[0], centre[1], surface.z]), radius, surface.support)
        places.append(_Place(centre, yaw, surface.support, foot))
    return places


@dataclass(frozen=True)
class _Sightings:
    """What the planning rendering says of an object's places (index 0: the scan's).

    Attributes:
        seen: response-track visibility per place and frame, shape ``(K, F)``.
        crop: visual-crop visibility, shape ``(K, F)``.
        out: box outside the view, shape ``(K, F)``.
    """

    seen: np.ndarray
    crop: np.ndarray
    out: np.ndarray


def _probe_clip(
    scene: Scene,
    poses: np.ndarray,
    camera: Camera,
    places: dict[int, list[_Place]],
    rules: QueryRules,
) -> dict[int, _Sightings]:
    """Render the clip small with the scan's layout and probe every candidate place in it."""
    small = camera.scaled(max(1, camera.width // PROBE_SCALE), max(1, camera.height // PROBE_SCALE))
    renderer = Renderer(scene, small)
    by_id = {b.object_id: b for b in scene.boxes if b.object_id}
    keys = [(oid, k) for oid, ps in places.items() for k in range(len(ps))]
    boxes = [
        Box(
            by_id[oid].name,
            "object",
            places[oid][k].centre,
            by_id[oid].size,
            places[oid][k].yaw,
            (),
            oid,
        )
        for oid, k in keys
    ]
    samples = np.stack([edge_points(b) for b in boxes])
    n = len(poses)
    out = np.ones((n, len(boxes)), bool)
    fractions = np.zeros((n, len(boxes)), np.float32)
    xyxy = np.full((n, len(boxes), 4), np.nan, np.float32)
    for f, T in enumerate(poses):
        res = renderer.render(T)
        in_view, visible, unoccluded, xyxy[f] = renderer.probe(
            T, boxes, samples, res.depth, res.ids
        )
        out[f] = ~in_view
        fractions[f] = visible / np.maximum(unoccluded, 1)
    scale = np.array([camera.width / small.width, camera.height / small.height] * 2, np.float32)
    xyxy *= scale  # in the clip's pixels, where the rules' sizes are
    seen = visible_mask(xyxy, fractions, rules)
    crop = crop_mask(xyxy, fractions, min(camera.width, camera.height), rules)
    columns: dict[int, list[int]] = {}
    for i, (oid, _) in enumerate(keys):
        columns.setdefault(oid, []).append(i)
    return {oid: _Sightings(seen[:, c].T, crop[:, c].T, out[:, c].T) for oid, c in columns.items()}


def _timeline(
    sight: _Sightings, a: int, b: int, rng: np.random.Generator
) -> tuple[int, int] | None:
    """The two move frames of an object carried to place ``a``, then ``b`` (module
    docstring), drawn among those that allow a query; None when there are none."""
    n = sight.seen.shape[1]
    hidden = sight.out[:, :-1] & sight.out[:, 1:]  # [p, m - 1]: out of view in m - 1 and m
    frames = np.arange(1, n)
    seen_before = np.cumsum(sight.seen[0])[:-1] > 0  # [m - 1]: seen at the scan's place
    first = np.flatnonzero(hidden[0] & hidden[a] & seen_before) + 1
    crops = np.flatnonzero(sight.crop[b])
    if not len(first) or len(crops) < SURE_FRAMES:
        return None
    second = frames[hidden[a] & hidden[b] & (frames < crops[-SURE_FRAMES])]
    # after m1, place a must be seen in SURE_FRAMES frames before m2
    seen_a = np.cumsum(sight.seen[a])
    enough = np.searchsorted(seen_a, seen_a[first] + SURE_FRAMES)  # the last of them
    ok = enough < (second.max() if len(second) else -1)
    if not ok.any():
        return None
    i = int(rng.choice(np.flatnonzero(ok)))
    later = second[second > enough[i]]
    return int(first[i]), int(later[int(rng.integers(0, len(later)))])


def plan_moves(
    scene: Scene,
    poses: np.ndarray,
    camera: Camera,
    n_moved: int,
    rng: np.random.Generator,
    rules: QueryRules,
) -> list[MovePlan]:
    """Which objects of a clip move, where to and when (module docstring).

    Args:
        scene: the scene.
        poses: the clip's ``T_world_cam``, shape ``(F, 4, 4)``.
        camera: the clip camera.
        n_moved: how many objects to move (fewer when the clip allows fewer).
        rng: random source.
        rules: the query rules the moved objects' queries must meet.

    Returns:
        The plans, at most ``n_moved``.
    """
    targets = [o for o in scene.objects if not o.is_distractor]
    if n_moved <= 0 or not targets:
        return []
    eyes = poses[:, :3, 3]
    places = {o.object_id: _candidates(scene, o, eyes, rng) for o in targets}
    places = {oid: ps for oid, ps in places.items() if len(ps) >= 3}
    if not places:
        return []
    sightings = _probe_clip(scene, poses, camera, places, rules)
    plans: list[MovePlan] = []
    taken: list[tuple[np.ndarray, float, str]] = []
    for oid in [int(x) for x in rng.permutation(sorted(places))]:
        if len(plans) >= n_moved:
            break
        ps = places[oid]
        free = [k for k in range(1, len(ps)) if not any(_clash(ps[k].footprint, t) for t in taken)]
        pairs = [
            (a, b)
            for a in free
            for b in free
            if a != b and np.linalg.norm(ps[a].centre - ps[b].centre) >= MIN_SHIFT
        ]
        for i in rng.permutation(len(pairs)):
            a, b = pairs[int(i)]
            found = _timeline(sightings[oid], a, b, rng)
            if found is None:
                continue
            m1, m2 = found
            plans.append(
                MovePlan(
                    oid,
                    (
                        ps[0].placement(0, m1),
                        ps[a].placement(m1, m2),
                        ps[b].placement(m2, len(poses)),
                    ),
                )
            )
            taken += [ps[a].footprint, ps[b].footprint]
            break
    return plans


def moved_queries(
    plans: list[MovePlan],
    boxes: np.ndarray,
    fractions: np.ndarray,
    image_side: float,
    rng: np.random.Generator,
    rules: QueryRules,
) -> list[Query]:
    """One query per moved object, from the clip's final rendering: its response track a
    visible run at the second place, its query frame before the second move, its visual crop
    at the third place, and the object seen at its first place before (module docstring).

    Args:
        plans: the clip's moves.
        boxes: per-frame boxes of all objects, shape ``(F, N, 4)``.
        fractions: visible fractions, shape ``(F, N)``.
        image_side: the image's smaller side in pixels.
        rng: random source.
        rules: the thresholds.

    Returns:
        The queries (``moved`` set), in the plans' order; a plan the rendering does not bear
        out gives none.
    """
    queries = []
    for plan in plans:
        oid, (m1, m2) = plan.object_id, plan.moves
        k = oid - 1
        if not visible_mask(boxes[:m1, k], fractions[:m1, k], rules).any():
            continue
        options = []
        for (start, stop), frames, crops in candidate_queries(
            oid, boxes, fractions, image_side, rules
        ):
            frames = [q for q in frames if q < m2]
            crops = crops[crops >= m2]
            if m1 <= start and stop <= m2 and frames and len(crops):
                options.append(((start, stop), frames, crops))
        if options:
            option = options[int(rng.integers(0, len(options)))]
            queries.append(draw_query(oid, option, boxes, rng, moved=True))
    return queries


def interleave(moved: list[Query], others: list[Query], rng: np.random.Generator) -> list[Query]:
    """All queries of a clip, the moved ones spread out: of ``len(moved)`` equal stretches
    of the list, each holds one moved query at a random position (so every annotation of
    three gets its share, the 2D-only one included)."""
    n, m = len(moved) + len(others), len(moved)
    slots = set()
    for i in range(m):
        lo, hi = i * n // m, (i + 1) * n // m
        slots.add(lo + int(rng.integers(0, hi - lo)))
    moved_it, others_it = iter(moved), iter(others)
    return [next(moved_it) if j in slots else next(others_it) for j in range(n)]
