"""A tiny synthetic world, end to end: export, the project's Ego4D loaders, ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from egoloc.cli import main
from egoloc.data.ego4d.intrinsics import load_intrinsics
from egoloc.data.ego4d.mapping import link_vq3d_to_vq2d, load_mapping
from egoloc.data.ego4d.renderings import load_renderings
from egoloc.data.ego4d.vq2d import load_vq2d
from egoloc.data.ego4d.vq3d import load_vq3d
from egoloc.data.manifest import Manifest
from egoloc.data.synthetic.export import generate_world
from egoloc.data.synthetic.queries import visible_mask
from egoloc.data.synthetic.scene import SceneSettings
from egoloc.data.synthetic.settings import WorldSettings
from egoloc.data.synthetic.truth import load_clip_truth, load_world, query_object
from egoloc.errors import InputError
from egoloc.geometry.pose import invert_pose, transform_points

TINY = WorldSettings(
    scenes=1,
    clips_per_scene=2,
    frames=40,
    queries_per_clip=6,
    width=160,
    height=120,
    renderings_per_scan=6,
    scene=SceneSettings(objects=(12, 16), ppm_room=48.0, ppm_furniture=64.0, ppm_object=200.0),
)
SEED = 3


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Manifest:
    return generate_world(tmp_path_factory.mktemp("synth") / "world", SEED, TINY)


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_same_seed_same_bytes(world: Manifest, tmp_path: Path) -> None:
    again = generate_world(tmp_path / "again", SEED, TINY)
    a, b = _files(world.root), _files(again.root)
    assert a.keys() == b.keys()
    assert any(k.endswith(".jpg") for k in a) and "vq2d.json" in a
    different = [k for k in a if a[k] != b[k]]
    assert different == []


def test_other_seed_other_world(world: Manifest, tmp_path: Path) -> None:
    small = WorldSettings(
        **{**TINY.__dict__, "clips_per_scene": 1, "frames": 5, "renderings_per_scan": 0}
    )
    other = generate_world(tmp_path / "other", SEED + 1, small)
    assert (
        load_world(other)["scenes"][0]["room_size"] != load_world(world)["scenes"][0]["room_size"]
    )


def test_existing_world_is_reused_and_others_refused(world: Manifest) -> None:
    stamp = (world.root / "vq2d.json").stat().st_mtime_ns
    assert generate_world(world.root, SEED, TINY).root == world.root
    assert (world.root / "vq2d.json").stat().st_mtime_ns == stamp
    with pytest.raises(InputError, match="new folder"):
        generate_world(world.root, SEED + 1, TINY)


def test_files_load_with_the_ego4d_loaders(world: Manifest) -> None:
    vq2d = load_vq2d(world.vq2d)
    vq3d = load_vq3d(world.vq3d)
    template = load_vq3d(world.template)
    mapping = load_mapping(world.mapping)
    pairs = link_vq3d_to_vq2d(vq3d, vq2d, mapping)
    assert len(vq2d.clips) == 2 and len(vq2d.queries) >= 6
    assert vq3d.n_placeholders >= 1  # 2D-only annotations, kept as {} like the real file
    assert len(pairs) == len(vq3d.queries) == len(vq2d.queries) - 3 * vq3d.n_placeholders
    for q3, q2 in pairs:
        assert q3.key == q2.key  # index-aligned
        assert q3.object_title == q2.object_title and q3.is_annotated
    assert [q.key for q in template.queries] == [q.key for q in vq3d.queries]
    assert not any(q.is_annotated for q in template.queries)
    assert template.n_placeholders == vq3d.n_placeholders
    # every key of the real files is there
    raw = json.loads(world.vq2d.read_text())
    clip = raw["videos"][0]["clips"][0]
    assert {
        "clip_uid",
        "video_start_sec",
        "video_end_sec",
        "video_start_frame",
        "video_end_frame",
        "clip_start_sec",
        "clip_end_sec",
        "clip_start_frame",
        "clip_end_frame",
        "clip_fps",
        "annotation_complete",
        "source_clip_uid",
        "annotations",
    } <= clip.keys()
    qset = clip["annotations"][0]["query_sets"]["1"]
    assert {
        "is_valid",
        "errors",
        "warnings",
        "query_frame",
        "query_video_frame",
        "response_track",
        "object_title",
        "visual_crop",
    } <= qset.keys()
    assert {
        "frame_number",
        "x",
        "y",
        "width",
        "height",
        "rotation",
        "original_width",
        "original_height",
        "video_frame_number",
    } <= qset["visual_crop"].keys()
    info = vq2d.clips[clip["clip_uid"]]
    assert qset["query_video_frame"] == info.video_start_frame + 6 * qset["query_frame"]
    # intrinsics and renderings
    scan = vq3d.queries[0].scan_uid
    intr = load_intrinsics(world.intrinsics)[scan][(160, 120)]
    truth = load_clip_truth(world, vq3d.queries[0].key.clip_uid)
    np.testing.assert_allclose(intr.colmap_params, truth.camera.params)
    assert truth.camera.model == "RADIAL_FISHEYE"
    rend = load_renderings(world.renderings[scan].list_path)
    assert len(rend) == TINY.renderings_per_scan
    for name, centre in rend:
        assert (world.renderings[scan].images_dir / name).is_file()
        assert np.all(centre > 0) and np.all(centre < truth.room_size)
        assert 1.2 < centre[2] < 1.9
    # frames
    frames = world.frames.frame_numbers(truth.clip_uid)
    assert frames == list(range(TINY.frames))
    assert world.frames.read(truth.clip_uid, 0).shape == (120, 160, 3)


def test_response_tracks_match_rendered_visibility(world: Manifest) -> None:
    vq2d = load_vq2d(world.vq2d)
    rules = TINY.queries
    for q in vq2d.queries:
        oid = query_object(world, q.key)
        truth = load_clip_truth(world, q.key.clip_uid)
        obj = truth.object(oid)
        assert not obj.is_distractor and obj.title == q.object_title
        vis = visible_mask(truth.all_boxes[:, oid - 1], truth.visible_fraction[:, oid - 1], rules)
        frames = [b.frame_number for b in q.response_track]
        assert frames == list(range(frames[0], frames[-1] + 1))  # contiguous
        assert frames[-1] < q.query_frame
        assert vis[frames].all()
        assert not vis[frames[-1] + 1 : q.query_frame + 1].any()  # the last appearance
        assert frames[0] == 0 or not vis[frames[0] - 1]
        for b in q.response_track:
            ids = truth.ids(b.frame_number) == oid
            rows, cols = np.nonzero(ids)
            expected = [cols.min(), rows.min(), cols.max() + 1, rows.max() + 1]
            np.testing.assert_allclose(b.xyxy, expected, atol=0.01)
            assert (
                b.video_frame_number
                == vq2d.clips[q.key.clip_uid].video_start_frame + 6 * b.frame_number
            )
        crop = q.visual_crop
        assert crop.frame_number > q.query_frame
        assert truth.visible_fraction[crop.frame_number, oid - 1] >= rules.crop_fraction
        assert min(crop.width, crop.height) >= rules.crop_min_side * 120
        np.testing.assert_allclose(
            crop.xyxy, truth.all_boxes[crop.frame_number, oid - 1], atol=0.01
        )


def test_3d_boxes_project_onto_the_rendered_object(world: Manifest) -> None:
    vq3d = load_vq3d(world.vq3d)
    checked = 0
    vq2d = {q.key: q for q in load_vq2d(world.vq2d).queries}
    for q in vq3d.queries:
        oid = query_object(world, q.key)
        truth = load_clip_truth(world, q.key.clip_uid)
        obj = truth.object(oid)
        # where the object rests during the response track (it may move later)
        at = truth.object_centre(oid, vq2d[q.key].response_track[-1].frame_number)
        np.testing.assert_allclose(q.box1.center_scan, at, atol=1e-9)
        np.testing.assert_allclose(q.box1.size, obj.size)
        assert 0 < np.linalg.norm(q.box2.center_scan - at) < 0.15  # a second annotator
        np.testing.assert_allclose(q.box2.size, obj.size, rtol=0.35)
        well = np.flatnonzero(truth.visible_fraction[:, oid - 1] >= 0.9)
        assert len(well)
        for f in well:
            c = truth.camera.project(
                transform_points(
                    invert_pose(truth.T_world_cam[f]), truth.object_centre(oid, int(f))
                )
            )
            x1, y1, x2, y2 = truth.all_boxes[f, oid - 1]
            assert x1 <= c[0] <= x2 and y1 <= c[1] <= y2, (q.key, f)
            checked += 1
    assert checked > 0


def test_truth_depth_and_boxes_api(world: Manifest) -> None:
    clip_uid = next(iter(load_world(world)["clips"]))
    truth = load_clip_truth(world.root, clip_uid)
    assert truth.T_world_cam.shape == (TINY.frames, 4, 4) and truth.T_world_cam.dtype == np.float64
    depth = truth.depth(5)
    assert depth.shape == (120, 160) and depth.dtype == np.float32
    assert np.all(depth > 0.02) and np.all(depth < np.linalg.norm(truth.room_size))
    # a pixel's depth puts its point inside the room
    ray = truth.camera.unproject(np.array([80.5, 60.5]))
    point = transform_points(truth.T_world_cam[5], ray * depth[60, 80])
    assert np.all(point > -0.01) and np.all(point < truth.room_size + 0.01)
    boxes = truth.boxes(5)
    ids = truth.ids(5)
    assert set(boxes) == set(np.unique(ids[ids > 0]).tolist())
    for oid, (xyxy, frac) in boxes.items():
        assert isinstance(oid, int) and xyxy.shape == (4,) and 0 < frac <= 1
    with pytest.raises(InputError, match="frame"):
        truth.depth(TINY.frames)
    with pytest.raises(InputError, match="clip"):
        load_clip_truth(world, "no-such-clip")


def test_cli_synth(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cli"
    argv = [
        "synth",
        "--out",
        str(out),
        "--seed",
        "1",
        "--frames",
        "4",
        "--size",
        "96x72",
        "--clips-per-scene",
        "1",
        "--queries-per-clip",
        "0",
        "--renderings",
        "3",
        "--difficulty",
        "easy",
    ]
    assert main(argv) == 0
    assert "manifest.json" in capsys.readouterr().out
    m = Manifest.load(out)
    assert m.extra["settings"]["difficulty"] == "easy" and m.extra["seed"] == 1
    assert len(list((out / "clips").rglob("*.jpg"))) == 4
    assert main(["synth", "--out", str(out), "--seed", "2", "--frames", "4"]) == 2  # refused
    assert main(["synth", "--out", str(tmp_path / "x"), "--size", "96by72"]) == 2
