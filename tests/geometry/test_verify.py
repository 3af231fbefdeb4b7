"""The checks of a pose (egoloc.geometry.sfm.verify), the trusted poses the stages get, the
images of a folder and its known centres (egoloc.geometry.sfm.folder), and retrieval pairs
(egoloc.geometry.sfm.matching.similar_pairs)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import invert_pose, look_at, transform_points
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.folder import folder_frames, known_centres, natural_key
from egoloc.geometry.sfm.matching import retrieval_pairs, similar_pairs
from egoloc.geometry.sfm.record import ClipPoses, PosedFrame, assemble_poses
from egoloc.geometry.sfm.verify import flag_far_from_known, verify_poses

CAMERA = Camera.pinhole(300.0, 300.0, 160.0, 120.0, 320, 240)


def _scene(seed: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    """Points on a wall 4 m ahead and eight cameras looking at it."""
    rng = np.random.default_rng(seed)
    points = np.c_[rng.uniform(-2, 2, 600), np.full(600, 4.0), rng.uniform(0, 3, 600)]
    points[:, 1] += rng.uniform(-0.3, 0.3, 600)
    poses = [look_at([x, 0.0, 1.5], [x * 0.5, 4.0, 1.5]) for x in np.linspace(-1, 1, 8)]
    return points, poses


def _frame(
    T: np.ndarray,
    points: np.ndarray,
    rng: np.random.Generator,
    noise: float = 0.3,
    keep: np.ndarray | None = None,
    seen_from: np.ndarray | None = None,
) -> PosedFrame:
    """A mapper frame at ``T`` observing the points it sees (those in ``keep``), its pixels
    projected from ``seen_from`` (default ``T``) with Gaussian noise of ``noise`` pixels."""
    pixels = CAMERA.project(
        transform_points(invert_pose(seen_from if seen_from is not None else T), points)
    )
    ids = np.flatnonzero(CAMERA.in_image(pixels) & np.isfinite(pixels).all(axis=1))
    if keep is not None:
        ids = ids[keep[ids]]
    px = pixels[ids] + rng.normal(0, noise, (len(ids), 2))
    return PosedFrame(T, "mapper", 0, np.arange(len(ids)), px, ids)


def _poses() -> ClipPoses:
    """Frames 0-7 on the wall; frame 2 posed 0.3 m off where it saw the points from (pixels
    of the true place, pose elsewhere), frame 4 seeing 12 points, frame 6 seeing only the
    top-left corner of its image."""
    points, poses = _scene()
    rng = np.random.default_rng(1)
    frames = {}
    for k, T in enumerate(poses):
        if k == 2:
            moved = T.copy()
            moved[:3, 3] += np.array([0.0, 0.3, 0.0])
            frames[k] = _frame(moved, points, rng, seen_from=T)
        elif k == 4:
            f = _frame(T, points, rng)
            frames[k] = PosedFrame(
                T, "mapper", 0, f.keypoints[:12], f.pixels[:12], f.point_ids[:12]
            )
        elif k == 6:
            px = CAMERA.project(transform_points(invert_pose(T), points))
            corner = np.isfinite(px).all(axis=1) & (px[:, 0] < 70) & (px[:, 1] < 55)
            frames[k] = _frame(T, points, rng, keep=corner)
        else:
            frames[k] = _frame(T, points, rng)
    return assemble_poses(np.arange(8), frames, points, np.zeros(len(points), int), CAMERA)


def test_verify_flags_a_misplaced_pose_few_points_and_a_corner() -> None:
    poses = _poses()
    assert poses.num_inliers[6] >= 30  # refused for where its points lie, not their number
    out = verify_poses(poses, SfMConfig())
    assert sorted(out.unverified) == [2, 4, 6]
    assert out.unverified[2].startswith("reprojection error")
    assert out.unverified[4].startswith("supported by 12 points")
    assert "image cells" in out.unverified[6]
    assert out.verified.tolist() == [True, True, False, True, False, True, False, True]
    fits = out.report["verification"]
    assert fits["0"]["mean_error_px"] == pytest.approx(0.3 * np.sqrt(np.pi / 2), rel=0.2)
    assert fits["2"]["mean_error_px"] > 3 * fits["0"]["mean_error_px"]


def test_a_frame_is_checked_through_its_own_intrinsics() -> None:
    """Frame 3 seen through a narrower camera of its own: its pixels fit its own intrinsics,
    and would be refused as misplaced through the clip's camera."""
    points, poses = _scene()
    rng = np.random.default_rng(2)
    narrow = Camera.pinhole(420.0, 420.0, 160.0, 120.0, 320, 240)
    frames = {k: _frame(T, points, rng) for k, T in enumerate(poses)}
    px = narrow.project(transform_points(invert_pose(poses[3]), points))
    ids = np.flatnonzero(narrow.in_image(px) & np.isfinite(px).all(axis=1))
    noisy = px[ids] + rng.normal(0, 0.3, (len(ids), 2))
    for own in (narrow, None):
        frames[3] = PosedFrame(poses[3], "mapper", 0, np.arange(len(ids)), noisy, ids,
                               camera=own)  # fmt: skip
        clip = assemble_poses(np.arange(8), frames, points, np.zeros(len(points), int), CAMERA)
        flagged = verify_poses(clip, SfMConfig()).unverified
        assert (3 in flagged) == (own is None), flagged
        assert set(flagged) <= {3}


def test_verify_off_and_the_floor() -> None:
    poses = _poses()
    assert verify_poses(poses, SfMConfig(verify=False)).unverified == {}
    # the misplaced frame's error is a few pixels: a floor above it lets it through
    lenient = verify_poses(
        poses, SfMConfig(verify_error_floor=50.0, verify_min_points=5, verify_min_cells=1)
    )
    assert lenient.unverified == {}


def test_trusted_drops_unverified_poses_and_keeps_why(tmp_path: Path) -> None:
    out = verify_poses(_poses(), SfMConfig())
    trusted = out.trusted()
    assert trusted.posed.tolist() == out.verified.tolist()
    assert trusted.unverified == out.unverified
    assert trusted.pose(2) is None and trusted.pose(0) is not None
    assert len(trusted.observations(4)[1]) == 0
    out.save(tmp_path)
    back = ClipPoses.load(tmp_path)
    assert back.unverified == out.unverified
    assert back.posed.all() and back.verified.tolist() == out.verified.tolist()
    assert back.summary()["unverified"] == 3


def test_flag_far_from_known() -> None:
    poses = _poses()
    known = {k: poses.T_world_cam[k, :3, 3] + (0.2 if k == 5 else 0.01) for k in (0, 1, 5)}
    out, errors = flag_far_from_known(poses, known, 0.05)
    assert sorted(errors) == [0, 1, 5]
    assert errors[5] == pytest.approx(0.2 * np.sqrt(3))
    assert list(out.unverified) == [5] and "0.346 m from the given one" in out.unverified[5]


def _write(path: Path, width: int = 64, height: int = 48) -> Path:
    cv2.imwrite(str(path), np.full((height, width, 3), 128, np.uint8))
    return path


def test_folder_frames_in_natural_order(tmp_path: Path) -> None:
    for name in ("geo_10.jpg", "geo_2.jpg", "geo_1.png", "notes.txt"):
        (
            _write(tmp_path / name)
            if name.endswith(("jpg", "png"))
            else (tmp_path / name).write_text("x")
        )
    frames = folder_frames(tmp_path)
    assert [(fn, p.name) for fn, p in frames] == [
        (0, "geo_1.png"),
        (1, "geo_2.jpg"),
        (2, "geo_10.jpg"),
    ]
    assert sorted(["a10", "a9", "b1"], key=natural_key) == ["a9", "a10", "b1"]


def test_folder_frames_bad_input(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="at least two images.*got 'none'"):
        folder_frames(tmp_path)
    _write(tmp_path / "a.jpg")
    with pytest.raises(InputError, match=r"got 'one \(a.jpg\)'"):
        folder_frames(tmp_path)
    (tmp_path / "b.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match=r"b.jpg: expected a readable image"):
        folder_frames(tmp_path)
    _write(tmp_path / "b.jpg", 32, 48)
    with pytest.raises(InputError, match=r"b.jpg: expected 64x48 pixels like a.jpg.*got '32x48'"):
        folder_frames(tmp_path)
    with pytest.raises(InputError, match="expected a folder of images"):
        folder_frames(tmp_path / "missing")


def test_known_centres(tmp_path: Path) -> None:
    frames = [(k, _write(tmp_path / f"geo_{k}.jpg")) for k in range(4)]
    lines = [(f"geo_{k}.jpg", np.array([k, 0.0, 1.0])) for k in (3, 0, 1)]
    known = known_centres(lines, frames, "geo.txt")
    assert sorted(known) == [0, 1, 3] and known[3].tolist() == [3.0, 0.0, 1.0]
    with pytest.raises(InputError, match="geo.txt: geo_9.jpg: expected the name of an image in"):
        known_centres([*lines, ("geo_9.jpg", np.zeros(3))], frames, "geo.txt")
    with pytest.raises(InputError, match="geo.txt: expected at least 3 .* got 2"):
        known_centres(lines[:2], frames, "geo.txt")


def test_similar_pairs_finds_the_images_of_the_same_place() -> None:
    rng = np.random.default_rng(0)
    places = [rng.normal(0, 1, (20, 16)) * 10 for _ in range(3)]  # each place's own features
    place_of = [k % 3 for k in range(12)]
    descriptors = [
        places[p][rng.integers(0, 20, 150)] + rng.normal(0, 0.5, (150, 16)) for p in place_of
    ]
    pairs = similar_pairs(descriptors, neighbors=3, words=60)
    assert all(a < b for a, b in pairs) and len(set(pairs)) == len(pairs)
    assert all(place_of[a] == place_of[b] for a, b in pairs)
    assert {i for pair in pairs for i in pair} == set(range(12))


def test_retrieval_pairs_read_the_database(tmp_path: Path) -> None:
    """The descriptors of the database's images feed the same pairs as given directly."""
    import pycolmap

    rng = np.random.default_rng(3)
    places = [rng.integers(0, 256, (30, 128)) for _ in range(2)]
    descriptors = [
        np.clip(
            places[k % 2][rng.integers(0, 30, 80)] + rng.integers(-3, 4, (80, 128)), 0, 255
        ).astype(np.uint8)
        for k in range(6)
    ]
    db_path = tmp_path / "database.db"
    names = [f"frames/{k:06d}.jpg" for k in range(6)]
    db = pycolmap.Database.open(db_path)
    camera_id = db.write_camera(
        pycolmap.Camera(model="SIMPLE_PINHOLE", width=64, height=48, params=[50.0, 32.0, 24.0])
    )
    for name, d in zip(names, descriptors, strict=True):
        image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
        db.write_descriptors(
            image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, d)
        )
    db.close()
    conf = SfMConfig(retrieval_neighbors=2, retrieval_words=16)
    pairs = retrieval_pairs(db_path, names, conf)
    expected = similar_pairs(descriptors, 2, 16, conf.seed)
    assert pairs == [(names[a], names[b]) for a, b in expected]
    assert all(int(a[-5]) % 2 == int(b[-5]) % 2 for a, b in pairs)  # same place


def test_pose_clip_hands_on_only_trusted_poses(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The pose stage saves the unverified poses with why, and gives the stages the clip
    without them, computed or cached."""
    from egoloc.geometry import clip_poses

    calls = []

    def reconstruct(frames: object, work_dir: Path, conf: SfMConfig, camera: Camera) -> ClipPoses:
        calls.append(work_dir)
        return _poses()

    monkeypatch.setattr(clip_poses, "reconstruct", reconstruct)
    frames = [(k, tmp_path / f"{k}.jpg") for k in range(8)]
    for _ in range(2):
        out = clip_poses.pose_clip(frames, None, tmp_path / "sfm", SfMConfig(), CAMERA)
        assert sorted(out.unverified) == [2, 4, 6]
        assert out.posed.tolist() == [True, True, False, True, False, True, False, True]
    assert len(calls) == 1  # the second call read the cache
    saved = ClipPoses.load(tmp_path / "sfm")
    assert saved.posed.all() and sorted(saved.unverified) == [2, 4, 6]
