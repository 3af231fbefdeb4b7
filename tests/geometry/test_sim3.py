"""Sim3: application to points and poses, composition, files, COLMAP conversion, and its
estimation (least squares and RANSAC)."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from egoloc.errors import InputError
from egoloc.geometry.pose import (
    camera_center,
    make_pose,
    rotation_about_axis,
    rotation_angle_deg,
    transform_points,
)
from egoloc.geometry.sim3 import (
    Sim3,
    estimate_sim3,
    estimate_sim3_from_poses,
    estimate_sim3_ransac,
)


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) random rotations."""
    return rotation_about_axis(rng.normal(size=(n, 3)), rng.uniform(-180, 180, n))


def random_sim3(rng: np.random.Generator) -> Sim3:
    return Sim3(rng.uniform(0.2, 5.0), random_rotations(1, rng)[0], rng.normal(size=3) * 3)


def test_sim3_apply_inverse_compose() -> None:
    rng = np.random.default_rng(4)
    a, b = random_sim3(rng), random_sim3(rng)
    x = rng.normal(size=(3, 5, 3))
    np.testing.assert_allclose(a.inverse().apply(a.apply(x)), x, atol=1e-12)
    np.testing.assert_allclose(a.compose(b).apply(x), a.apply(b.apply(x)), atol=1e-12)
    np.testing.assert_allclose(a.matrix @ b.matrix, a.compose(b).matrix, atol=1e-12)
    np.testing.assert_allclose(transform_points(a.matrix, x), a.apply(x), atol=1e-12)
    assert Sim3.identity().compose(a) == a
    # Hand case: s = 2, 90 degrees about z, t = (0, 0, 1): (1, 0, 0) -> (0, 2, 1).
    s = Sim3(2.0, rotation_about_axis([0, 0, 1], 90.0), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(s.apply([1.0, 0.0, 0.0]), [0.0, 2.0, 1.0], atol=1e-15)


def test_sim3_apply_pose_consistent_with_points() -> None:
    rng = np.random.default_rng(5)
    sim = random_sim3(rng)
    T = make_pose(random_rotations(4, rng), rng.normal(size=(4, 3)))
    T2 = sim.apply_pose(T)
    np.testing.assert_allclose(camera_center(T2), sim.apply(camera_center(T)), atol=1e-12)
    np.testing.assert_allclose(T2[:, :3, :3], sim.R @ T[:, :3, :3], atol=1e-12)
    # A camera-frame point at depth d in the old world is at depth s * d in the new one.
    p_cam = rng.normal(size=(4, 3))
    world_new = sim.apply(transform_points(T, p_cam))
    np.testing.assert_allclose(transform_points(T2, sim.scale * p_cam), world_new, atol=1e-12)


def test_sim3_dict_round_trip_and_validation() -> None:
    sim = random_sim3(np.random.default_rng(6))
    assert Sim3.from_dict(json.loads(json.dumps(sim.to_dict()))) == sim
    with pytest.raises(InputError, match=r"reg\.json: t: expected a field of a Sim3 \{scale, R"):
        Sim3.from_dict({"scale": 1.0, "R": np.eye(3).tolist()}, source="reg.json")
    with pytest.raises(InputError, match=r"reg\.json: expected a Sim3 object \{scale, R, t\}"):
        Sim3.from_dict("1 0 0", source="reg.json")
    with pytest.raises(InputError, match="reg.json"):
        Sim3.from_dict({"scale": -1.0, "R": np.eye(3).tolist(), "t": [0, 0, 0]}, "reg.json")
    with pytest.raises(ValueError, match="rotation"):
        Sim3(1.0, np.diag([1.0, 1.0, -1.0]), np.zeros(3))


def test_estimate_sim3_recovers_known_transform() -> None:
    rng = np.random.default_rng(7)
    true = random_sim3(rng)
    src = rng.normal(size=(30, 3))
    est = estimate_sim3(src, true.apply(src))
    assert est.scale == pytest.approx(true.scale, rel=1e-12)
    np.testing.assert_allclose(est.R, true.R, atol=1e-12)
    np.testing.assert_allclose(est.t, true.t, atol=1e-12)
    # Coplanar points and exactly three points are enough.
    flat = src.copy()
    flat[:, 2] = 0.0
    np.testing.assert_allclose(estimate_sim3(flat[:3], true.apply(flat[:3])).R, true.R, atol=1e-10)
    rigid = estimate_sim3(src, true.apply(src), with_scale=False)
    assert rigid.scale == 1.0
    np.testing.assert_allclose(rigid.R, true.R, atol=1e-12)


def test_estimate_sim3_weights_ignore_zero_weighted_points() -> None:
    rng = np.random.default_rng(8)
    true = random_sim3(rng)
    src = rng.normal(size=(10, 3))
    dst = true.apply(src)
    dst[:3] += 10.0
    w = np.r_[np.zeros(3), np.ones(7)]
    np.testing.assert_allclose(estimate_sim3(src, dst, weights=w).matrix, true.matrix, atol=1e-10)


def test_estimate_sim3_degenerate() -> None:
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        estimate_sim3(line, line + 1.0)
    with pytest.raises(ValueError, match="collinear"):
        estimate_sim3(np.ones((4, 3)), np.random.default_rng(0).normal(size=(4, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        estimate_sim3(np.eye(3)[:2], np.eye(3)[:2])


def test_estimate_sim3_ransac_with_30_percent_outliers() -> None:
    rng = np.random.default_rng(9)
    true = random_sim3(rng)
    src = rng.uniform(-5, 5, (100, 3))
    dst = true.apply(src) + rng.normal(scale=0.005, size=(100, 3))
    outliers = rng.permutation(100)[:30]
    dst[outliers] += rng.uniform(1.0, 10.0, (30, 1)) * rng.normal(size=(30, 3))
    sim, inliers, residuals = estimate_sim3_ransac(src, dst, threshold=0.05, iterations=300)
    expected = np.ones(100, bool)
    expected[outliers] = False
    np.testing.assert_array_equal(inliers, expected)
    assert sim.scale == pytest.approx(true.scale, rel=1e-3)
    assert rotation_angle_deg(sim.R, true.R) < 0.05
    np.testing.assert_allclose(residuals, np.linalg.norm(sim.apply(src) - dst, axis=-1))
    # Deterministic for a seed.
    again = estimate_sim3_ransac(src, dst, threshold=0.05, iterations=300)
    assert again[0] == sim
    with pytest.raises(ValueError, match="min_inliers"):
        estimate_sim3_ransac(src, dst, threshold=0.05, iterations=300, min_inliers=90)


def test_sim3_from_colmap_maps_points_as_pycolmap_does() -> None:
    sim = random_sim3(np.random.default_rng(3))
    colmap = pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.R), sim.t.copy())
    x = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(Sim3.from_colmap(colmap).apply(x), colmap * x, atol=1e-12)


def test_sim3_from_two_posed_cameras_round_trip() -> None:
    rng = np.random.default_rng(12)
    truth = random_sim3(rng)
    T_src = make_pose(random_rotations(2, rng), rng.normal(size=(2, 3)))
    T_dst = truth.apply_pose(T_src)
    sim3, centre, angle = estimate_sim3_from_poses(T_src, T_dst)
    assert sim3.scale == pytest.approx(truth.scale, rel=1e-9)
    np.testing.assert_allclose(sim3.R, truth.R, atol=1e-9)
    np.testing.assert_allclose(sim3.t, truth.t, atol=1e-9)
    np.testing.assert_allclose(centre, 0.0, atol=1e-9)
    np.testing.assert_allclose(angle, 0.0, atol=1e-5)
    # and back: the inverse moves the destination cameras onto the source ones
    back, _, _ = estimate_sim3_from_poses(T_dst, T_src)
    np.testing.assert_allclose(back.matrix, truth.inverse().matrix, atol=1e-9)


def test_sim3_from_poses_hand_case_and_residuals() -> None:
    # Two cameras 1 m apart on x, looking along z; in the destination the world is turned
    # 90 degrees about z, doubled and lifted 1 m: the centres go to (0, 0, 1) and (0, 2, 1).
    Rz = rotation_about_axis([0, 0, 1], 90.0)
    T_src = make_pose(np.stack([np.eye(3)] * 2), np.array([[0.0, 0, 0], [1.0, 0, 0]]))
    T_dst = make_pose(np.stack([Rz] * 2), np.array([[0.0, 0, 1], [0.0, 2, 1]]))
    sim3, centre, angle = estimate_sim3_from_poses(T_src, T_dst)
    assert sim3.scale == pytest.approx(2.0)
    np.testing.assert_allclose(sim3.R, Rz, atol=1e-12)
    np.testing.assert_allclose(sim3.t, [0.0, 0.0, 1.0], atol=1e-12)
    # one destination camera turned 10 degrees more: both rotation residuals are 5 degrees
    T_dst[1, :3, :3] = rotation_about_axis([0, 0, 1], 100.0)
    _, centre, angle = estimate_sim3_from_poses(T_src, T_dst)
    np.testing.assert_allclose(angle, [5.0, 5.0], atol=1e-9)
    # the baseline is now turned 5 degrees off the destination's: each centre, 1 m from the
    # middle after the scale (2 cos 5), lies sin 5 off its destination
    np.testing.assert_allclose(centre, [np.sin(np.radians(5.0))] * 2, atol=1e-12)


def test_sim3_from_poses_refuses_what_does_not_determine_it() -> None:
    T = make_pose(np.stack([np.eye(3)] * 2), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="coincident"):
        estimate_sim3_from_poses(T, T)
    with pytest.raises(ValueError, match="at least 2"):
        estimate_sim3_from_poses(T[:1], T[:1])
    with pytest.raises(ValueError, match="equal shapes"):
        estimate_sim3_from_poses(T, np.concatenate([T, T]))
