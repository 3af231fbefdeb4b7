"""Synthetic scenes, egocentric trajectories and query selection."""

from __future__ import annotations

import numpy as np
import pytest

from egoloc.data.synthetic.queries import (
    QueryRules,
    candidate_queries,
    select_queries,
    visible_mask,
)
from egoloc.data.synthetic.scene import SceneSettings, make_scene
from egoloc.data.synthetic.trajectory import FPS, FloorGrid, MotionSettings, make_trajectory
from egoloc.geometry.pose import rotation_angle_deg

SMALL = SceneSettings(objects=(10, 14), ppm_room=32.0, ppm_furniture=48.0, ppm_object=160.0)


@pytest.fixture(scope="module", params=[0, 1, 2])
def scene(request):
    return make_scene(np.random.default_rng([7, request.param]), SMALL)


def test_room_and_furniture_sizes(scene) -> None:
    L, W, H = scene.room_size
    assert 3.0 <= L <= 8.0 and 3.0 <= W <= 8.0 and 2.4 <= H <= 3.0
    assert scene.furniture
    for f in scene.furniture:
        x0, y0, x1, y1 = f.footprint
        assert 0.0 <= x0 < x1 <= L and 0.0 <= y0 < y1 <= W
        assert 0.5 < f.height < 2.1
    for box in scene.boxes[1:]:
        lo, hi = box.corners().min(axis=0), box.corners().max(axis=0)
        assert np.all(lo >= -1e-9) and np.all(hi <= scene.room_size + 1e-9), box.name


def test_objects_rest_on_surfaces_without_overlap(scene) -> None:
    lo, hi = SMALL.objects
    assert lo <= len(scene.objects) <= hi
    assert [o.object_id for o in scene.objects] == list(range(1, len(scene.objects) + 1))
    for o in scene.objects:
        assert 0.05 <= o.size.max() <= 0.40, o.title
        bottom = o.centre[2] - o.size[2] / 2
        resting = [
            s
            for s in scene.surfaces
            if s.support == o.support
            and abs(s.z - bottom) < 1e-9
            and s.rect[0] <= o.centre[0] <= s.rect[2]
            and s.rect[1] <= o.centre[1] <= s.rect[3]
        ]
        assert resting, f"object {o.object_id} ({o.title}) floats"
        assert all(o.size[2] <= s.clearance for s in resting)
    for a in scene.objects:
        for b in scene.objects:
            if (
                a.object_id < b.object_id
                and abs(a.centre[2] - a.size[2] / 2 - (b.centre[2] - b.size[2] / 2)) < 1e-9
            ):
                ra, rb = np.hypot(*a.size[:2]) / 2, np.hypot(*b.size[:2]) / 2
                assert np.hypot(*(a.centre[:2] - b.centre[:2])) >= ra + rb, (
                    a.object_id,
                    b.object_id,
                )


def test_distractors_look_alike_but_differ(scene) -> None:
    distractors = [o for o in scene.objects if o.is_distractor]
    assert distractors
    boxes = {b.object_id: b for b in scene.boxes if b.object_id}
    for d in distractors:
        src = scene.objects[d.lookalike_of - 1]
        assert not src.is_distractor
        assert d.title == src.title
        np.testing.assert_array_equal(d.size, src.size)
        assert any(
            not np.array_equal(a, b)
            for a, b in zip(boxes[d.object_id].textures, boxes[src.object_id].textures, strict=True)
        )


def test_scene_is_a_function_of_its_seed() -> None:
    a = make_scene(np.random.default_rng([7, 0]), SMALL)
    b = make_scene(np.random.default_rng([7, 0]), SMALL)
    c = make_scene(np.random.default_rng([7, 5]), SMALL)
    assert len(a.boxes) == len(b.boxes)
    for x, y in zip(a.boxes, b.boxes, strict=True):
        np.testing.assert_array_equal(x.centre, y.centre)
        assert all(np.array_equal(s, t) for s, t in zip(x.textures, y.textures, strict=True))
    assert not np.array_equal(a.room_size, c.room_size)


def test_a_free_table_too_long_for_its_room_is_redrawn() -> None:
    """Scene 11 of world seed 1002 draws free-standing tables longer than its 3.84 m room
    leaves a walkway for (the layout used to fail inside numpy); it is made, and whatever
    stands off the walls keeps 1.3 m around it."""
    from egoloc.data.synthetic.export import world_scene
    from egoloc.data.synthetic.settings import WorldSettings

    scene = world_scene(1002, 11, WorldSettings(scenes=12))
    length, width = scene.room_size[:2]
    assert min(length, width) < 2.6 + 1.4  # too small for the longest table
    for f in scene.furniture:
        x0, y0, x1, y1 = f.footprint
        gap = min(x0, y0, length - x1, width - y1)
        assert gap < 1e-6 or gap >= 1.3 - 1e-6, (f.name, f.footprint)


def test_trajectory_is_egocentric_and_sfm_friendly(scene) -> None:
    motion = MotionSettings(walk_speed=0.7, max_turn_speed=100.0)
    T = make_trajectory(scene, 120, np.random.default_rng(3), motion)
    assert T.shape == (120, 4, 4)
    eye = T[:, :3, 3]
    L, W, _ = scene.room_size
    assert np.all(
        (eye[:, 0] > 0.3) & (eye[:, 0] < L - 0.3) & (eye[:, 1] > 0.3) & (eye[:, 1] < W - 0.3)
    )
    assert np.all((eye[:, 2] > 1.45) & (eye[:, 2] < 1.75))
    for f in scene.furniture:
        x0, y0, x1, y1 = f.footprint
        inside = (
            (eye[:, 0] > x0 - 0.25)
            & (eye[:, 0] < x1 + 0.25)
            & (eye[:, 1] > y0 - 0.25)
            & (eye[:, 1] < y1 + 0.25)
        )
        assert not inside.any(), f.name
    np.testing.assert_allclose(
        T[:, :3, :3].transpose(0, 2, 1) @ T[:, :3, :3],
        np.broadcast_to(np.eye(3), (120, 3, 3)),
        atol=1e-9,
    )
    turn = rotation_angle_deg(T[1:, :3, :3], T[:-1, :3, :3])
    assert turn.max() <= motion.max_turn_speed / FPS + 4.0  # + roll of the head
    step = np.linalg.norm(np.diff(eye[:, :2], axis=0), axis=1)
    assert step.max() <= np.pi / 2 * motion.walk_speed / FPS + 0.05  # eased walking + sway
    # the wearer looks down at surfaces a good part of the time, and walks a fair distance
    forward_z = T[:, 2, 2]
    assert (forward_z < -0.4).mean() > 0.2
    assert step.sum() > 2.0


def test_floor_grid_paths_avoid_furniture(scene) -> None:
    grid = FloorGrid(scene)
    free = np.argwhere(grid.free)
    rng = np.random.default_rng(0)
    for _ in range(5):
        a, b = (grid.centre(tuple(free[rng.integers(len(free))])) for _ in range(2))
        path = grid.path(a, b)
        assert path is not None
        np.testing.assert_allclose(path[0], a)
        np.testing.assert_allclose(path[-1], b)
        assert all(grid.line_free(p, q) for p, q in zip(path[:-1], path[1:], strict=True))


def _track(F: int, frames: dict[int, tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (F, 1, 4) and fractions (F, 1): ``frames[f] = (fraction, side)``."""
    boxes = np.full((F, 1, 4), np.nan, np.float32)
    fractions = np.zeros((F, 1), np.float32)
    for f, (frac, side) in frames.items():
        boxes[f, 0] = (10, 10, 10 + side, 10 + side)
        fractions[f, 0] = frac
    return boxes, fractions


def test_queries_known_answer() -> None:
    # visible at 1-3 (small), hidden 4-6, well visible 7-8, hidden 9-11; a 2-pixel box at 0
    frames = {
        0: (0.9, 2.0),
        1: (0.5, 10.0),
        2: (0.5, 10.0),
        3: (0.5, 10.0),
        7: (0.9, 30.0),
        8: (0.9, 30.0),
    }
    boxes, fractions = _track(12, frames)
    rules = QueryRules(min_fraction=0.1, min_side=4.0, crop_fraction=0.7, crop_min_side=0.05)
    np.testing.assert_array_equal(
        visible_mask(boxes[:, 0], fractions[:, 0], rules), [0, 1, 1, 1, 0, 0, 0, 1, 1, 0, 0, 0]
    )
    cands = candidate_queries(1, boxes, fractions, 100.0, rules)
    assert len(cands) == 1  # after the second run no crop frame follows
    (start, stop), qframes, crops = cands[0]
    assert (start, stop) == (1, 4) and qframes == [4, 5, 6] and crops.tolist() == [7, 8]
    queries = select_queries([1], boxes, fractions, 3, 100.0, np.random.default_rng(0), rules)
    assert len(queries) == 1
    q = queries[0]
    assert q.object_id == 1 and q.track_frames.tolist() == [1, 2, 3] and q.query_frame in (4, 5, 6)
    assert q.crop_frame in (7, 8)
    np.testing.assert_array_equal(q.crop_box, boxes[q.crop_frame, 0])
    np.testing.assert_array_equal(q.track_boxes, boxes[1:4, 0])
    # a crop must be big relative to the image: at 1000 pixels, 30-pixel boxes are too small
    assert candidate_queries(1, boxes, fractions, 1000.0, rules) == []
