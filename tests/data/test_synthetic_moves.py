"""Objects that move: a medium world whose queried objects are carried elsewhere twice, its
renderings and ground truth following them; easy worlds keep everything in place."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from egoloc.data.ego4d.vq2d import load_vq2d
from egoloc.data.ego4d.vq3d import load_vq3d
from egoloc.data.manifest import Manifest
from egoloc.data.synthetic.export import GENERATOR, generate_world, world_hash, world_scene
from egoloc.data.synthetic.moves import (
    MIN_SHIFT,
    MovePlan,
    Placement,
    interleave,
    moved_queries,
)
from egoloc.data.synthetic.queries import Query, QueryRules, visible_mask
from egoloc.data.synthetic.scene import SceneSettings
from egoloc.data.synthetic.settings import WorldSettings
from egoloc.data.synthetic.truth import (
    ClipTruth,
    load_clip_truth,
    load_world,
    query_moved,
    query_object,
)
from egoloc.diagnostics import classify, wrong_cause_counts
from egoloc.geometry.pose import transform_points
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.geometry.sim3 import Sim3
from egoloc.pipeline import ClipResult, Dataset
from egoloc.utils.io import settings_hash
from egoloc.vq3d import QueryLocation

MOVING = WorldSettings(
    scenes=1,
    clips_per_scene=1,
    frames=100,
    queries_per_clip=6,
    difficulty="medium",
    width=160,
    height=120,
    renderings_per_scan=0,
    scene=SceneSettings(objects=(12, 16), ppm_room=48.0, ppm_furniture=64.0, ppm_object=200.0),
)
SEED = 3


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Manifest:
    return generate_world(tmp_path_factory.mktemp("moving") / "world", SEED, MOVING)


def _moved(world: Manifest) -> list:
    return [q for q in load_vq2d(world.vq2d).queries if query_moved(world, q.key)]


def _points_on_object(truth: ClipTruth, oid: int, frame: int) -> np.ndarray:
    """The scan-frame points of the object's pixels in a frame (depth map back-projected),
    shape ``(P, 3)``."""
    ids = truth.ids(frame) == oid
    rows, cols = np.nonzero(ids)
    rays = truth.camera.unproject(np.stack([cols + 0.5, rows + 0.5], axis=-1))
    return transform_points(truth.T_world_cam[frame], rays * truth.depth(frame)[ids][:, None])


def _inside(points: np.ndarray, place: Placement, size: np.ndarray, tol: float) -> bool:
    c, s = np.cos(place.yaw), np.sin(place.yaw)
    local = (points - place.centre) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return bool(np.all(np.abs(local) <= size / 2 + tol))


def test_moved_objects_are_seen_at_three_places(world: Manifest) -> None:
    moved = _moved(world)
    assert moved, "the test world should have a moved query"
    vq2d = load_vq2d(world.vq2d)
    assert len(moved) < len(vq2d.queries)  # and queries of objects that stay put
    for q in moved:
        oid = query_object(world, q.key)
        truth = load_clip_truth(world, q.key.clip_uid)
        obj = truth.object(oid)
        assert obj.moved and len(obj.placements) == 3
        first, second, third = obj.placements
        assert (first.start, first.stop, second.stop, third.stop) == (
            0,
            second.start,
            third.start,
            truth.n_frames,
        )
        np.testing.assert_array_equal(first.centre, obj.centre)  # the scan's place
        for a, b in ((first, second), (second, third), (first, third)):
            assert np.linalg.norm(a.centre - b.centre) >= MIN_SHIFT
        m1, m2 = second.start, third.start
        track = [b.frame_number for b in q.response_track]
        assert m1 <= track[0] and track[-1] < q.query_frame < m2 <= q.visual_crop.frame_number
        vis = visible_mask(truth.all_boxes[:, oid - 1], truth.visible_fraction[:, oid - 1])
        assert vis[:m1].any()  # an older sighting at the first place
        # the object's pixels lie on its box where it is at that frame, not elsewhere
        sighting = int(np.flatnonzero(vis[:m1])[-1])
        for frame, place in (
            (sighting, first),
            (track[len(track) // 2], second),
            (q.visual_crop.frame_number, third),
        ):
            assert truth.placement(oid, frame) is place
            np.testing.assert_array_equal(truth.object_centre(oid, frame), place.centre)
            points = _points_on_object(truth, oid, frame)
            assert len(points) and _inside(points, place, obj.size, 0.02), frame
            others = [p for p in obj.placements if p is not place]
            assert not any(_inside(points, p, obj.size, 0.02) for p in others)
        # nobody sees it move: not visible in the frames around each move
        for m in (m1, m2):
            assert np.all(np.isnan(truth.all_boxes[m - 1 : m + 1, oid - 1]))
            assert not (truth.ids(m - 1) == oid).any() and not (truth.ids(m) == oid).any()


def test_vq3d_truth_is_the_place_of_the_response_track(world: Manifest) -> None:
    vq3d = load_vq3d(world.vq3d)
    moved = 0
    for q in vq3d.queries:
        oid = query_object(world, q.key)
        truth = load_clip_truth(world, q.key.clip_uid)
        obj = truth.object(oid)
        assert obj.moved == query_moved(world, q.key)
        place = obj.placements[1] if obj.moved else obj.placements[0]
        np.testing.assert_allclose(q.box1.center_scan, place.centre, atol=1e-9)
        assert np.linalg.norm(q.box2.center_scan - place.centre) < 0.15
        moved += obj.moved
    assert moved >= 1


def test_diagnostics_tell_a_moved_objects_answers_by_the_place_they_land_on(
    world: Manifest,
) -> None:
    dataset = Dataset.from_manifest(world)
    links = dataset.links
    moved = [(q3, q2) for q3, q2 in links if query_moved(world, q2.key)]
    still = [(q3, q2) for q3, q2 in links if not query_moved(world, q2.key)]
    assert moved and len(still) >= 2
    (m3, m2), (s3, s2), (n3, n2) = moved[0], still[0], still[1]
    clip = m2.key.clip_uid
    obj = load_clip_truth(world, clip).object(query_object(world, m2.key))
    later = obj.placements[2].centre  # where the visual crop shows it, after the query frame
    answers = {
        m2.key: QueryLocation(later, None, None, "metres"),
        s2.key: QueryLocation(s3.box1.center_scan, None, None, "metres"),
        n2.key: QueryLocation(None, None, None, "metres", reason="no depth in any view"),
    }
    _, per_query = classify(dataset, [ClipResult(clip, answers, {}, None, None, {})])
    wrong, ok, no_depth = per_query[m3.key], per_query[s3.key], per_query[n3.key]
    assert wrong["moved"] and not ok["moved"] and not no_depth["moved"]
    assert wrong["class"] == "wrong_object" and wrong["wrong_place"] == "later_place"
    assert wrong["l2"] == pytest.approx(np.linalg.norm(later - m3.box1.center_scan))
    assert ok["class"] == "ok" and ok["l2"] == pytest.approx(0) and ok["wrong_place"] is None
    assert no_depth["class"] == "no_depth" and no_depth["l2"] is None
    assert wrong["wrong_cause"] is None  # no clip-level decision
    # a decision on registered poses that had the true place among its hypotheses and chose
    # the later one passed it over; one that had only the later one never gathered there
    poses = ClipPoses.unposed(range(3), None)
    poses.sim3 = Sim3.identity()

    def decided(*centres):
        hypotheses = [SimpleNamespace(centre=np.asarray(c)) for c in centres]
        result = ClipResult(clip, answers, {}, poses, None, {})
        result.decisions[m2.key] = SimpleNamespace(hypotheses=hypotheses, rule="crop_cluster")
        return classify(dataset, [result])[1][m3.key]

    passed = decided(later, m3.box1.center_scan + 0.05)
    assert passed["truth_rank"] == 1 and passed["wrong_cause"] == "passed_over"
    assert wrong_cause_counts({m3.key: passed})["moved"] == {"passed_over": 1, "not_gathered": 0}
    alone = decided(later)
    assert alone["truth_rank"] is None and alone["wrong_cause"] == "not_gathered"
    poses.sim3 = None  # hypotheses in reconstruction units: not compared with the truth
    assert decided(later, m3.box1.center_scan)["wrong_cause"] is None


def test_new_places_rest_on_surfaces_clear_of_everything(world: Manifest) -> None:
    scene = world_scene(SEED, 0, MOVING)
    (clip_uid,) = load_world(world)["clips"]
    truth = load_clip_truth(world, clip_uid)
    footprints = [f.footprint for f in scene.furniture]
    eyes = truth.T_world_cam[:, :3, 3]

    def foot(o, p: Placement) -> tuple[np.ndarray, float]:
        return np.append(p.centre[:2], p.centre[2] - o.size[2] / 2), np.hypot(*o.size[:2]) / 2

    spots = [(o.object_id, *foot(o, p)) for o in truth.objects for p in o.placements]
    moved = [o for o in truth.objects if o.moved]
    assert moved
    for o in moved:
        for p in o.placements[1:]:
            (c, r) = foot(o, p)
            surfaces = [s for s in scene.surfaces if s.support == p.support]
            assert any(
                abs(s.z - c[2]) < 1e-9
                and s.rect[0] <= c[0] - r
                and c[0] + r <= s.rect[2]
                and s.rect[1] <= c[1] - r
                and c[1] + r <= s.rect[3]
                for s in surfaces
            )
            for oid, c2, r2 in spots:
                if oid != o.object_id and abs(c2[2] - c[2]) < 0.05:
                    assert np.hypot(*(c[:2] - c2[:2])) >= r + r2, (o.object_id, oid)
            if p.support == "floor":
                for x0, y0, x1, y1 in footprints:
                    assert c[0] + r <= x0 or x1 <= c[0] - r or c[1] + r <= y0 or y1 <= c[1] - r
                assert np.min(np.hypot(*(eyes[:, :2] - c[:2]).T)) > r


def test_easy_worlds_do_not_move(tmp_path: Path) -> None:
    easy = WorldSettings(**{**MOVING.__dict__, "difficulty": "easy"})
    world = generate_world(tmp_path / "easy", SEED, easy)
    data = load_world(world)
    assert all("placements" not in c for c in data["clips"].values())
    assert all("moved" not in q for q in data["queries"])
    (clip_uid,) = data["clips"]
    truth = load_clip_truth(world, clip_uid)
    for o in truth.objects:
        assert not o.moved and o.placements[0].centre is o.centre
        assert (o.placements[0].start, o.placements[0].stop) == (0, easy.frames)
    assert not any(query_moved(world, q.key) for q in load_vq2d(world.vq2d).queries)
    # the fingerprint of worlds that do not move is what it was before objects moved
    assert world.extra["world_hash"] == settings_hash(GENERATOR, 1, SEED, easy)
    assert world_hash(SEED, MOVING) != settings_hash(GENERATOR, 1, SEED, MOVING)


@pytest.mark.slow
def test_a_moving_world_is_a_function_of_its_seed(world: Manifest, tmp_path: Path) -> None:
    again = generate_world(tmp_path / "again", SEED, MOVING)

    def files(root: Path) -> dict[Path, bytes]:
        return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    a, b = files(world.root), files(again.root)
    assert a.keys() == b.keys() and [f for f in a if a[f] != b[f]] == []


def _box_track(n: int, seen: dict[int, tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """One object's boxes ``(n, 1, 4)`` and fractions ``(n, 1)``: ``frame -> (fraction,
    side)``."""
    boxes = np.full((n, 1, 4), np.nan, np.float32)
    fractions = np.zeros((n, 1), np.float32)
    for f, (frac, side) in seen.items():
        boxes[f, 0] = (10, 10, 10 + side, 10 + side)
        fractions[f, 0] = frac
    return boxes, fractions


def _plan(m1: int, m2: int, n: int) -> MovePlan:
    """Object 1 moved at ``m1`` and ``m2`` (where to does not matter here)."""
    here = np.zeros(3)
    return MovePlan(
        1,
        (
            Placement(0, m1, here, 0.0, "floor"),
            Placement(m1, m2, here, 0.0, "floor"),
            Placement(m2, n, here, 0.0, "floor"),
        ),
    )


def test_moved_queries_known_answer() -> None:
    # seen at the first place in 1-2; moved at 4; seen at the second place in 6-7 and 10-11;
    # moved at 14; a crop at the third place in 16-17
    seen = {f: (0.5, 10.0) for f in (1, 2, 6, 7, 10, 11)} | {16: (0.9, 30.0), 17: (0.9, 30.0)}
    boxes, fractions = _box_track(20, seen)
    rules = QueryRules()
    tracks = set()
    for seed in range(20):
        rng = np.random.default_rng(seed)
        (q,) = moved_queries([_plan(4, 14, 20)], boxes, fractions, 100.0, rng, rules)
        track = tuple(q.track_frames.tolist())
        # the last run before the query frame, the query before the second move
        assert (track, q.query_frame) in {((6, 7), 8), ((6, 7), 9), ((10, 11), 12), ((10, 11), 13)}
        assert q.moved and q.crop_frame in (16, 17)
        np.testing.assert_array_equal(q.track_boxes, boxes[list(track), 0])
        tracks.add(track)
    assert tracks == {(6, 7), (10, 11)}
    # not seen at the first place before the first move, or no crop after the second: none
    rng = np.random.default_rng(0)
    assert moved_queries([_plan(1, 14, 20)], boxes, fractions, 100.0, rng, rules) == []
    assert moved_queries([_plan(4, 18, 20)], boxes, fractions, 100.0, rng, rules) == []


def test_moved_queries_are_spread_over_the_annotations() -> None:
    def query(i: int, moved: bool) -> Query:
        return Query(i, 0, np.zeros(0, int), np.zeros((0, 4)), 1, np.zeros(4), moved)

    moved = [query(i, True) for i in range(3)]
    others = [query(i, False) for i in range(3, 9)]
    for seed in range(10):
        order = interleave(moved, others, np.random.default_rng(seed))
        assert [q.object_id for q in order if q.moved] == [0, 1, 2]
        assert [q.object_id for q in order if not q.moved] == list(range(3, 9))
        assert [sum(q.moved for q in order[i : i + 3]) for i in (0, 3, 6)] == [1, 1, 1]
    assert interleave([], others, np.random.default_rng(0)) == others
