"""The pose stage end to end on a small synthetic clip: poses against the truth after a
registration that uses only the reference renderings, localisation of frames the mapper
cannot register, per-clip failures, caching and resuming after an interrupted run."""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil

import cv2
import numpy as np
import pytest

from egoloc.data.ego4d.intrinsics import load_intrinsics
from egoloc.data.ego4d.renderings import load_renderings
from egoloc.data.synthetic.export import generate_world
from egoloc.data.synthetic.settings import WorldSettings
from egoloc.data.synthetic.truth import load_clip_truth, load_world
from egoloc.geometry import clip_poses
from egoloc.geometry.clip_poses import pose_clip
from egoloc.geometry.pose import rotation_angle_deg
from egoloc.geometry.registration import ReferenceRenderings
from egoloc.geometry.sfm import reconstruction
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.database import database_intact, database_readable
from egoloc.geometry.sfm.reconstruction import reconstruct
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.geometry.sim3 import Sim3
from egoloc.pipeline import clip_frames
from egoloc.utils.io import write_json

pytestmark = pytest.mark.slow

CONF = SfMConfig(max_num_features=2048)
# SIFT from the full-size image, not the doubled one: a third of the time, for the tests of
# caching and failures, where the quality of the poses is not what is judged
FAST = dataclasses.replace(CONF, first_octave=0)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """A 40-frame easy fisheye clip of 320x240 with 12 reference renderings."""
    settings = WorldSettings(
        scenes=1,
        clips_per_scene=1,
        frames=40,
        queries_per_clip=0,
        difficulty="easy",
        width=320,
        height=240,
        renderings_per_scan=12,
    )
    manifest = generate_world(tmp_path_factory.mktemp("sfm") / "world", 0, settings)
    (clip_uid,) = load_world(manifest)["clips"]
    truth = load_clip_truth(manifest, clip_uid)
    frames = clip_frames(manifest.frames, clip_uid)
    camera = load_intrinsics(manifest.intrinsics)[truth.scan_uid][(320, 240)].camera
    r = manifest.renderings[truth.scan_uid]
    renderings = ReferenceRenderings(r.images_dir, tuple(load_renderings(r.list_path)), camera)
    return frames, renderings, camera, truth


def _align(T_est: np.ndarray, T_true: np.ndarray) -> Sim3:
    """The Sim3 taking estimated poses onto true ones: the mean of their rotation offsets, then
    scale and translation of the centres by least squares (a centre-only fit is ill-posed on a
    near-straight path)."""
    U, _, Vt = np.linalg.svd(
        np.sum(T_true[:, :3, :3] @ np.swapaxes(T_est[:, :3, :3], 1, 2), axis=0)
    )
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    src, dst = T_est[:, :3, 3] @ R.T, T_true[:, :3, 3]
    cs, cd = src - src.mean(axis=0), dst - dst.mean(axis=0)
    scale = float(np.sum(cs * cd) / np.sum(cs * cs))
    return Sim3(scale, R, dst.mean(axis=0) - scale * src.mean(axis=0))


def _errors(poses: ClipPoses, truth, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T, G = poses.T_world_cam[rows], truth.T_world_cam[poses.frame_numbers[rows]]
    centre = np.linalg.norm(T[:, :3, 3] - G[:, :3, 3], axis=1) / truth.room_size.max()
    return centre, rotation_angle_deg(T[:, :3, :3], G[:, :3, :3])


def test_poses_match_the_truth_after_registration(clip, tmp_path, monkeypatch) -> None:
    frames, renderings, camera, truth = clip
    poses = pose_clip(frames, renderings, tmp_path, CONF, camera)
    assert poses.failure is None and poses.registered and poses.units == "metres"
    assert poses.posed.mean() >= 0.95
    centre, rotation = _errors(poses, truth, np.flatnonzero(poses.posed))
    assert np.median(centre) < 0.01 and np.percentile(centre, 90) < 0.02
    assert np.median(rotation) < 1.0
    assert poses.sim3_residual < 0.05
    # the sparse points are in the scan frame: seen in front of the camera, at the true depth
    fn = int(poses.frame_numbers[np.flatnonzero(poses.source == "mapper")[0]])
    pixels, ids = poses.observations(fn)
    assert len(ids) > 20
    T = poses.pose(fn)
    depth = ((poses.points3d[ids] - T[:3, 3]) @ T[:3, :3])[:, 2]
    true_depth = truth.depth(fn)[pixels[:, 1].astype(int), pixels[:, 0].astype(int)]
    assert np.median(np.abs(depth - true_depth) / true_depth) < 0.03
    for step in ("features", "matching", "mapping", "localization", "registration", "total"):
        assert poses.timings[step] >= 0.0
    # the features and matches stay valid for a run with other settings: the registration's
    # reads left the database as its seal says
    assert database_intact(tmp_path / "sfm" / "database.db")
    # a second call reads the cache
    monkeypatch.setattr(clip_poses, "reconstruct", None)
    again = pose_clip(frames, renderings, tmp_path, CONF, camera)
    np.testing.assert_array_equal(again.T_world_cam, poses.T_world_cam)


def _degrade(path, out) -> None:
    """A blurred, dark and noisy copy of a frame."""
    image = cv2.imread(str(path)).astype(np.float32)
    image = cv2.GaussianBlur(image, (0, 0), 1.2) * 0.5
    image += np.random.default_rng(0).normal(0.0, 4.0, image.shape)
    cv2.imwrite(str(out), np.clip(image, 0, 255).astype(np.uint8))


def test_frames_kept_from_the_mapper_are_localised(clip, tmp_path) -> None:
    """The mapper sees one frame of each pair, the one with more keypoints; the rest, two of
    them degraded, are localised against its map and agree with the truth as well as the
    mapper's poses do. A blank frame cannot be posed, and the report says why."""
    frames, _, camera, truth = clip
    degraded, blank = {15, 27}, 33
    copies = []
    for fn, path in frames:
        out = tmp_path / "frames" / f"{fn:06d}.jpg"
        out.parent.mkdir(exist_ok=True)
        if fn in degraded:
            _degrade(path, out)
        elif fn == blank:
            cv2.imwrite(str(out), np.full((240, 320, 3), 128, dtype=np.uint8))
        else:
            shutil.copyfile(path, out)
        copies.append((fn, out))
    conf = SfMConfig(max_num_features=2048, map_every=2)
    poses = reconstruct(copies, tmp_path / "sfm", conf, camera)
    in_map = poses.source == "mapper"
    assert np.all(in_map.reshape(-1, 2).sum(axis=1) == 1)  # one map frame in each pair
    assert not in_map[[15, 27, blank]].any()  # the blurred and the blank frames lose
    odd = ~in_map & (poses.frame_numbers != blank)
    assert np.all(poses.source[odd] == "localized")
    assert np.all(poses.num_inliers[odd] >= conf.loc_min_inliers)
    assert np.all(poses.inlier_ratio[odd] >= conf.loc_min_inlier_ratio)
    assert poses.report["localization"]["unposed"] == {
        str(blank): "no SIFT keypoints (a blank or fully blurred image)"
    }
    # compare with the truth after one Sim3 fitted on the mapper's frames only
    G = truth.T_world_cam[poses.frame_numbers]
    mapper = in_map
    sim3 = _align(poses.T_world_cam[mapper], G[mapper])
    aligned = sim3.apply_pose(poses.T_world_cam)
    centre = np.linalg.norm(aligned[:, :3, 3] - G[:, :3, 3], axis=1) / truth.room_size.max()
    rotation = rotation_angle_deg(aligned[:, :3, :3], G[:, :3, :3])
    assert np.median(centre[odd]) < 2 * np.median(centre[mapper]) + 0.002
    assert centre[odd].max() < 0.02 and rotation[odd].max() < 2.0
    for fn in degraded:
        assert centre[poses.index(fn)] < 0.02
    pixels, ids = poses.observations(15)
    assert len(ids) == poses.num_inliers[poses.index(15)] and pixels.shape == (len(ids), 2)
    # the observations of localised frames are real: their points project where they are seen
    T = poses.pose(15)
    residual = np.linalg.norm(
        camera.project((poses.points3d[ids] - T[:3, 3]) @ T[:3, :3]) - pixels, axis=1
    )
    assert np.median(residual) < 1.5 and np.percentile(residual, 95) < conf.loc_max_error


def test_renderings_that_do_not_register_fail_the_registration_only(clip, tmp_path) -> None:
    frames, renderings, camera, _ = clip
    noise_dir = tmp_path / "noise"
    noise_dir.mkdir()
    rng = np.random.default_rng(1)
    for name, _ in renderings.centres:
        cv2.imwrite(str(noise_dir / name), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    foreign = ReferenceRenderings(noise_dir, renderings.centres, camera)
    poses = pose_clip(frames, foreign, tmp_path / "work", FAST, camera)
    assert not poses.registered and poses.units == "reconstruction"
    assert poses.failure.startswith("registration failed")
    assert poses.posed.mean() >= 0.95  # the reconstruction itself is kept
    assert poses.report["registration"]["renderings"] == len(renderings.centres)


def test_a_clip_that_does_not_reconstruct_is_a_clean_failure(clip, tmp_path) -> None:
    frames, renderings, camera, _ = clip
    blank = []
    for fn, _ in frames[:15]:
        out = tmp_path / "blank" / f"{fn:06d}.jpg"
        out.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(out), np.full((240, 320, 3), 128, dtype=np.uint8))
        blank.append((fn, out))
    poses = pose_clip(blank, renderings, tmp_path / "work", CONF, camera)
    assert "reconstructed no model" in poses.failure
    assert not poses.posed.any() and len(poses.frame_numbers) == 15
    assert ClipPoses.load(tmp_path / "work").failure == poses.failure
    missing = [*frames[:10], (99, tmp_path / "missing.jpg")]
    poses = pose_clip(missing, renderings, tmp_path / "work2", CONF, camera)
    assert "missing.jpg" in poses.failure and not poses.posed.any()


def test_a_corrupt_database_is_rebuilt_on_rerun(clip, tmp_path, caplog) -> None:
    frames, _, camera, _ = clip
    first = reconstruct(frames[:25], tmp_path, FAST, camera)
    assert first.posed.mean() >= 0.9
    # a rerun finds garbage where the database was (its state still says all steps were done)
    (tmp_path / "database.db").write_bytes(b"SQLite format 3\x00" + b"\xff" * 4096)
    again = reconstruct(frames[:25], tmp_path, FAST, camera)
    assert database_readable(tmp_path / "database.db") and again.posed.mean() >= 0.9
    # a flipped bit that SQLite's check does not see: the seal does, and the rerun rebuilds it
    data = bytearray((tmp_path / "database.db").read_bytes())
    data[len(data) // 2] ^= 0x01
    (tmp_path / "database.db").write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="egoloc.sfm"):
        rebuilt = reconstruct(frames[:25], tmp_path, FAST, camera)
    assert "damaged database, rebuilding it" in caplog.text
    np.testing.assert_array_equal(rebuilt.posed, again.posed)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="egoloc.sfm"):  # intact: nothing rebuilt
        reconstruct(frames[:25], tmp_path, FAST, camera)
    assert "rebuilding" not in caplog.text
    # an interruption during matching: the matches are dropped, matching and mapping redone
    state = json.loads((tmp_path / "state.json").read_text())
    del state["done"]["matching"]
    write_json(tmp_path / "state.json", state, checksum=True)
    third = reconstruct(frames[:25], tmp_path, FAST, camera)
    assert third.posed.mean() >= 0.9
    assert "matching" in json.loads((tmp_path / "state.json").read_text())["done"]
    # a rerun with every step done reads the models back
    fourth = reconstruct(frames[:25], tmp_path, FAST, camera)
    np.testing.assert_array_equal(fourth.source, third.source)
    assert fourth.timings["mapping"] == third.timings["mapping"]
    # a model file cut short: the model is redone, with its matching
    images_bin = tmp_path / "models" / "0" / "images.bin"
    images_bin.write_bytes(images_bin.read_bytes()[:1000])
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="egoloc.sfm"):
        fifth = reconstruct(frames[:25], tmp_path, FAST, camera)
    assert "models/0: expected a COLMAP model as the mapper wrote it" in caplog.text
    assert "redoing the mapping" in caplog.text and fifth.posed.mean() >= 0.9
    assert fifth.timings["mapping"] != fourth.timings["mapping"]  # mapped again


def test_frames_localisation_refuses_are_posed_by_the_mapper_extended(
    clip, tmp_path, monkeypatch
) -> None:
    """Localisation refuses every frame the mapper left out (a bar it cannot reach): the
    mapper, continued from its model over them, poses them as well as its own; the grown
    model is cached (a rerun takes it at once, localising once), and with the extension off
    they stay unposed."""
    frames, _, camera, truth = clip
    conf = dataclasses.replace(FAST, map_every=2, loc_min_inliers=100_000)
    poses = reconstruct(frames, tmp_path, conf, camera)
    ext = poses.report["extension"]
    assert ext["unposed_before"] == 20 and ext["unposed_after"] == 0
    assert poses.posed.all() and set(poses.source) == {"mapper"}
    G = truth.T_world_cam[poses.frame_numbers]
    sim3 = _align(poses.T_world_cam, G)
    centre = np.linalg.norm(sim3.apply_pose(poses.T_world_cam)[:, :3, 3] - G[:, :3, 3], axis=1)
    assert np.median(centre) / truth.room_size.max() < 0.005
    calls = []
    localize = reconstruction.localize_unregistered

    def counted(*args, **kwargs):
        calls.append(int(args[0].posed.sum()))
        return localize(*args, **kwargs)

    monkeypatch.setattr(reconstruction, "localize_unregistered", counted)
    again = reconstruct(frames, tmp_path, conf, camera)  # the grown model read back
    assert again.timings["extension"] == poses.timings["extension"]
    assert again.report["extension"] == ext
    assert calls == [poses.posed.size]  # once, after the merge with the grown model
    np.testing.assert_allclose(again.T_world_cam, poses.T_world_cam)
    monkeypatch.undo()
    (tmp_path / "extended" / "0" / "points3D.bin").unlink()  # a damaged grown model: grown again
    redone = reconstruct(frames, tmp_path, conf, camera)
    assert redone.report["extension"]["unposed_after"] == 0 and redone.posed.all()
    assert redone.timings["extension"] != poses.timings["extension"]
    off = reconstruct(frames, tmp_path, dataclasses.replace(conf, extend=False), camera)
    assert "extension" not in off.report and off.posed.sum() == 20
