"""The synthetic ray caster on hand-built scenes with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from egoloc.data.synthetic.render import Renderer, SensorState, apply_sensor
from egoloc.data.synthetic.scene import Box, Lighting, Scene, SceneObject, face_textures
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import invert_pose, look_at, transform_points

ROOM = np.array([4.0, 3.0, 2.5])
EYE = np.array([1.0, 1.5, 1.2])


def _halves(face: int, h: int, w: int) -> np.ndarray:
    """A texture dark on its left half (u < 1/2) and bright on its right half."""
    tex = np.full((h, w, 3), 200, np.uint8)
    tex[:, : w // 2] = 40
    return tex


def _box(name: str, kind: str, lo, hi, object_id: int = 0) -> Box:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return Box(
        name, kind, (lo + hi) / 2, hi - lo, 0.0, face_textures(hi - lo, 64.0, _halves), object_id
    )


def _scene(with_occluder: bool) -> Scene:
    boxes = [
        _box("room", "room", (0, 0, 0), ROOM),
        _box("object_1", "object", (2.4, 1.4, 1.1), (2.6, 1.6, 1.3), 1),
    ]
    if with_occluder:
        boxes.append(_box("post", "furniture", (1.8, 1.3, 0.0), (1.85, 1.48, 2.0)))
    obj = SceneObject(1, "cube", boxes[1].centre, boxes[1].size, 0.0, "air", False, 0, "plain")
    light = Lighting(1.0, np.array([0.0, 0.0, 1.0]), 0.0, np.array([2.0, 1.5, 2.4]), 0.0)
    return Scene("Test", ROOM, tuple(boxes), (), (obj,), light, ())


def _pose() -> np.ndarray:
    return look_at(EYE, EYE + [1.0, 0.0, 0.0])


CAMERAS = {
    "pinhole": Camera.pinhole(100.0, 100.0, 80.0, 60.0, 160, 120),
    "fisheye": Camera.radial_fisheye(75.0, 80.0, 60.0, 0.3, 0.2, 160, 120),
}


def _pixels(camera: Camera) -> np.ndarray:
    """Every pixel centre, shape ``(H, W, 2)``."""
    jj, ii = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    return np.stack([jj, ii], axis=-1)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_every_pixel_lands_on_a_surface_and_projects_back(name: str) -> None:
    camera = CAMERAS[name]
    T = _pose()
    res = Renderer(_scene(False), camera).render(T)
    pixels = _pixels(camera)
    points_cam = camera.unproject(pixels) * res.depth[..., None]
    world = transform_points(T, points_cam)
    # on a room wall, or on the object's box
    room_gap = np.min(np.abs(np.concatenate([world, ROOM - world], axis=-1)), axis=-1)
    lo, hi = np.array([2.4, 1.4, 1.1]), np.array([2.6, 1.6, 1.3])
    inside = np.all((world >= lo - 1e-4) & (world <= hi + 1e-4), axis=-1)
    box_gap = np.min(np.abs(np.concatenate([world - lo, hi - world], axis=-1)), axis=-1)
    on_object = inside & (box_gap < 1e-4)
    assert np.all((room_gap < 1e-4) | on_object)
    np.testing.assert_array_equal(res.ids == 1, on_object)
    back = camera.project(transform_points(invert_pose(T), world))
    np.testing.assert_allclose(back, pixels, atol=1e-3)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_depth_is_z_depth_of_the_ray_hit(name: str) -> None:
    camera = CAMERAS[name]
    res = Renderer(_scene(False), camera).render(_pose())
    # the object's front face is the plane x = 2.4, perpendicular to the optical axis: every
    # pixel on it has z-depth 2.4 - 1.0, wherever it is in the image
    assert np.all(res.ids[res.ids == 1] == 1)
    np.testing.assert_allclose(res.depth[res.ids == 1], 1.4, atol=1e-5)
    # points on that face project to pixels of the object with that depth
    ys, zs = np.meshgrid(np.linspace(1.42, 1.58, 5), np.linspace(1.12, 1.28, 5))
    face = np.stack([np.full(ys.size, 2.4), ys.ravel(), zs.ravel()], axis=-1)
    px = camera.project(transform_points(invert_pose(_pose()), face))
    cols, rows = np.floor(px[:, 0]).astype(int), np.floor(px[:, 1]).astype(int)
    assert np.all(res.ids[rows, cols] == 1)
    np.testing.assert_allclose(res.depth[rows, cols], 1.4, atol=1e-5)
    # the far wall x = 4 is at z-depth 3 at every pixel that sees it
    far = ~(res.ids == 1)
    world = transform_points(_pose(), camera.unproject(_pixels(camera)) * res.depth[..., None])
    on_far_wall = far & (np.abs(world[..., 0] - 4.0) < 1e-4)
    assert on_far_wall.sum() > 100
    np.testing.assert_allclose(res.depth[on_far_wall], 3.0, atol=1e-5)


def test_box_and_visible_fraction_against_an_occluder() -> None:
    camera = CAMERAS["fisheye"]
    clear = Renderer(_scene(False), camera).render(_pose())
    hidden = Renderer(_scene(True), camera).render(_pose())
    # alone, every covered pixel is visible
    assert clear.visible[0] == clear.unoccluded[0] > 80
    assert clear.visible_fraction[0] == 1.0
    # the occluder hides part of it; the unoccluded count is the same rays cast at it alone
    assert hidden.unoccluded[0] == clear.visible[0]
    assert 0 < hidden.visible[0] < clear.visible[0]
    np.testing.assert_allclose(hidden.visible_fraction[0], hidden.visible[0] / clear.visible[0])
    for res in (clear, hidden):
        rows, cols = np.nonzero(res.ids == 1)
        assert res.visible[0] == len(rows)
        np.testing.assert_array_equal(
            res.boxes[0], [cols.min(), rows.min(), cols.max() + 1, rows.max() + 1]
        )
    # the object's centre projects inside its box when fully visible
    c = camera.project(transform_points(invert_pose(_pose()), np.array([2.5, 1.5, 1.2])))
    x1, y1, x2, y2 = clear.boxes[0]
    assert x1 <= c[0] <= x2 and y1 <= c[1] <= y2


def test_out_of_view_object_has_no_box() -> None:
    res = Renderer(_scene(False), CAMERAS["pinhole"]).render(look_at(EYE, EYE - [1.0, 0.0, 0.0]))
    assert res.visible[0] == 0 and res.unoccluded[0] == 0
    assert np.all(np.isnan(res.boxes[0]))
    assert res.visible_fraction[0] == 0.0


def test_textures_are_not_mirrored() -> None:
    """Each face's texture reads left to right seen from where it can be seen: the dark half
    (u < 1/2) is on the left of the image, for the room's far wall (seen from inside) and
    for the object's front face (seen from outside)."""
    res = Renderer(_scene(False), CAMERAS["pinhole"]).render(_pose())
    grey = res.image.mean(axis=-1)
    rows, cols = np.nonzero(res.ids == 1)
    obj = grey[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
    half = obj.shape[1] // 2
    assert obj[:, : half - 1].mean() < 0.5 * obj[:, half + 1 :].mean()
    # the far wall x = 4, seen from inside looking +x, has +y on the image's left: its dark
    # half must be there
    camera = CAMERAS["pinhole"]
    world = transform_points(_pose(), camera.unproject(_pixels(camera)) * res.depth[..., None])
    wall = (np.abs(world[..., 0] - 4.0) < 1e-4) & (res.ids == 0)
    left, right = wall & (world[..., 1] > 1.6), wall & (world[..., 1] < 1.4)
    assert left.sum() > 100 and right.sum() > 100
    assert grey[left].mean() < 0.5 * grey[right].mean()


def test_camera_without_rays_everywhere_is_refused() -> None:
    # a strong negative k1 folds the fisheye: the image corners have no preimage
    folded = Camera.radial_fisheye(75.0, 80.0, 60.0, -0.6, 0.0, 160, 120)
    with pytest.raises(ValueError, match="without a ray"):
        Renderer(_scene(False), folded)


def test_sensor_blur_noise_and_gain() -> None:
    img = np.zeros((21, 21, 3), np.float32)
    img[10, 10] = 1.0
    clean = apply_sensor(img, SensorState(), np.random.default_rng(0))
    assert clean[10, 10, 0] == 255 and clean.sum() == 3 * 255
    blurred = apply_sensor(img, SensorState(blur=(8.0, 0.0)), np.random.default_rng(0)).astype(int)
    rows, cols = np.nonzero(blurred[..., 0])
    assert set(rows) == {10} and cols.min() <= 7 and cols.max() >= 13  # spread along x only
    dim = apply_sensor(
        np.full((4, 4, 3), 0.5, np.float32), SensorState(gain=0.5), np.random.default_rng(0)
    )
    assert np.all(dim == 64)
    a = apply_sensor(
        np.full((8, 8, 3), 0.5, np.float32), SensorState(noise=3.0), np.random.default_rng(1)
    )
    b = apply_sensor(
        np.full((8, 8, 3), 0.5, np.float32), SensorState(noise=3.0), np.random.default_rng(1)
    )
    np.testing.assert_array_equal(a, b)
    assert a.std() > 1.0
