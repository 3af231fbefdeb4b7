"""Registration to the scan frame: the robust Sim3 from rendering centres, and how it is
applied to a clip's poses and points."""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import pytest

from egoloc.data.ego4d.renderings import load_renderings
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import look_at, rotation_about_axis
from egoloc.geometry.registration import (
    ReferenceRenderings,
    Registration,
    apply_registration,
    estimate_registration,
)
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.record import PosedFrame, assemble_poses
from egoloc.geometry.sim3 import Sim3

TRUE = Sim3(2.5, rotation_about_axis([0.2, 0.3, 1.0], 40.0), np.array([1.0, -2.0, 0.5]))


def test_estimate_registration_rejects_outliers() -> None:
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, size=(10, 3))
    dst = TRUE.apply(src) + rng.normal(0, 0.005, size=(10, 3))
    dst[[2, 7]] += [1.0, 0.0, 0.0]  # two renderings localised wrongly
    names = [f"r{i}" for i in range(10)]
    reg = estimate_registration(0, names, src, dst, SfMConfig(reg_max_error=0.1))
    assert reg.failure is None
    assert reg.inliers.tolist() == [i not in (2, 7) for i in range(10)]
    assert reg.sim3.scale == pytest.approx(2.5, rel=1e-2)
    np.testing.assert_allclose(reg.sim3.apply(src[:3]), TRUE.apply(src[:3]), atol=0.02)
    assert 0.001 < reg.residual < 0.02
    assert reg.errors[2] > 0.9


def test_estimate_registration_needs_three_agreeing_renderings() -> None:
    src = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    reg = estimate_registration(3, ["a", "b"], src, TRUE.apply(src), SfMConfig())
    assert reg.sim3 is None and "2 renderings localised in model 3, 3 needed" in reg.failure
    # three renderings that disagree with any single Sim3 at this threshold
    src = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], [0.0, 0, 1]])
    dst = np.array([[0.0, 0, 0], [5.0, 0, 0], [0.0, 0.1, 0], [3.0, 3, 3]])
    reg = estimate_registration(0, list("abcd"), src, dst, SfMConfig(reg_max_error=0.01))
    assert reg.sim3 is None and reg.failure.startswith("no Sim3")
    # collinear centres do not fix the rotation
    src = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    reg = estimate_registration(0, list("abc"), src, TRUE.apply(src), SfMConfig())
    assert reg.sim3 is None


def _two_model_poses():
    cam = Camera.pinhole(100, 100, 50, 50, 100, 100)
    T0 = look_at([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    T1 = look_at([1.0, 0.0, 0.0], [1.0, 1.0, 0.0])
    posed = {
        0: PosedFrame(T0, "mapper", 0, np.array([1]), np.array([[5.0, 6.0]]), np.array([0])),
        1: PosedFrame(
            T1, "localized", 0, np.array([2]), np.array([[7.0, 8.0]]), np.array([1]), 0.4
        ),
        2: PosedFrame(T0, "mapper", 1, np.array([3]), np.array([[9.0, 9.0]]), np.array([2])),
    }
    points = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [5.0, 5.0, 5.0]])
    return assemble_poses(np.array([0, 1, 2, 3]), posed, points, np.array([0, 0, 1]), cam)


def test_apply_registration_maps_registered_and_drops_the_other_model() -> None:
    poses = _two_model_poses()
    reg = Registration(0, TRUE, 0.01, ["a", "b", "c"], np.zeros(3), np.ones(3, bool))
    out = apply_registration(
        poses, [reg, Registration(1, None, None, [], np.zeros(0), np.zeros(0, bool), "x")]
    )
    assert (
        out.registered and out.units == "metres" and out.sim3 == TRUE and out.sim3_residual == 0.01
    )
    np.testing.assert_allclose(out.pose(0), TRUE.apply_pose(poses.pose(0)))
    np.testing.assert_allclose(out.pose(1), TRUE.apply_pose(poses.pose(1)))
    assert out.source.tolist() == ["mapper", "localized", "none", "none"]
    assert out.pose(2) is None and out.observations(2)[1].size == 0
    np.testing.assert_allclose(out.points3d[:2], TRUE.apply(poses.points3d[:2]))
    np.testing.assert_allclose(out.points3d[2], poses.points3d[2])  # its model is not in metres
    # the registered camera still sees its point where it did
    T = out.pose(0)
    p_cam = (out.points3d[0] - T[:3, 3]) @ T[:3, :3]
    q_cam = (poses.points3d[0] - poses.pose(0)[:3, 3]) @ poses.pose(0)[:3, :3]
    np.testing.assert_allclose(p_cam, TRUE.scale * q_cam, atol=1e-12)


def test_apply_registration_without_any_sim3_changes_nothing() -> None:
    poses = _two_model_poses()
    out = apply_registration(
        poses, [Registration(0, None, None, [], np.zeros(0), np.zeros(0, bool), "x")]
    )
    assert out is poses and not out.registered


def test_reference_renderings_of_a_list(tmp_path) -> None:
    (tmp_path / "list.txt").write_text("geo_0.jpg 1 2 3\ngeo_1.jpg -1.5 0 2\n")
    r = ReferenceRenderings(tmp_path / "images", tuple(load_renderings(tmp_path / "list.txt")))
    assert [n for n, _ in r.centres] == ["geo_0.jpg", "geo_1.jpg"]
    np.testing.assert_array_equal(r.centres[1][1], [-1.5, 0.0, 2.0])
    assert r.camera is None and r.images_dir == tmp_path / "images"
    assert r.fingerprint() != ReferenceRenderings(r.images_dir, r.centres[:1]).fingerprint()


def test_frames_of_a_model_that_did_not_register_are_localised_again(monkeypatch, tmp_path) -> None:
    import egoloc.geometry.registration as registration

    poses = _two_model_poses()
    reg = Registration(0, TRUE, 0.01, ["a", "b", "c"], np.zeros(3), np.ones(3, bool))
    failed = Registration(1, None, None, [], np.zeros(0), np.zeros(0, bool), "x")
    dropped_out = apply_registration(poses, [reg, failed])
    earlier = {"rounds": [{"targets": 2}], "unposed": {"3": "old reason"}}
    dropped_out = dataclasses.replace(dropped_out, report={"localization": earlier, "models": 2})
    calls = []

    def localize(current, db_path, conf, matched_frames=()):
        # frame 2 (of the model that did not register) is unposed in the registered map
        calls.append((current.source.tolist(), db_path))
        again = {"rounds": [{"targets": 2, "localized": 0}]}
        again["unposed"] = {"2": "6 matches to map points", "3": "no posed frame"}
        return current, again

    monkeypatch.setattr(registration, "localize_unregistered", localize)
    monkeypatch.setattr(registration, "writing_database", contextlib.nullcontext)
    out = registration.relocalize_dropped(
        dropped_out, np.array([2]), tmp_path / "database.db", SfMConfig()
    )
    assert calls == [(["mapper", "localized", "none", "none"], tmp_path / "database.db")]
    loc = out.report["localization"]
    assert out.report["models"] == 2 and loc["rounds"] == earlier["rounds"]
    assert loc["after_registration"] == {"dropped": 1, "rounds": [{"targets": 2, "localized": 0}]}
    assert loc["unposed"] == {
        "2": "its model did not register to the scan, and in the registered map: "
        "6 matches to map points",
        "3": "no posed frame",
    }
