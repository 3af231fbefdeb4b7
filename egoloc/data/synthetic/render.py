"""A vectorised CPU ray caster for :class:`~egoloc.data.synthetic.scene.Scene` boxes.

One ray per pixel, from :meth:`egoloc.geometry.camera.Camera.unproject` at the pixel centre
(COLMAP convention: pixel ``(i, j)`` is centred on ``(i + 0.5, j + 0.5)``), so any camera
model, ``RADIAL_FISHEYE`` included, is rendered exactly. Rays have camera ``z = 1``, so the
ray parameter of a hit *is* its z-depth, which is what the depth map stores (float32 metres).

Per frame: the room is intersected analytically from inside; every other box is first culled
against the view and its screen rectangle found by projecting points along its edges (a
2-pixel margin covers the curvature of distorted edges), then intersected only inside that
rectangle (slab test in the box's frame). Shading is ambient + a directional light + a lamp
with distance fall-off, Lambertian; textures are sampled bilinearly from a mip-mapped atlas,
the level chosen per pixel from the texel footprint (distance, obliquity), which keeps far
textures from aliasing.

Object statistics per frame (object ``k`` has id ``k``, index ``k - 1``):

* ``visible``: its pixels in the id map;
* ``unoccluded``: the pixels whose rays hit it when it is cast alone (same rays, so the
  image border crops both counts alike); ``visible / unoccluded`` is the visible fraction;
* ``boxes``: ``x1, y1, x2, y2`` of its visible pixels as pixel edges (a single pixel at
  column ``i``, row ``j`` gives ``(i, j, i + 1, j + 1)``), NaN when not visible.

An object can be put elsewhere between frames (:meth:`Renderer.place`: an object that moves,
:mod:`~egoloc.data.synthetic.moves`), and a frame's rendering can be probed for how boxes that
are not in it would show (:meth:`Renderer.probe`).

:func:`apply_sensor` then turns the clean rendering into a camera image: exposure gain,
vignetting, a linear motion blur, sensor noise and 8-bit quantisation.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import cv2
import numpy as np

from egoloc.data.synthetic.scene import FACE_UV_AXES, Box, Scene
from egoloc.geometry.camera import Camera

NEAR = 0.02
"""Closest hit distance (z-depth, metres)."""

MIP_LEVELS = 6
_EDGE_SAMPLES = 6
_ATLAS_WIDTH = 4096


@dataclass(frozen=True)
class RenderResult:
    """One rendered frame.

    Attributes:
        image: linear RGB in [0, 1], float32 ``(H, W, 3)`` (before :func:`apply_sensor`).
        depth: z-depth in metres, float32 ``(H, W)``.
        ids: object id per pixel (0 = no object), int16 ``(H, W)``.
        visible: visible pixels per object, int32 ``(N,)``.
        unoccluded: pixels each object covers when cast alone, int32 ``(N,)``.
        boxes: ``x1, y1, x2, y2`` of the visible pixels, float32 ``(N, 4)``, NaN if none.
    """

    image: np.ndarray
    depth: np.ndarray
    ids: np.ndarray
    visible: np.ndarray
    unoccluded: np.ndarray
    boxes: np.ndarray

    @property
    def visible_fraction(self) -> np.ndarray:
        """``visible / unoccluded`` per object (0 when it is out of view), shape ``(N,)``."""
        return self.visible / np.maximum(self.unoccluded, 1)


def edge_points(box: Box) -> np.ndarray:
    """Corners and points along the 12 edges of a box in the world, shape ``(P, 3)``."""
    c = box.corners()  # index 4 i + 2 j + k for signs (i, j, k)
    pts = [c]
    s = np.linspace(0.0, 1.0, _EDGE_SAMPLES + 2)[1:-1, None]
    for a in range(8):
        for bit in (4, 2, 1):
            if not a & bit:
                pts.append(c[a] + s * (c[a | bit] - c[a]))
    return np.concatenate(pts)


def _face_normals(box: Box) -> np.ndarray:
    """World normals of a box's six faces (the room's point inwards), shape ``(6, 3)``."""
    R = box.rotation
    out = np.zeros((6, 3))
    for face in range(6):
        axis, side = divmod(face, 2)
        n = np.zeros(3)
        n[axis] = 1.0 if side else -1.0
        out[face] = R @ (-n if box.kind == "room" else n)
    return out


class Renderer:
    """Renders one scene through one camera.

    Args:
        scene: what to render.
        camera: the camera model; every pixel must have a ray.

    Raises:
        ValueError: when some pixel of ``camera`` has no ray (beyond a distortion fold).
    """

    def __init__(self, scene: Scene, camera: Camera) -> None:
        self.scene = scene
        self.camera = camera
        h, w = camera.height, camera.width
        jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        rays = camera.unproject(np.stack([jj, ii], axis=-1))
        if not np.all(np.isfinite(rays)):
            raise ValueError("Renderer: the camera model has pixels without a ray")
        self.rays = np.ascontiguousarray(rays.reshape(-1, 3).T, np.float32)  # (3, H * W)
        self.ray_length = np.linalg.norm(rays, axis=-1).astype(np.float32)  # (H, W)
        self.texel_angle = 1.0 / float(np.mean(camera.focal))
        self.room = scene.boxes[0]
        self.others = scene.boxes[1:]
        self.n_objects = len(scene.objects)
        self._samples = np.stack([edge_points(b) for b in self.others]) if self.others else None
        self._index = {b.object_id: i for i, b in enumerate(self.others) if b.object_id}
        self._build_atlas()

    def place(self, object_id: int, centre: np.ndarray, yaw: float) -> None:
        """Put an object somewhere else (its box and textures, another centre ``(3,)`` and
        yaw): the frames rendered next show it there."""
        bi = self._index[object_id]
        box = dataclasses.replace(self.others[bi], centre=np.asarray(centre, float), yaw=float(yaw))
        self.others = (*self.others[:bi], box, *self.others[bi + 1 :])
        assert self._samples is not None
        self._samples[bi] = edge_points(box)
        self._tile_normal[:, 6 * (bi + 1) : 6 * (bi + 2)] = _face_normals(box).T

    # ------------------------------------------------------------------ textures

    def _build_atlas(self) -> None:
        """Pack every face texture into one atlas (shelf packing) and build its mip chain."""
        tiles = [t for b in self.scene.boxes for t in b.textures]
        order = sorted(range(len(tiles)), key=lambda i: (-tiles[i].shape[0], -tiles[i].shape[1]))
        width = max(_ATLAS_WIDTH, max(t.shape[1] for t in tiles))
        offsets = np.zeros((len(tiles), 2), np.int64)
        x = y = row_h = 0
        for i in order:
            th, tw = tiles[i].shape[:2]
            if x + tw > width:
                x, y, row_h = 0, y + row_h, 0
            offsets[i] = (x, y)
            x += tw
            row_h = max(row_h, th)
        height = y + row_h
        atlas = np.zeros((height, width, 3), np.uint8)
        for i, t in enumerate(tiles):
            ox, oy = offsets[i]
            atlas[oy : oy + t.shape[0], ox : ox + t.shape[1]] = t
        self._levels = [atlas]
        for _ in range(1, MIP_LEVELS):
            prev = self._levels[-1]
            half = (prev.shape[1] // 2, prev.shape[0] // 2)
            self._levels.append(cv2.resize(prev, half, interpolation=cv2.INTER_AREA))

        sizes = np.array([t.shape[1::-1] for t in tiles], np.float64)  # (T, 2): w, h
        extents = np.zeros((len(tiles), 2))  # metres along u, v
        normals = np.zeros((len(tiles), 3))
        for bi, box in enumerate(self.scene.boxes):
            for face in range(6):
                u, v = FACE_UV_AXES[face // 2]
                extents[6 * bi + face] = (box.size[u], box.size[v])
            normals[6 * bi : 6 * bi + 6] = _face_normals(box)
        self._tile_origin = np.ascontiguousarray(offsets.T, np.float32)  # (2, T): x, y
        self._tile_size = np.ascontiguousarray(sizes.T, np.float32)  # (2, T): w, h
        self._tile_scale = np.ascontiguousarray((sizes / extents).T, np.float32)  # texels/m
        self._tile_ppm = np.sqrt(self._tile_scale.prod(axis=0)).astype(np.float32)  # (T,)
        self._tile_normal = np.ascontiguousarray(normals.T, np.float32)  # (3, T)

    # ------------------------------------------------------------------ casting

    def _screen_rects(
        self, T_world_cam: np.ndarray, samples: np.ndarray | None = None
    ) -> list[tuple[int, int, int, int] | None]:
        """Per non-room box (or per box of ``samples``, their :func:`edge_points` ``(B, P,
        3)``): ``(x0, y0, x1, y1)`` pixel index bounds to test, or None (culled)."""
        samples = self._samples if samples is None else samples
        if samples is None:
            return []
        R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
        cam = (samples - c) @ R  # (B, P, 3) camera frame
        z = cam[..., 2]
        w, h = self.camera.width, self.camera.height
        rects: list[tuple[int, int, int, int] | None] = []
        in_front = z > NEAR
        px = self.camera.project(np.where(in_front[..., None], cam, 1.0))
        for b in range(len(samples)):
            if not in_front[b].any():
                rects.append(None)
                continue
            if not in_front[b].all():
                rects.append((0, 0, w, h))
                continue
            lo = np.floor(px[b].min(axis=0)) - 2
            hi = np.ceil(px[b].max(axis=0)) + 2
            x0, y0 = int(max(lo[0], 0)), int(max(lo[1], 0))
            x1, y1 = int(min(hi[0], w)), int(min(hi[1], h))
            rects.append((x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None)
        return rects

    def _directions(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(centre (3,), world ray directions (3, H, W), their inverse)`` of a pose."""
        T = np.asarray(T_world_cam, np.float64)
        h, w = self.camera.height, self.camera.width
        d = (T[:3, :3].astype(np.float32) @ self.rays).reshape(3, h, w)
        return T[:3, 3], d, _safe_inverse(d)

    def probe(
        self,
        T_world_cam: np.ndarray,
        boxes: list[Box],
        samples: np.ndarray,
        depth: np.ndarray,
        ids: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """How boxes that are not in the scene would show in a frame rendered from a pose, each
        as its object (``Box.object_id``) put there: its pixels are those in front of the
        frame's depth, or on that object itself (which it replaces).

        Args:
            T_world_cam: the frame's pose, shape ``(4, 4)``.
            boxes: the boxes, ``B`` of them.
            samples: their :func:`edge_points`, shape ``(B, P, 3)``.
            depth: the frame's :attr:`RenderResult.depth` from this renderer.
            ids: the frame's :attr:`RenderResult.ids`.

        Returns:
            ``(in_view (B,), visible (B,), unoccluded (B,), boxes (B, 4))``: ``in_view`` False
            where the box is outside the view test of :meth:`render` (so without a pixel);
            the others as in :class:`RenderResult`.
        """
        c, d, inv = self._directions(T_world_cam)
        rects = self._screen_rects(np.asarray(T_world_cam, np.float64), samples)
        n = len(boxes)
        in_view = np.array([r is not None for r in rects], bool)
        visible, unoccluded = np.zeros(n, np.int32), np.zeros(n, np.int32)
        out = np.full((n, 4), np.nan, np.float32)
        for k, (box, rect) in enumerate(zip(boxes, rects, strict=True)):
            if rect is None:
                continue
            x0, y0, x1, y1 = rect
            t_near, hit = _slab(box, c, d, inv, rect)[4:]
            seen = hit & ((t_near < depth[y0:y1, x0:x1]) | (ids[y0:y1, x0:x1] == box.object_id))
            unoccluded[k], visible[k] = np.count_nonzero(hit), np.count_nonzero(seen)
            if visible[k]:
                ys, xs = np.nonzero(seen)
                out[k] = (xs.min() + x0, ys.min() + y0, xs.max() + x0 + 1, ys.max() + y0 + 1)
        return in_view, visible, unoccluded, out

    def render(self, T_world_cam: np.ndarray) -> RenderResult:
        """Render the scene from one pose.

        Args:
            T_world_cam: camera-to-world pose, shape ``(4, 4)``; the camera must be inside the
                room and outside every other box.

        Returns:
            The :class:`RenderResult`.
        """
        T = np.asarray(T_world_cam, np.float64)
        h, w = self.camera.height, self.camera.width
        c, d, inv = self._directions(T)

        # the room, from inside: the nearest exit plane
        half = (self.room.size / 2.0).astype(np.float32)
        o = (c - self.room.centre).astype(np.float32)
        t = [(np.where(inv[a] > 0, half[a], -half[a]) - o[a]) * inv[a] for a in range(3)]
        axis = _argmin3(*t)
        depth = np.minimum(np.minimum(t[0], t[1]), t[2])
        side = _pick3(axis, inv[0] > 0, inv[1] > 0, inv[2] > 0)
        tile = (2 * axis + side).astype(np.int32)
        p = [o[a] + depth * d[a] for a in range(3)]
        u, v = _uv(p, axis, side, half, inward=True)
        ids = np.zeros((h, w), np.int16)
        visible = np.zeros(self.n_objects, np.int32)
        unoccluded = np.zeros(self.n_objects, np.int32)
        rects = self._screen_rects(T)

        for bi, (box, rect) in enumerate(zip(self.others, rects, strict=True)):
            if rect is None:
                continue
            x0, y0, x1, y1 = rect
            ob, dl, hb, mn, t_near, hit = _slab(box, c, d, inv, rect)
            if box.object_id:
                unoccluded[box.object_id - 1] = int(np.count_nonzero(hit))
            closer = hit & (t_near < depth[y0:y1, x0:x1])
            if not closer.any():
                continue
            ys, xs = np.nonzero(closer)
            tn = t_near[ys, xs]
            ax = _argmax3(mn[0][ys, xs], mn[1][ys, xs], mn[2][ys, xs])
            dsel = [dl[a][ys, xs] for a in range(3)]
            sd = _pick3(ax, *dsel) < 0
            pl = [ob[a] + tn * dsel[a] for a in range(3)]
            uu, vv = _uv(pl, ax, sd, hb, inward=False)
            gy, gx = ys + y0, xs + x0
            depth[gy, gx] = tn
            tile[gy, gx] = 6 * (bi + 1) + 2 * ax + sd
            u[gy, gx] = uu
            v[gy, gx] = vv
            ids[gy, gx] = box.object_id

        boxes = np.full((self.n_objects, 4), np.nan, np.float32)
        if self.n_objects:
            visible[:] = np.bincount(ids.ravel(), minlength=self.n_objects + 1)[1:]
            for box, rect in zip(self.others, rects, strict=True):
                k = box.object_id
                if k and rect is not None and visible[k - 1]:
                    x0, y0, x1, y1 = rect
                    ys, xs = np.nonzero(ids[y0:y1, x0:x1] == k)
                    boxes[k - 1] = (
                        xs.min() + x0,
                        ys.min() + y0,
                        xs.max() + x0 + 1,
                        ys.max() + y0 + 1,
                    )

        image = self._shade(c, d, depth, tile, u, v)
        return RenderResult(image, depth, ids, visible, unoccluded, boxes)

    # ------------------------------------------------------------------ shading

    def _shade(
        self,
        c: np.ndarray,
        d: np.ndarray,
        depth: np.ndarray,
        tile: np.ndarray,
        u: np.ndarray,
        v: np.ndarray,
    ) -> np.ndarray:
        """Albedo from the atlas times Lambertian light, RGB float32 ``(H, W, 3)``."""
        light = self.scene.lighting
        sun, lamp_at = light.sun.astype(np.float32), light.lamp.astype(np.float32)
        n = [self._tile_normal[a][tile] for a in range(3)]
        to_lamp = [lamp_at[a] - (np.float32(c[a]) + depth * d[a]) for a in range(3)]
        dist2 = to_lamp[0] ** 2 + to_lamp[1] ** 2 + to_lamp[2] ** 2
        lamp = (n[0] * to_lamp[0] + n[1] * to_lamp[1] + n[2] * to_lamp[2]) / np.sqrt(dist2 + 1e-6)
        lamp = np.maximum(lamp, 0.0) * (np.float32(4.0 * light.lamp_strength) / (4.0 + dist2))
        direct = np.maximum(n[0] * sun[0] + n[1] * sun[1] + n[2] * sun[2], 0.0)
        shade = np.float32(light.ambient) + np.float32(light.sun_strength) * direct + lamp
        # texel footprint of a pixel -> mip level
        cos = np.abs(n[0] * d[0] + n[1] * d[1] + n[2] * d[2]) / self.ray_length
        footprint = depth * self.ray_length * (self.texel_angle * self._tile_ppm[tile])
        footprint /= np.sqrt(np.maximum(cos, 0.05))
        level = np.minimum(np.floor(np.log2(np.maximum(footprint, 1.0)) + 0.5), MIP_LEVELS - 1)
        albedo = self._sample(tile, u, v, level.astype(np.int8))
        albedo *= shade[..., None] * np.float32(1.0 / 255.0)
        return np.minimum(albedo, 1.0, out=albedo)

    def _sample(
        self, tile: np.ndarray, u: np.ndarray, v: np.ndarray, level: np.ndarray
    ) -> np.ndarray:
        """Bilinear texture lookup at each pixel's mip level, RGB float32 in [0, 255]."""
        scale_u, scale_v = self._tile_scale[0][tile], self._tile_scale[1][tile]
        x = np.minimum(np.maximum(u * scale_u, 0.5), self._tile_size[0][tile] - 0.5)  # level 0
        y = np.minimum(np.maximum(v * scale_v, 0.5), self._tile_size[1][tile] - 0.5)
        x += self._tile_origin[0][tile]
        y += self._tile_origin[1][tile]
        out = np.empty(tile.shape + (3,), np.float32)
        flat = out.reshape(-1, 3)
        lv = level.ravel()
        for k, atlas in enumerate(self._levels):
            sel = np.flatnonzero(lv == k)
            if not len(sel):
                continue
            s = np.float32(2.0**-k)
            mx = _as_map(x.ravel()[sel] * s - 0.5)
            my = _as_map(y.ravel()[sel] * s - 0.5)
            got = cv2.remap(atlas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            flat[sel] = got.reshape(-1, 3)[: len(sel)]
        return out


def _slab(
    box: Box, c: np.ndarray, d: np.ndarray, inv: np.ndarray, rect: tuple[int, int, int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray], np.ndarray, np.ndarray]:
    """Slab test of the rays of a pixel rectangle against a box, in the box's frame.

    Args:
        box: the box.
        c: the camera centre, shape ``(3,)``.
        d: world ray directions, shape ``(3, H, W)``; ``inv`` their :func:`_safe_inverse`.
        rect: ``(x0, y0, x1, y1)`` pixel index bounds.

    Returns:
        ``(origin (3,), directions (3, h, w), half sizes (3,), per-axis entry parameters (3
        arrays (h, w)), t_near (h, w), hit (h, w))``, directions and origin in the box's frame.
    """
    x0, y0, x1, y1 = rect
    Rb = box.rotation.astype(np.float32)
    ob = (Rb.T @ (c - box.centre)).astype(np.float32)
    if box.yaw == 0.0:
        dl, il = d[:, y0:y1, x0:x1], inv[:, y0:y1, x0:x1]
    else:
        dl = np.einsum("ji,jhw->ihw", Rb, d[:, y0:y1, x0:x1])
        il = _safe_inverse(dl)
    hb = (box.size / 2.0).astype(np.float32)
    lo = [(-hb[a] - ob[a]) * il[a] for a in range(3)]
    hi = [(hb[a] - ob[a]) * il[a] for a in range(3)]
    mn = [np.minimum(lo[a], hi[a]) for a in range(3)]
    t_near = np.maximum(np.maximum(mn[0], mn[1]), mn[2])
    t_far = np.minimum(
        np.minimum(np.maximum(lo[0], hi[0]), np.maximum(lo[1], hi[1])),
        np.maximum(lo[2], hi[2]),
    )
    hit = (t_near <= t_far) & (t_near > NEAR)
    return ob, dl, hb, mn, t_near, hit


_MAP_WIDTH = 512


def _as_map(values: np.ndarray) -> np.ndarray:
    """A flat coordinate array as a 2D float32 map for ``cv2.remap`` (which needs fewer than
    32767 rows and columns), padded with zeros."""
    rows = -(-len(values) // _MAP_WIDTH)
    m = np.zeros(rows * _MAP_WIDTH, np.float32)
    m[: len(values)] = values
    return m.reshape(rows, _MAP_WIDTH)


def _safe_inverse(d: np.ndarray) -> np.ndarray:
    """``1 / d`` with near-zeros replaced by a huge finite value of the same sign (``+0`` gives
    ``+1e12``), so slab tests stay NaN-free; callers pick planes by the sign of the result."""
    with np.errstate(divide="ignore"):
        huge = np.copysign(np.float32(1e12), d)
        return np.where(np.abs(d) > 1e-12, 1.0 / d, huge).astype(np.float32)


def _pick3(index: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``[a, b, c][index]`` elementwise (``np.choose``, without its slow casting)."""
    return np.where(index == 0, a, np.where(index == 1, b, c))


def _argmin3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Index (0, 1, 2) of the smallest of three arrays, elementwise."""
    return np.where((a <= b) & (a <= c), 0, np.where(b <= c, 1, 2)).astype(np.int32)


def _argmax3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Index (0, 1, 2) of the largest of three arrays, elementwise."""
    return np.where((a >= b) & (a >= c), 0, np.where(b >= c, 1, 2)).astype(np.int32)


# Which faces need their u axis reversed so that textures read left to right for a viewer
# outside the box (the room's faces, seen from inside, are the opposite): u x v must point
# towards the viewer.
_FLIP_U_OUTSIDE = np.array([[True, False], [False, True], [True, False]])


def _uv(
    p: list[np.ndarray], axis: np.ndarray, side: np.ndarray, half: np.ndarray, inward: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Face coordinates in metres from the face's top-left texel, for hit points ``p`` (three
    arrays, box frame) on the faces ``2 * axis + side``."""
    pu = np.where(axis == 0, p[1], p[0])
    pv = np.where(axis == 2, p[1], p[2])
    hu = np.where(axis == 0, half[1], half[0])
    hv = np.where(axis == 2, half[1], half[2])
    flip = _FLIP_U_OUTSIDE[axis, side.astype(np.int64)] != inward
    u = np.where(flip, hu - pu, pu + hu)
    return u, hv - pv


@dataclass(frozen=True)
class SensorState:
    """The camera effects of one frame.

    Attributes:
        gain: exposure multiplier (1 = nominal).
        blur: motion blur as a pixel displacement during the exposure, shape ``(2,)``.
        noise: standard deviation of the read noise in 8-bit levels.
        vignetting: relative darkening at the image corners.
    """

    gain: float = 1.0
    blur: tuple[float, float] = (0.0, 0.0)
    noise: float = 0.0
    vignetting: float = 0.0


def apply_sensor(image: np.ndarray, state: SensorState, rng: np.random.Generator) -> np.ndarray:
    """Camera effects on a clean rendering.

    Args:
        image: linear RGB in [0, 1], float32 ``(H, W, 3)``.
        state: the frame's exposure, blur, noise and vignetting.
        rng: the frame's noise source.

    Returns:
        RGB uint8 ``(H, W, 3)``.
    """
    img = image
    bx, by = state.blur
    length = float(np.hypot(bx, by))
    if length >= 1.0:
        k = int(np.ceil(length)) | 1
        kernel = np.zeros((k, k), np.float32)
        centre = k // 2
        ends = [(centre - bx / 2, centre - by / 2), (centre + bx / 2, centre + by / 2)]
        cv2.line(
            kernel,
            (int(round(ends[0][0] * 16)), int(round(ends[0][1] * 16))),
            (int(round(ends[1][0] * 16)), int(round(ends[1][1] * 16))),
            1.0,
            1,
            cv2.LINE_AA,
            shift=4,
        )
        kernel /= kernel.sum()
        img = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
    h, w = img.shape[:2]
    img = img * np.float32(state.gain * 255.0)
    if state.vignetting:
        img *= _vignette(h, w, state.vignetting)
    if state.noise:
        sigma = np.sqrt(np.maximum(img, 0.0) * np.float32(0.2))  # shot noise
        sigma += np.float32(state.noise)  # read noise
        sigma *= rng.standard_normal(img.shape, np.float32)
        img += sigma
    img += np.float32(0.5)
    return np.minimum(np.maximum(img, 0.0, out=img), 255.0, out=img).astype(np.uint8)


@functools.lru_cache(maxsize=8)
def _vignette(h: int, w: int, strength: float) -> np.ndarray:
    """Relative brightness ``1 - strength * r^2 / 2`` (r = 1 at the middle of the image's
    sides), float32 ``(h, w, 1)``."""
    yy, xx = np.ogrid[:h, :w]
    r2 = ((xx + 0.5 - w / 2) / (w / 2)) ** 2 + ((yy + 0.5 - h / 2) / (h / 2)) ** 2
    return (1.0 - strength * r2 / 2.0).astype(np.float32)[..., None]
