"""Unit tests of the SfM stage's pieces that need no reconstruction: the result type, pose
estimation from 2D-3D correspondences, correspondences through database matches, resuming."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pycolmap
import pytest

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import look_at, rotation_angle_deg
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.database import (
    database_intact,
    database_readable,
    frame_image_ids,
    frame_items,
    link_images,
    open_database,
    writing_database,
)
from egoloc.geometry.sfm.features import extract_features, initial_camera
from egoloc.geometry.sfm.localization import (
    Reference,
    correspondences_2d3d,
    estimate_pose,
    pair_matches,
    triangulated_correspondences,
)
from egoloc.geometry.sfm.mapping import focal_groups, pool_intrinsics
from egoloc.geometry.sfm.matching import choose_map_frames, map_frame_pairs, sequential_pairs
from egoloc.geometry.sfm.record import ClipPoses, PosedFrame, assemble_poses
from egoloc.geometry.sfm.steps import StepLog
from egoloc.geometry.sim3 import Sim3
from egoloc.utils.io import write_json

FISHEYE = Camera.radial_fisheye(160.0, 160.0, 120.0, 0.05, -0.01, 320, 240)


def _two_frame_poses() -> ClipPoses:
    """Frames 3, 5, 9; 3 and 9 posed (model 0 and 1), 5 not; four points."""
    T3 = look_at([0.0, 0.0, 1.5], [1.0, 0.0, 1.5])
    T9 = look_at([0.5, 0.2, 1.5], [1.0, 1.0, 1.2])
    posed = {
        3: PosedFrame(
            T3,
            "mapper",
            0,
            np.array([4, 7]),
            np.array([[10.5, 20.5], [30.5, 40.5]]),
            np.array([0, 1]),
        ),
        9: PosedFrame(
            T9, "localized", 1, np.array([2]), np.array([[50.0, 60.0]]), np.array([3]), 0.5
        ),
    }
    points = np.arange(12, dtype=float).reshape(4, 3)
    return assemble_poses(np.array([9, 3, 5]), posed, points, np.array([0, 0, 1, 1]), FISHEYE)


def test_clip_poses_accessors() -> None:
    poses = _two_frame_poses()
    assert poses.frame_numbers.tolist() == [3, 5, 9]
    assert poses.source.tolist() == ["mapper", "none", "localized"]
    assert poses.pose(5) is None
    np.testing.assert_allclose(poses.pose(3), look_at([0.0, 0.0, 1.5], [1.0, 0.0, 1.5]))
    assert np.isnan(poses.T_world_cam[1]).all()
    pixels, ids = poses.observations(3)
    np.testing.assert_array_equal(pixels, [[10.5, 20.5], [30.5, 40.5]])
    np.testing.assert_array_equal(ids, [0, 1])
    assert poses.observations(5)[0].shape == (0, 2)
    assert poses.num_inliers.tolist() == [2, 0, 1]
    assert np.isnan(poses.inlier_ratio[0]) and poses.inlier_ratio[2] == 0.5
    assert poses.model_id.tolist() == [0, -1, 1]
    with pytest.raises(KeyError):
        poses.pose(4)
    s = poses.summary()
    assert (s["mapper"], s["localized"], s["none"], s["models"]) == (1, 1, 1, 2)
    assert not poses.registered and poses.units == "reconstruction"


def test_unpose_drops_pose_and_observations() -> None:
    poses = _two_frame_poses().unpose(np.array([True, False, False]))
    assert poses.source.tolist() == ["none", "none", "localized"]
    assert poses.observations(3)[1].shape == (0,)
    np.testing.assert_array_equal(poses.observations(9)[1], [3])
    assert poses.num_inliers.tolist() == [0, 0, 1]
    assert len(poses.points3d) == 4  # points are kept


def test_save_load_round_trip(tmp_path) -> None:
    poses = _two_frame_poses()
    poses.sim3 = Sim3(2.0, np.eye(3), np.array([1.0, 2.0, 3.0]))
    poses.sim3_residual = 0.05
    poses.units = "metres"
    poses.timings = {"mapping": 1.5}
    poses.report = {"models": [{"model": 0}]}
    poses.settings_hash = "abc"
    poses.save(tmp_path)
    back = ClipPoses.load(tmp_path)
    for name in (
        "frame_numbers",
        "source",
        "num_inliers",
        "model_id",
        "obs_offsets",
        "obs_point_ids",
        "obs_keypoints",
        "point_model_id",
    ):
        np.testing.assert_array_equal(getattr(back, name), getattr(poses, name), err_msg=name)
    np.testing.assert_array_equal(back.T_world_cam, poses.T_world_cam)
    np.testing.assert_array_equal(back.points3d, poses.points3d)
    np.testing.assert_array_equal(back.inlier_ratio, poses.inlier_ratio)
    assert back.camera == FISHEYE and back.sim3 == poses.sim3 and back.registered
    assert (back.sim3_residual, back.units, back.timings, back.report, back.settings_hash) == (
        0.05,
        "metres",
        {"mapping": 1.5},
        {"models": [{"model": 0}]},
        "abc",
    )


def test_frame_cameras_travel_with_their_frames(tmp_path) -> None:
    """A frame with intrinsics of its own keeps them through unposing others, a save and a
    load; unposing it drops them, and every other frame has the clip's."""
    own = Camera.radial_fisheye(200.0, 200.0, 120.0, 0.02, 0.0, 320, 240)
    base = _two_frame_poses()
    records = {3: PosedFrame(base.pose(3), "mapper", 0, np.zeros(0, int), np.zeros((0, 2)),
                             np.zeros(0, int), camera=own)}  # fmt: skip
    poses = assemble_poses(base.frame_numbers, records, base.points3d, base.point_model_id,
                           FISHEYE)  # fmt: skip
    assert poses.frame_cameras == {3: own}
    assert poses.camera_of(3) == own and poses.camera_of(5) == FISHEYE
    poses.save(tmp_path)
    back = ClipPoses.load(tmp_path)
    assert back.frame_cameras == {3: own} and back.camera == FISHEYE
    assert back.unpose(back.frame_numbers == 3).frame_cameras == {}
    meta = json.loads((tmp_path / "poses.json").read_text())
    meta["frame_cameras"] = {"three": own.to_dict()}
    write_json(tmp_path / "poses.json", meta, checksum=True)
    with pytest.raises(InputError, match="frame_cameras"):
        ClipPoses.load(tmp_path)


def test_load_refuses_mismatched_or_missing_files(tmp_path) -> None:
    poses = _two_frame_poses()
    poses.save(tmp_path / "a")
    poses.save(tmp_path / "b")
    (tmp_path / "a" / "poses.npz").replace(tmp_path / "b" / "poses.npz")
    with pytest.raises(InputError, match="content_id"):
        ClipPoses.load(tmp_path / "b")
    with pytest.raises(InputError, match="poses.npz"):
        ClipPoses.load(tmp_path / "a")
    meta = json.loads((tmp_path / "b" / "poses.json").read_text())
    meta["format"] = "other"
    write_json(tmp_path / "b" / "poses.json", meta, checksum=True)  # a valid checksum
    with pytest.raises(InputError, match="format"):
        ClipPoses.load(tmp_path / "b")


def test_unposed_result() -> None:
    poses = ClipPoses.unposed([4, 2, 2, 7], failure="no model")
    assert poses.frame_numbers.tolist() == [2, 4, 7]
    assert not poses.posed.any() and poses.failure == "no model"
    assert poses.summary()["posed_fraction"] == 0.0


def _scene_points(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform([2.0, -2.0, 0.0], [4.0, 2.0, 3.0], size=(n, 3))


@pytest.mark.parametrize("outlier_fraction", [0.0, 0.4])
def test_estimate_pose_recovers_a_fisheye_camera(outlier_fraction: float) -> None:
    rng = np.random.default_rng(1)
    T = look_at([0.2, 0.1, 1.4], [3.0, 0.3, 1.2])
    points = _scene_points(rng, 200)
    cam_pts = (points - T[:3, 3]) @ T[:3, :3]
    pixels = FISHEYE.project(cam_pts)
    inside = np.all((pixels > 0) & (pixels < [320, 240]), axis=1)
    pixels, points = pixels[inside], points[inside]
    bad = rng.random(len(pixels)) < outlier_fraction
    pixels[bad] = rng.uniform([0, 0], [320, 240], size=(int(bad.sum()), 2))
    T_est, mask, used = estimate_pose(pixels, points, FISHEYE, SfMConfig())
    assert used == FISHEYE
    np.testing.assert_allclose(T_est[:3, 3], T[:3, 3], atol=1e-6)
    assert rotation_angle_deg(T_est[:3, :3], T[:3, :3]) < 1e-5
    assert not np.any(
        mask
        & bad
        & (np.linalg.norm(pixels - FISHEYE.project((points - T[:3, 3]) @ T[:3, :3]), axis=1) > 8)
    )
    assert mask[~bad].mean() > 0.99


def test_estimate_pose_estimates_the_focal_length() -> None:
    rng = np.random.default_rng(2)
    truth = Camera("SIMPLE_PINHOLE", 320, 240, np.array([210.0, 160.0, 120.0]))
    guess = Camera("SIMPLE_PINHOLE", 320, 240, np.array([320.0, 160.0, 120.0]))
    T = look_at([0.0, 0.0, 1.5], [3.0, 0.0, 1.5])
    points = _scene_points(rng, 150)
    pixels = truth.project((points - T[:3, 3]) @ T[:3, :3])
    inside = np.all((pixels > 0) & (pixels < [320, 240]), axis=1)
    T_est, _, used = estimate_pose(
        pixels[inside], points[inside], guess, SfMConfig(), estimate_focal=True
    )
    assert used.params[0] == pytest.approx(210.0, rel=1e-4)
    np.testing.assert_allclose(T_est[:3, 3], T[:3, 3], atol=1e-4)


def test_estimate_pose_needs_four_points() -> None:
    assert estimate_pose(np.zeros((3, 2)), np.zeros((3, 3)), FISHEYE, SfMConfig()) is None


def _database(tmp_path):
    path = tmp_path / "database.db"
    with open_database(path) as db:
        cam = db.write_camera(FISHEYE.to_colmap())
        a = db.write_image(pycolmap.Image(name="frames/000010.jpg", camera_id=cam))
        b = db.write_image(pycolmap.Image(name="frames/000011.jpg", camera_id=cam))
        c = db.write_image(pycolmap.Image(name="renderings/r.jpg", camera_id=cam))
        for image_id in (a, b, c):
            db.write_keypoints(image_id, np.arange(40, dtype=np.float32).reshape(20, 2))
        db.write_matches(a, b, np.array([[0, 5], [1, 6], [2, 7], [3, 19]], dtype=np.uint32))
    return path, a, b, c


def test_correspondences_through_raw_and_verified_matches(tmp_path) -> None:
    path, a, b, _ = _database(tmp_path)
    refs = {b: Reference(np.eye(4), np.array([5, 6, 19]), np.array([100, 101, 102]))}
    with open_database(path) as db:
        raw = pair_matches(db, a, b)
        assert raw.tolist() == [[0, 5], [1, 6], [2, 7], [3, 19]]
        assert pair_matches(db, b, a).tolist() == [[5, 0], [6, 1], [7, 2], [19, 3]]
        kp, pid = correspondences_2d3d({b: raw}, refs)
        assert kp.tolist() == [0, 1, 3] and pid.tolist() == [100, 101, 102]
        geometry = pycolmap.TwoViewGeometry()
        geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        geometry.inlier_matches = np.array([[1, 6]], dtype=np.uint32)
        db.write_two_view_geometry(a, b, geometry)
        kp, pid = correspondences_2d3d({b: pair_matches(db, a, b)}, refs)
        assert kp.tolist() == [1] and pid.tolist() == [101]
        assert pair_matches(db, a, 3).shape == (0, 2)
    assert frame_image_ids(path) == {10: a, 11: b}


def test_triangulated_correspondences_recover_points_seen_by_two_references() -> None:
    rng = np.random.default_rng(3)
    points = _scene_points(rng, 30)
    T1 = look_at([0.0, -0.3, 1.5], [3.0, 0.0, 1.5])
    T2 = look_at([0.0, 0.3, 1.5], [3.0, 0.0, 1.5])
    px1 = FISHEYE.project((points - T1[:3, 3]) @ T1[:3, :3])
    px2 = FISHEYE.project((points - T2[:3, 3]) @ T2[:3, :3])
    refs = {
        1: Reference(T1, np.zeros(0, int), np.zeros(0, int)),
        2: Reference(T2, np.zeros(0, int), np.zeros(0, int)),
    }
    keypoints = {1: px1, 2: px2[::-1].copy()}  # reference 2 lists its keypoints in reverse
    n = len(points)
    # the image's keypoint k is point k; keypoint 0 is matched in one reference only, keypoint
    # 1 already has a correspondence, keypoint 2 is matched to a wrong keypoint in reference 2
    m1 = np.stack([np.arange(n), np.arange(n)], axis=1)
    m2 = np.stack([np.arange(1, n), n - 1 - np.arange(1, n)], axis=1)
    m2[1, 1] = n - 1 - 20
    kp, xyz = triangulated_correspondences(
        {1: m1, 2: m2}, refs, keypoints, np.array([1]), FISHEYE, SfMConfig()
    )
    assert kp.tolist() == list(range(3, n))
    np.testing.assert_allclose(xyz, points[3:], atol=1e-6)


def test_database_readable(tmp_path) -> None:
    path, *_ = _database(tmp_path)
    assert database_readable(path)
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"SQLite format 3\x00" + bytes(range(256)) * 8)
    assert not database_readable(garbage)
    assert not database_readable(tmp_path / "missing.db")


def test_a_database_changed_at_rest_is_not_intact(tmp_path) -> None:
    """A flipped bit inside a keypoint blob passes SQLite's check; the seal sees it."""
    with writing_database(tmp_path / "database.db"):
        path, a, *_ = _database(tmp_path)
    assert database_intact(path)
    with open_database(path) as db:
        keypoints = np.asarray(db.read_keypoints(a)).astype(np.float32)
    data = bytearray(path.read_bytes())
    at = bytes(data).find(keypoints[:, :2].tobytes()[8:16])  # the third keypoint's x and y
    assert at > 0
    data[at + 2] ^= 0x10
    path.write_bytes(bytes(data))
    assert database_readable(path) and not database_intact(path)
    seal = tmp_path / "database.db.seal"
    seal.write_text("writing\n")  # killed while written: SQLite's journal keeps it consistent
    assert database_intact(path)
    seal.unlink()  # no seal: not written by this project, or the seal is lost
    assert not database_intact(path)
    seal.write_bytes(b"\xff\xfe")
    assert not database_intact(path)


def test_step_log_resumes_and_restarts(tmp_path) -> None:
    folder = tmp_path / "sfm"
    steps = StepLog(folder, "k1")
    (folder / "database.db").write_text("x")
    steps.mark("features", 2.5)
    steps.mark("matching", 1.0, key="m1")
    steps.mark("extension", 3.0, key="e1", unposed_before=7)
    again = StepLog(folder, "k1")
    assert again.done("features") and again.seconds("features") == 2.5
    assert again.info("extension") == {"unposed_before": 7} and again.info("features") == {}
    assert again.info("mapping") == {}  # not done
    assert again.done("matching", "m1") and not again.done("matching", "m2")
    assert not again.done("mapping") and again.seconds("mapping") == 0.0
    again.forget("matching")
    assert not StepLog(folder, "k1").done("matching", "m1")
    assert (folder / "database.db").exists()
    changed = StepLog(folder, "k2")
    assert not changed.done("features") and not (folder / "database.db").exists()


def test_frame_items_and_links(tmp_path) -> None:
    (tmp_path / "a.PNG").write_bytes(b"x")
    items = frame_items([(7, tmp_path / "a.PNG")])
    assert items == [("frames/000007.png", tmp_path / "a.PNG")]
    with pytest.raises(InputError, match="frame_number"):
        frame_items([(7, tmp_path / "a.PNG"), (7, tmp_path / "a.PNG")])
    names = link_images(items, tmp_path / "images")
    assert names == ["frames/000007.png"]
    assert (tmp_path / "images" / "frames" / "000007.png").read_bytes() == b"x"
    with pytest.raises(InputError, match="missing.jpg"):
        link_images([("frames/000001.jpg", tmp_path / "missing.jpg")], tmp_path / "images")


def test_config_validation_and_initial_camera() -> None:
    with pytest.raises(InputError, match="mapper"):
        SfMConfig(mapper="other")
    with pytest.raises(InputError, match="reg_min_renderings"):
        SfMConfig(reg_min_renderings=2)
    cam = initial_camera(SfMConfig(initial_focal_factor=0.5), 640, 480)
    assert cam.model == "RADIAL_FISHEYE"
    np.testing.assert_allclose(cam.params, [320.0, 320.0, 240.0, 0.0, 0.0])


@pytest.mark.parametrize("per_image", [False, True])
def test_features_with_one_camera_or_a_camera_each(tmp_path, per_image: bool) -> None:
    """Every image gets the initial guess: one camera shared, or a camera each; an unknown
    focal length is no prior either way."""
    rng = np.random.default_rng(0)
    images = tmp_path / "images"
    images.mkdir()
    names = []
    for k in range(3):
        texture = cv2.GaussianBlur(rng.uniform(0, 255, (72, 96)).astype(np.uint8), (3, 3), 0)
        names.append(f"{k:06d}.png")
        cv2.imwrite(str(images / names[-1]), texture)
    conf = SfMConfig(camera_model="SIMPLE_RADIAL", camera_per_image=per_image, first_octave=0)
    guess = initial_camera(conf, 96, 72)
    db_path = tmp_path / "database.db"
    extract_features(db_path, images, names, guess, conf, prior_focal=False)
    with open_database(db_path) as db:
        cameras = db.read_all_cameras()
        used = {image.camera_id for image in db.read_all_images()}
    assert len(cameras) == len(used) == (3 if per_image else 1)
    for cam in cameras:
        assert Camera.from_colmap(cam) == guess and not cam.has_prior_focal_length


def test_focal_groups_split_where_focal_lengths_jump() -> None:
    """1000, 1020 and 1029 agree within 3 % of the smallest, 1860 and 1870 are a second
    camera; a slow drift does not chain into one group; 1.0 % apart is one camera at 3 %, two
    at 0.5 %."""
    focals = np.array([1860.0, 1000.0, 1020.0, 1870.0, 1029.0])
    assert [g.tolist() for g in focal_groups(focals, 0.03)] == [[1, 2, 4], [0, 3]]
    drift = np.array([1000.0, 1020.0, 1040.0, 1060.0])
    assert [g.tolist() for g in focal_groups(drift, 0.03)] == [[0, 1], [2, 3]]
    assert [g.tolist() for g in focal_groups(np.array([100.0, 101.0]), 0.005)] == [[0], [1]]
    assert [g.tolist() for g in focal_groups(np.array([100.0, 101.0]), 0.03)] == [[0, 1]]
    assert focal_groups(np.zeros(0), 0.03) == []


def test_pool_intrinsics_gives_each_camera_its_median_and_adjusts_the_model() -> None:
    """Eight views with a camera each (pycolmap's synthetic model): six refined around one
    focal length (1 % noise), two at another; pooled, each group has its median, and the
    adjustment with them held lowers the reprojection error they start from to under half."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 8, 1, 1
    options.num_points3D = 300
    rec = pycolmap.synthesize_dataset(options)
    images = sorted(rec.images.values(), key=lambda image: image.image_id)
    rng = np.random.default_rng(0)
    true_f = rec.cameras[images[0].camera_id].params[0]
    for k, image in enumerate(images):
        params = rec.cameras[image.camera_id].params.copy()
        params[0] = (1.5 if k >= 6 else 1.0) * true_f * (1 + rng.uniform(-0.01, 0.01))
        rec.cameras[image.camera_id].params = params
    focals = np.array([rec.cameras[image.camera_id].params[0] for image in images])
    for k in range(6):  # what the adjustment starts from: the six at their group's median
        rec.cameras[images[k].camera_id].params[0] = np.median(focals[:6])
    rec.update_point_3d_errors()
    before = rec.compute_mean_reprojection_error()
    for k in range(6):
        rec.cameras[images[k].camera_id].params[0] = focals[k]
    assert pool_intrinsics(rec, 0.03) == [6, 2]
    pooled = np.array([rec.cameras[image.camera_id].params[0] for image in images])
    np.testing.assert_allclose(pooled[:6], np.median(focals[:6]))
    np.testing.assert_allclose(pooled[6:], np.median(focals[6:]))
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 0.5 * before
    # a model whose images share one camera is left alone
    single = pycolmap.SyntheticDatasetOptions()
    single.num_rigs, single.num_cameras_per_rig, single.num_frames_per_rig = 1, 1, 6
    shared = pycolmap.synthesize_dataset(single)
    assert pool_intrinsics(shared, 0.03) == [6]


def test_sequential_pairs_are_colmaps() -> None:
    names = [f"{i}" for i in range(40)]
    plain = sequential_pairs(names, 3, quadratic=False)
    assert plain[:4] == [("0", "1"), ("0", "2"), ("0", "3"), ("1", "2")]
    assert len(plain) == 3 * 40 - 6  # the last three have fewer successors
    quadratic = sequential_pairs(names, 6, quadratic=True)
    assert [b for a, b in quadratic if a == "0"] == ["1", "2", "3", "4", "5", "6", "8", "16", "32"]
    assert [b for a, b in quadratic if a == "30"] == ["31", "32", "33", "34", "35", "36", "38"]


def test_map_frames_are_the_sharpest_of_each_run_and_the_others_meet_their_nearest() -> None:
    names = [f"frames/{i:06d}.jpg" for i in range(10)]
    keypoints = [5, 9, 9, 1, 0, 2, 7, 7, 3, 4]
    assert choose_map_frames(names, keypoints, 1) == names
    chosen = choose_map_frames(names, keypoints, 3)  # runs 0-2, 3-5, 6-8, 9
    assert chosen == [names[1], names[5], names[6], names[9]]
    pairs = map_frame_pairs(
        names, chosen, SfMConfig(overlap=2, quadratic_overlap=False, map_neighbors=2)
    )
    among = [(chosen[0], chosen[1]), (chosen[0], chosen[2]), (chosen[1], chosen[2]),
             (chosen[1], chosen[3]), (chosen[2], chosen[3])]  # fmt: skip
    assert pairs[:5] == among
    others = {a: sorted(b for x, b in pairs[5:] if x == a) for a, _ in pairs[5:]}
    assert set(others) == set(names) - set(chosen)
    assert others[names[0]] == [names[1], names[5]]  # frames 1 and 5 are nearest to 0
    assert others[names[7]] == [names[5], names[6]]  # 6 at 1, then 5 and 9 at 2: the first
    assert others[names[8]] == [names[6], names[9]]


def test_settings_left_to_the_clip_length_are_decided_by_it() -> None:
    conf = SfMConfig(map_frames=600)
    short = conf.for_clip(600)
    assert (short.map_every, short.first_octave, short.mapper) == (1, -1, "incremental")
    long = conf.for_clip(2400)
    assert (long.map_every, long.first_octave, long.mapper) == (4, 0, "global")
    assert conf.for_clip(601).map_every == 2  # ceil(601 / 600)
    assert long.for_clip(300) == long  # decided once: a subset keeps the clip's settings
    paper = SfMConfig(map_every=1, first_octave=-1, mapper="incremental").for_clip(2400)
    assert (paper.map_every, paper.first_octave, paper.mapper) == (1, -1, "incremental")
    assert conf.fingerprint("frames") != long.fingerprint("frames")


def test_config_refuses_map_frames_with_loop_detection() -> None:
    with pytest.raises(InputError, match="map_every"):
        SfMConfig(map_every=3, vocab_tree_path="tree.bin")
    with pytest.raises(InputError, match="map_neighbors"):
        SfMConfig(map_neighbors=0)


def test_config_fingerprint_counts_what_each_step_depends_on() -> None:
    conf = SfMConfig()
    assert conf.fingerprint() == SfMConfig(num_threads=7).fingerprint()
    assert conf.fingerprint() != SfMConfig(loc_rounds=3).fingerprint()
    assert conf.fingerprint("frames") != conf.fingerprint("other frames")
    features = SfMConfig(peak_threshold=0.01)
    assert conf.fingerprint(step="features") != features.fingerprint(step="features")
    assert conf.fingerprint(step="mapping") == features.fingerprint(step="mapping")
    mapping = SfMConfig(overlap=5)
    assert conf.fingerprint(step="features") == mapping.fingerprint(step="features")
    assert conf.fingerprint(step="mapping") != mapping.fingerprint(step="mapping")
    # a camera each: its settings count only when it is on (caches made before stay valid)
    assert conf.fingerprint() == SfMConfig(camera_group_tolerance=0.1).fingerprint()
    per_image = SfMConfig(camera_per_image=True)
    assert per_image.fingerprint(step="features") != conf.fingerprint(step="features")
    tighter = SfMConfig(camera_per_image=True, camera_group_tolerance=0.01)
    assert per_image.fingerprint(step="mapping") != tighter.fingerprint(step="mapping")
    with pytest.raises(InputError, match="camera_group_tolerance"):
        SfMConfig(camera_group_tolerance=-0.1)
    # localisation is redone on every call: it invalidates no step of the folder
    localization = SfMConfig(loc_neighbors=3)
    for step in ("features", "mapping"):
        assert conf.fingerprint(step=step) == localization.fingerprint(step=step)
