"""Procedural indoor scenes: a textured room, furniture and small objects with look-alikes.

Conventions (this module owns them for the synthetic world):

* World frame = the Ego4D *scan frame*: metres, z up, the floor at ``z = 0``; the room is
  the box ``[0, L] x [0, W] x [0, H]``.
* Everything visible is a :class:`Box`: a centre, full sizes along its own axes and a yaw
  about +z. Its six faces are indexed ``2 * axis + side`` (side 0: the face at ``-size/2``,
  side 1: the face at ``+size/2``), i.e. ``-x, +x, -y, +y, -z, +z`` in the box's frame.
* Each face carries its own texture (``uint8 (h, w, 3)``), stretched over the face: the
  texture's columns run along the face's first tangent axis (``u``) and its rows run down the
  second (``v``, row 0 at ``+size/2``), with tangent axes ``(y, z)``, ``(x, z)``, ``(x, y)``
  for faces normal to x, y and z (:data:`FACE_UV_AXES`).
* Objects (id-map values ``1..N``, ``0`` = no object) rest on a :class:`Surface`: a table
  top, a counter top, a shelf board or the floor by a wall. A *distractor* has the title,
  size and palette of another object (:attr:`SceneObject.lookalike_of`) but another pattern
  or a tint, so only its appearance tells them apart.

A scene is a pure function of its random generator: regenerating it from the same seed gives
the same boxes and texels, so textures are never stored on disk.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from egoloc.data.synthetic import textures as tx

FACE_UV_AXES: tuple[tuple[int, int], ...] = ((1, 2), (0, 2), (0, 1))
"""For a face normal to axis ``a``: its (u, v) tangent axes in the box's frame."""

TILE = 32
"""Texture sizes are multiples of this, so every mip level of a texture atlas stays aligned."""

ROOM_NAMES = ("Kitchen", "Workshop", "Office", "Living room", "Garage", "Studio", "Lab", "Pantry")

# title -> (size ranges (min, max) per axis in metres, allowed surfaces)
OBJECT_CATEGORIES: dict[str, tuple[tuple[tuple[float, float], ...], tuple[str, ...]]] = {
    "mug": (((0.08, 0.10), (0.08, 0.10), (0.09, 0.12)), ("table", "counter", "shelf")),
    "book": (((0.15, 0.24), (0.11, 0.17), (0.025, 0.05)), ("table", "shelf")),
    "cereal box": (((0.19, 0.28), (0.06, 0.09), (0.25, 0.33)), ("counter", "shelf")),
    "phone": (((0.07, 0.08), (0.14, 0.16), (0.01, 0.012)), ("table", "counter")),
    "bottle": (((0.07, 0.09), (0.07, 0.09), (0.22, 0.32)), ("counter", "table", "shelf")),
    "tin can": (((0.07, 0.09), (0.07, 0.09), (0.10, 0.13)), ("counter", "shelf")),
    "remote control": (((0.045, 0.06), (0.17, 0.21), (0.02, 0.03)), ("table",)),
    "tissue box": (((0.22, 0.25), (0.11, 0.13), (0.08, 0.11)), ("table", "counter", "shelf")),
    "toolbox": (((0.32, 0.40), (0.16, 0.20), (0.15, 0.20)), ("floor", "counter", "shelf")),
    "shoe box": (((0.28, 0.34), (0.17, 0.21), (0.10, 0.13)), ("floor", "shelf")),
    "jar": (((0.08, 0.11), (0.08, 0.11), (0.11, 0.16)), ("counter", "shelf")),
    "notebook": (((0.15, 0.21), (0.21, 0.30), (0.012, 0.02)), ("table", "shelf")),
    "speaker": (((0.09, 0.12), (0.09, 0.12), (0.16, 0.22)), ("table", "shelf")),
    "kettle": (((0.17, 0.22), (0.13, 0.16), (0.20, 0.25)), ("counter",)),
    "plant pot": (((0.13, 0.18), (0.13, 0.18), (0.13, 0.18)), ("floor", "table", "shelf")),
    "wallet": (((0.09, 0.11), (0.08, 0.10), (0.015, 0.025)), ("table", "counter")),
    "board game": (((0.27, 0.32), (0.27, 0.32), (0.06, 0.08)), ("table", "shelf", "floor")),
    "storage bin": (((0.30, 0.38), (0.22, 0.30), (0.18, 0.25)), ("floor",)),
}


@dataclass(frozen=True, eq=False)
class Box:
    """An oriented box with a texture per face.

    Attributes:
        name: unique within the scene, e.g. ``"room"``, ``"table_1/top"``, ``"object_7"``.
        kind: ``"room"`` (seen from inside), ``"furniture"`` or ``"object"``.
        centre: shape ``(3,)``, scan frame.
        size: full extents along the box's own axes, shape ``(3,)``.
        yaw: rotation about +z in radians (box frame to world).
        textures: six face textures, indexed ``2 * axis + side`` (module docstring).
        object_id: the id-map value of an object, 0 for room and furniture.
    """

    name: str
    kind: str
    centre: np.ndarray
    size: np.ndarray
    yaw: float
    textures: tuple[np.ndarray, ...]
    object_id: int = 0

    @property
    def rotation(self) -> np.ndarray:
        """Box frame to world rotation, shape ``(3, 3)``."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def corners(self) -> np.ndarray:
        """The eight corners in the world, shape ``(8, 3)``."""
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        return self.centre + (signs * self.size / 2.0) @ self.rotation.T


@dataclass(frozen=True)
class Surface:
    """A horizontal surface objects can rest on.

    Attributes:
        support: name of the furniture (or ``"floor"``) that owns it.
        kind: ``"table"``, ``"counter"``, ``"shelf"`` or ``"floor"``.
        rect: ``(x0, y0, x1, y1)`` in the scan frame.
        z: height of the surface.
        clearance: tallest object that fits above it.
        approach: unit 2D directions pointing from the surface to where a person stands to
            use it, shape ``(K, 2)``.
    """

    support: str
    kind: str
    rect: tuple[float, float, float, float]
    z: float
    clearance: float
    approach: np.ndarray


@dataclass(frozen=True)
class Furniture:
    """A piece of furniture: its footprint on the floor and the surfaces it offers.

    Attributes:
        name: e.g. ``"counter_0"``.
        kind: ``"table"``, ``"counter"`` or ``"shelf"``.
        footprint: ``(x0, y0, x1, y1)``.
        height: top height in metres.
        surfaces: its surfaces, top first.
    """

    name: str
    kind: str
    footprint: tuple[float, float, float, float]
    height: float
    surfaces: tuple[Surface, ...]


@dataclass(frozen=True)
class SceneObject:
    """A small object of the scene.

    Attributes:
        object_id: id-map value, ``1..N``.
        title: category name used as the VQ2D ``object_title``.
        centre: box centre in the scan frame, shape ``(3,)``.
        size: full box extents along the object's axes, shape ``(3,)``.
        yaw: rotation about +z in radians.
        support: the furniture (or ``"floor"``) it rests on.
        is_distractor: True for a look-alike of another object.
        lookalike_of: the object a distractor imitates (0 when not a distractor).
        pattern: its surface pattern (:data:`textures.PATTERNS`).
    """

    object_id: int
    title: str
    centre: np.ndarray
    size: np.ndarray
    yaw: float
    support: str
    is_distractor: bool
    lookalike_of: int
    pattern: str


@dataclass(frozen=True)
class Lighting:
    """Ambient light, a directional light (``sun``: unit vector towards it) and a lamp."""

    ambient: float
    sun: np.ndarray
    sun_strength: float
    lamp: np.ndarray
    lamp_strength: float


@dataclass(frozen=True)
class SceneSettings:
    """What a scene generator draws from.

    Attributes:
        room_side: range of the room's side lengths in metres.
        room_height: range of its height.
        objects: range of the number of objects (distractors included).
        distractor_fraction: share of objects that are look-alikes.
        ppm_room: texels per metre of walls, floor and ceiling.
        ppm_furniture: texels per metre of furniture.
        ppm_object: texels per metre of objects.
    """

    room_side: tuple[float, float] = (3.0, 8.0)
    room_height: tuple[float, float] = (2.4, 3.0)
    objects: tuple[int, int] = (10, 30)
    distractor_fraction: float = 0.3
    ppm_room: float = 128.0
    ppm_furniture: float = 192.0
    ppm_object: float = 480.0


@dataclass(frozen=True, eq=False)
class Scene:
    """A room with its furniture, objects and light.

    Attributes:
        name: a room name, e.g. ``"Kitchen"``.
        room_size: ``(L, W, H)`` in metres.
        boxes: every box to render, the room first.
        furniture: the furniture pieces.
        objects: the objects, ``objects[i].object_id == i + 1``.
        lighting: the light.
        surfaces: every surface objects may rest on (furniture, and floor strips by walls).
    """

    name: str
    room_size: np.ndarray
    boxes: tuple[Box, ...]
    furniture: tuple[Furniture, ...]
    objects: tuple[SceneObject, ...]
    lighting: Lighting
    surfaces: tuple[Surface, ...]


def tile_shape(extent_u: float, extent_v: float, ppm: float) -> tuple[int, int]:
    """Texture ``(height, width)`` in texels of a face ``extent_u x extent_v`` metres, each
    rounded up to a multiple of :data:`TILE`."""

    def up(x: float) -> int:
        return max(TILE, int(np.ceil(x * ppm / TILE)) * TILE)

    return up(extent_v), up(extent_u)


def face_textures(size: np.ndarray, ppm: float, draw) -> tuple[np.ndarray, ...]:
    """Six face textures of a box of ``size (3,)``; ``draw(face, h, w)`` makes each."""
    out = []
    for face in range(6):
        u, v = FACE_UV_AXES[face // 2]
        h, w = tile_shape(float(size[u]), float(size[v]), ppm)
        out.append(draw(face, h, w))
    return tuple(out)


def _rect_overlap(a: tuple[float, ...], b: tuple[float, ...], margin: float) -> bool:
    return not (
        a[2] + margin <= b[0]
        or b[2] + margin <= a[0]
        or a[3] + margin <= b[1]
        or b[3] + margin <= a[1]
    )


def _aabox(name: str, kind: str, lo, hi, textures: tuple[np.ndarray, ...]) -> Box:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return Box(name, kind, (lo + hi) / 2.0, hi - lo, 0.0, textures)


class _Builder:
    """Draws one scene; holds the generator and the settings while doing so."""

    def __init__(self, rng: np.random.Generator, settings: SceneSettings) -> None:
        self.rng = rng
        self.s = settings
        self.boxes: list[Box] = []
        self.furniture: list[Furniture] = []

    # ---------------------------------------------------------------- textures

    def furniture_box(self, name: str, lo, hi, style: str) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        seed = int(self.rng.integers(2**62))
        ppm = self.s.ppm_furniture

        def draw(face: int, h: int, w: int) -> np.ndarray:
            return tx.furniture_texture(np.random.default_rng([seed, face]), h, w, ppm, style)

        self.boxes.append(_aabox(name, "furniture", lo, hi, face_textures(hi - lo, ppm, draw)))

    def room_box(self, size: np.ndarray) -> Box:
        seed = int(self.rng.integers(2**62))
        ppm = self.s.ppm_room

        def draw(face: int, h: int, w: int) -> np.ndarray:
            rng = np.random.default_rng([seed, face])
            if face == 4:
                return tx.floor_texture(rng, h, w, ppm)
            if face == 5:
                return tx.ceiling_texture(rng, h, w, ppm)
            return tx.wall_texture(rng, h, w, ppm)

        return _aabox("room", "room", np.zeros(3), size, face_textures(size, ppm, draw))

    # ---------------------------------------------------------------- furniture

    def wall_slot(
        self, L: float, W: float, length: float, depth: float, taken: list
    ) -> tuple[tuple[float, float, float, float], np.ndarray] | None:
        """A free footprint against a random wall, and the direction away from the wall."""
        for _ in range(30):
            wall = int(self.rng.integers(0, 4))
            along = W if wall < 2 else L
            if length > along - 0.2:
                continue
            s = self.rng.uniform(0.1, along - length - 0.1)
            if wall == 0:
                rect, out = (0.0, s, depth, s + length), (1.0, 0.0)
            elif wall == 1:
                rect, out = (L - depth, s, L, s + length), (-1.0, 0.0)
            elif wall == 2:
                rect, out = (s, 0.0, s + length, depth), (0.0, 1.0)
            else:
                rect, out = (s, W - depth, s + length, W), (0.0, -1.0)
            if not any(_rect_overlap(rect, t, 0.05) for t in taken):
                return rect, np.array([out])
        return None

    def counter(self, name: str, rect, out: np.ndarray) -> None:
        h = self.rng.uniform(0.86, 0.94)
        x0, y0, x1, y1 = rect
        self.furniture_box(f"{name}/cabinet", (x0, y0, 0.0), (x1, y1, h - 0.04), "painted")
        self.furniture_box(
            f"{name}/top", (x0, y0, h - 0.04), (x1, y1, h), self.rng.choice(["stone", "wood"])
        )
        top = Surface(name, "counter", rect, h, 0.45, out)
        self.furniture.append(Furniture(name, "counter", rect, h, (top,)))

    def table(self, name: str, rect, approach: np.ndarray) -> None:
        h = self.rng.uniform(0.72, 0.78)
        x0, y0, x1, y1 = rect
        self.furniture_box(f"{name}/top", (x0, y0, h - 0.04), (x1, y1, h), "wood")
        leg, inset = 0.05, 0.04
        for i, (lx, ly) in enumerate(
            [
                (x0 + inset, y0 + inset),
                (x1 - inset - leg, y0 + inset),
                (x0 + inset, y1 - inset - leg),
                (x1 - inset - leg, y1 - inset - leg),
            ]
        ):
            self.furniture_box(
                f"{name}/leg{i}", (lx, ly, 0.0), (lx + leg, ly + leg, h - 0.04), "painted"
            )
        top = Surface(name, "table", rect, h, 0.45, approach)
        self.furniture.append(Furniture(name, "table", rect, h, (top,)))

    def shelf(self, name: str, rect, out: np.ndarray) -> None:
        x0, y0, x1, y1 = rect
        height = self.rng.uniform(1.2, 2.0)
        n_boards = int(self.rng.integers(2, 5))
        t = 0.02
        style = self.rng.choice(["wood", "painted"])
        # the side panels are the two ends along the wall
        along_x = out[0, 1] != 0.0
        if along_x:
            self.furniture_box(f"{name}/side0", (x0, y0, 0.0), (x0 + t, y1, height), style)
            self.furniture_box(f"{name}/side1", (x1 - t, y0, 0.0), (x1, y1, height), style)
            inner = (x0 + t, y0, x1 - t, y1)
            back = (
                (x0 + t, y0, x1 - t, y0 + 0.01)
                if out[0, 1] > 0
                else (x0 + t, y1 - 0.01, x1 - t, y1)
            )
        else:
            self.furniture_box(f"{name}/side0", (x0, y0, 0.0), (x1, y0 + t, height), style)
            self.furniture_box(f"{name}/side1", (x0, y1 - t, 0.0), (x1, y1, height), style)
            inner = (x0, y0 + t, x1, y1 - t)
            back = (
                (x0, y0 + t, x0 + 0.01, y1 - t)
                if out[0, 0] > 0
                else (x1 - 0.01, y0 + t, x1, y1 - t)
            )
        self.furniture_box(
            f"{name}/back", (back[0], back[1], 0.0), (back[2], back[3], height), style
        )
        levels = np.linspace(0.08, height - t, n_boards + 1)
        surfaces = []
        for k, z in enumerate(levels):
            self.furniture_box(
                f"{name}/board{k}", (inner[0], inner[1], z - t), (inner[2], inner[3], z), style
            )
            above = levels[k + 1] - t if k + 1 < len(levels) else 2.3
            if above - z < 0.12 or z > 1.75:
                continue
            usable = (
                inner[0] + 0.01 if not along_x else inner[0],
                inner[1] + 0.01 if along_x else inner[1],
                inner[2],
                inner[3],
            )
            surfaces.append(Surface(name, "shelf", usable, float(z), float(above - z - 0.02), out))
        self.furniture.append(Furniture(name, "shelf", rect, height, tuple(surfaces)))

    def layout(self, L: float, W: float) -> None:
        rng = self.rng
        taken: list[tuple[float, float, float, float]] = []
        perimeter = 2 * (L + W)
        n_wall = int(np.clip(round(perimeter / 5.0), 2, 6))
        kinds = ["counter", "shelf", "table"] + list(
            rng.choice(["counter", "shelf", "table"], n_wall)
        )
        for i, kind in enumerate(kinds[:n_wall]):
            if kind == "counter":
                length, depth = rng.uniform(1.0, 2.4), rng.uniform(0.55, 0.65)
            elif kind == "shelf":
                length, depth = rng.uniform(0.7, 1.4), rng.uniform(0.3, 0.4)
            else:
                length, depth = rng.uniform(0.9, 1.5), rng.uniform(0.6, 0.8)
            slot = self.wall_slot(L, W, length, depth, taken)
            if slot is None:
                continue
            rect, out = slot
            taken.append(rect)
            getattr(self, kind)(f"{kind}_{i}", rect, out)
        # a free-standing table in rooms with space for walking around it
        if min(L, W) >= 3.8:
            for _ in range(30):
                tl, tw = rng.uniform(0.8, 1.4), rng.uniform(0.6, 0.9)
                if L - 2.6 < tl or W - 2.6 < tw:  # no 1.3 m walkway around it: a smaller one
                    continue
                cx, cy = (
                    rng.uniform(1.3 + tl / 2, L - 1.3 - tl / 2),
                    rng.uniform(1.3 + tw / 2, W - 1.3 - tw / 2),
                )
                rect = (cx - tl / 2, cy - tw / 2, cx + tl / 2, cy + tw / 2)
                if not any(_rect_overlap(rect, t, 0.9) for t in taken):
                    four = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
                    taken.append(rect)
                    self.table(f"table_{len(self.furniture)}", rect, four)
                    break


def _floor_surfaces(L: float, W: float) -> list[Surface]:
    """Strips along the walls, between furniture, where floor objects may stand."""
    strips = [
        ((0.05, 0.6, 0.45, W - 0.6), (1.0, 0.0)),
        ((L - 0.45, 0.6, L - 0.05, W - 0.6), (-1.0, 0.0)),
        ((0.6, 0.05, L - 0.6, 0.45), (0.0, 1.0)),
        ((0.6, W - 0.45, L - 0.6, W - 0.05), (0.0, -1.0)),
    ]
    return [Surface("floor", "floor", rect, 0.0, 1.0, np.array([out])) for rect, out in strips]


def _palette(rng: np.random.Generator) -> np.ndarray:
    k = int(rng.integers(2, 4))
    return np.stack(
        [tx.random_colour(rng, rng.uniform(0.4, 1.0), rng.uniform(0.35, 0.95)) for _ in range(k)]
    )


def resting_pose(
    rng: np.random.Generator,
    size: np.ndarray,
    surfaces: list[Surface],
    placed: list[tuple[np.ndarray, float, str]],
    footprints: list[tuple[float, float, float, float]],
) -> tuple[np.ndarray, float, Surface] | None:
    """A resting pose for an object on one of ``surfaces``, free of the objects already
    placed (then added to ``placed``), or None when 40 draws found none.

    Args:
        rng: random source.
        size: the object's full extents, shape ``(3,)``.
        surfaces: where it may rest.
        placed: ``(footprint centre [x, y, surface z] (3,), radius, support)`` of the objects
            already placed.
        footprints: furniture footprints ``(x0, y0, x1, y1)`` (floor spots keep off them).

    Returns:
        ``(centre (3,), yaw, surface)``.
    """
    radius = float(np.hypot(size[0], size[1]) / 2.0)
    fitting = [
        s
        for s in surfaces
        if s.clearance >= size[2]
        and s.rect[2] - s.rect[0] > 2 * radius
        and s.rect[3] - s.rect[1] > 2 * radius
    ]
    if not fitting:
        return None
    areas = np.array([(s.rect[2] - s.rect[0]) * (s.rect[3] - s.rect[1]) for s in fitting])
    for _ in range(40):
        s = fitting[int(rng.choice(len(fitting), p=areas / areas.sum()))]
        x = rng.uniform(s.rect[0] + radius, s.rect[2] - radius)
        y = rng.uniform(s.rect[1] + radius, s.rect[3] - radius)
        if s.kind == "floor" and any(
            _rect_overlap((x - radius, y - radius, x + radius, y + radius), f, 0.05)
            for f in footprints
        ):
            continue
        if any(
            np.hypot(x - c[0], y - c[1]) < radius + r + 0.02 and abs(c[2] - s.z) < 0.05
            for c, r, _ in placed
        ):
            continue
        centre = np.array([x, y, s.z + size[2] / 2.0])
        placed.append((np.array([x, y, s.z]), radius, s.support))
        return centre, float(rng.uniform(-np.pi, np.pi)), s
    return None


def _object_face(
    seed: int, palette: np.ndarray, pattern: str, ppm: float, face: int, h: int, w: int
) -> np.ndarray:
    return tx.object_texture(np.random.default_rng([seed, face]), h, w, ppm, palette, pattern)


def make_scene(rng: np.random.Generator, settings: SceneSettings = SceneSettings()) -> Scene:
    """Draw a furnished room with objects and look-alike distractors.

    Args:
        rng: the scene's random source (everything, textures included, comes from it).
        settings: ranges to draw from.

    Returns:
        The :class:`Scene`.
    """
    L, W = rng.uniform(*settings.room_side, size=2)
    H = rng.uniform(*settings.room_height)
    room_size = np.array([L, W, H])
    b = _Builder(rng, settings)
    room = b.room_box(room_size)
    b.layout(L, W)
    surfaces = [s for f in b.furniture for s in f.surfaces] + _floor_surfaces(L, W)
    footprints = [f.footprint for f in b.furniture]

    n_total = int(rng.integers(settings.objects[0], settings.objects[1] + 1))
    n_distractors = int(round(settings.distractor_fraction * n_total))
    n_targets = n_total - n_distractors
    titles = list(OBJECT_CATEGORIES)
    placed: list[tuple[np.ndarray, float, str]] = []
    objects: list[SceneObject] = []
    looks: list[tuple[np.ndarray, str]] = []  # palette, pattern of each object
    tries = 0
    while len(objects) < n_total and tries < 20 * n_total:
        tries += 1
        oid = len(objects) + 1
        if len(objects) < n_targets or not objects:
            title = titles[int(rng.integers(0, len(titles)))]
            ranges, kinds = OBJECT_CATEGORIES[title]
            size = np.array([rng.uniform(lo, hi) for lo, hi in ranges])
            palette, pattern = _palette(rng), str(rng.choice(tx.PATTERNS))
            like = 0
        else:
            like = int(rng.integers(1, n_targets + 1)) if n_targets else 1
            src = objects[like - 1]
            title, size = src.title, src.size.copy()
            kinds = OBJECT_CATEGORIES[title][1]
            palette, pattern = looks[like - 1]
            if rng.random() < 0.5:
                others = [p for p in tx.PATTERNS if p != pattern]
                pattern = str(rng.choice(others))
            else:
                shift = rng.choice([-1.0, 1.0]) * rng.uniform(25.0, 50.0)
                palette = np.stack([tx.tint(c, shift, rng.uniform(0.8, 1.2)) for c in palette])
        candidates = [s for s in surfaces if s.kind in kinds]
        spot = resting_pose(rng, size, candidates, placed, footprints)
        if spot is None:
            continue
        centre, yaw, surface = spot
        objects.append(
            SceneObject(oid, title, centre, size, yaw, surface.support, like > 0, like, pattern)
        )
        looks.append((palette, pattern))

    boxes = [room] + b.boxes
    ppm = settings.ppm_object
    for obj, (palette, pattern) in zip(objects, looks, strict=True):
        draw = functools.partial(_object_face, int(rng.integers(2**62)), palette, pattern, ppm)
        textures = face_textures(obj.size, ppm, draw)
        boxes.append(
            Box(
                f"object_{obj.object_id}",
                "object",
                obj.centre,
                obj.size,
                obj.yaw,
                textures,
                obj.object_id,
            )
        )

    sun = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.3, 1.0)])
    lighting = Lighting(
        ambient=float(rng.uniform(0.35, 0.5)),
        sun=sun / np.linalg.norm(sun),
        sun_strength=float(rng.uniform(0.25, 0.45)),
        lamp=np.array([L * rng.uniform(0.3, 0.7), W * rng.uniform(0.3, 0.7), H - 0.1]),
        lamp_strength=float(rng.uniform(0.3, 0.5)),
    )
    name = ROOM_NAMES[int(rng.integers(0, len(ROOM_NAMES)))]
    return Scene(
        name, room_size, tuple(boxes), tuple(b.furniture), tuple(objects), lighting, tuple(surfaces)
    )
