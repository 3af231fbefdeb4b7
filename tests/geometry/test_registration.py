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
    join_registration,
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


SCAN_RENDERINGS = np.stack(
    [
        look_at([0.0, 0.0, 1.5], [1.0, 0.0, 1.5]),
        look_at([2.0, 1.0, 1.5], [2.0, 3.0, 1.2]),
        look_at([1.0, -1.0, 1.4], [0.0, 0.0, 1.0]),
    ]
)
OTHER = Sim3(0.4, rotation_about_axis([1.0, 0.0, 0.2], -70.0), np.array([0.3, 0.0, -1.0]))


def _shared_renderings(scan: np.ndarray = SCAN_RENDERINGS):
    """Renderings posed (``scan``) in the scan frame, in a registered model's world (``TRUE``
    maps it to the scan) and in a second model's world (``OTHER`` does)."""
    names = [f"geo_{i}.jpg" for i in range(len(scan))]
    theirs = dict(zip(names, TRUE.inverse().apply_pose(scan), strict=True))
    own = dict(zip(names, OTHER.inverse().apply_pose(scan), strict=True))
    reg = Registration(0, TRUE, 0.01, names, np.zeros(len(scan)), np.ones(len(scan), dtype=bool))
    failed = estimate_registration(1, names[:2], np.zeros((2, 3)), np.zeros((2, 3)), SfMConfig())
    return own, theirs, reg, failed


def test_a_model_with_two_renderings_joins_through_their_poses() -> None:
    own, theirs, reg, failed = _shared_renderings()
    two = {n: own[n] for n in ["geo_0.jpg", "geo_1.jpg"]}  # too few for a Sim3 of centres
    joined = join_registration(failed, two, [(reg, theirs)], SfMConfig())
    assert joined.sim3 is not None and joined.joined_to == 0 and joined.failure is None
    assert joined.names == ["geo_0.jpg", "geo_1.jpg"] and joined.residual < 1e-9
    np.testing.assert_allclose(joined.sim3.matrix, OTHER.matrix, atol=1e-9)
    # a rendering the registered model did not localise, or that its Sim3 does not fit,
    # plays no part
    assert join_registration(failed, own, [(reg, {"geo_1.jpg": theirs["geo_1.jpg"]})],
                             SfMConfig()) is failed  # fmt: skip
    outlier = dataclasses.replace(reg, inliers=np.array([True, False, False]))
    assert join_registration(failed, own, [(outlier, theirs)], SfMConfig()) is failed


def test_a_join_is_refused_when_the_shared_renderings_disagree_or_bunch() -> None:
    own, theirs, reg, failed = _shared_renderings()
    T = own["geo_2.jpg"].copy()
    T[:3, :3] = T[:3, :3] @ rotation_about_axis([0.0, 1.0, 0.0], 10.0)  # localised 10 deg off
    refused = join_registration(failed, {**own, "geo_2.jpg": T}, [(reg, theirs)], SfMConfig())
    assert refused.sim3 is None and refused.joined_to is None
    assert refused.failure.startswith(failed.failure)
    assert "not joined to model 0 by 3 shared renderings" in refused.failure
    assert "degrees" in refused.failure
    # two renderings 0.2 m apart: agreeing, but their spread cannot fix the scale
    near = SCAN_RENDERINGS[:2].copy()
    near[1, :3, 3] = near[0, :3, 3] + [0.0, 0.2, 0.0]
    own, theirs, reg, failed = _shared_renderings(near)
    refused = join_registration(failed, own, [(reg, theirs)], SfMConfig())
    assert refused.sim3 is None and "0.20 m apart (reg_join_min_baseline)" in refused.failure
    joined = join_registration(failed, own, [(reg, theirs)], SfMConfig(reg_join_min_baseline=0.1))
    assert joined.sim3 is not None
    # apart in the scan but at one place in the model: no scale, refused with why
    own["geo_1.jpg"] = own["geo_1.jpg"].copy()
    own["geo_1.jpg"][:3, 3] = own["geo_0.jpg"][:3, 3]
    refused = join_registration(failed, own, [(reg, theirs)], SfMConfig(reg_join_min_baseline=0.1))
    assert refused.sim3 is None and "coincident centres" in refused.failure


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


def test_a_joined_model_is_mapped_and_takes_the_id_of_the_model_it_joined() -> None:
    poses = _two_model_poses()
    reg = Registration(0, TRUE, 0.01, ["a", "b", "c"], np.zeros(3), np.ones(3, bool))
    joined = Registration(1, OTHER, 0.02, ["a", "b"], np.zeros(2), np.ones(2, bool), joined_to=0)
    out = apply_registration(poses, [reg, joined])
    assert out.source.tolist() == ["mapper", "localized", "mapper", "none"]  # nothing dropped
    np.testing.assert_allclose(out.pose(2), OTHER.apply_pose(poses.pose(2)))
    np.testing.assert_allclose(out.points3d[2], OTHER.apply(poses.points3d[2]))
    assert out.model_id[:3].tolist() == [0, 0, 0] and out.point_model_id.tolist() == [0, 0, 0]
    assert out.sim3 == TRUE  # the clip's Sim3 stays that of the model with the most frames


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
    out = registration.relocalize_in_registered_map(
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


def test_register_joins_a_model_with_two_renderings_and_localises_again(
    monkeypatch, tmp_path
) -> None:
    """register()'s wiring, with the database, the matching and the localisation stood in:
    model 1 localises two renderings (its own Sim3 needs three) that model 0 localised too."""
    import egoloc.geometry.registration as registration
    from egoloc.geometry.sfm.localization import Localization

    poses = _two_model_poses()
    scan = np.concatenate([SCAN_RENDERINGS, look_at([3.0, -1.0, 2.0], [0.0, 0.0, 1.0])[None]])
    names = [f"geo_{i}.jpg" for i in range(len(scan))]
    (tmp_path / "renders").mkdir()
    for n in names:
        (tmp_path / "renders" / n).write_bytes(b"jpg")
    renderings = ReferenceRenderings(
        tmp_path / "renders",
        tuple((n, T[:3, 3]) for n, T in zip(names, scan, strict=True)),
        poses.camera,
    )
    ids = {f"renderings/{n}": 100 + i for i, n in enumerate(names)}
    in_model = {0: (TRUE, names), 1: (OTHER, names[:2])}

    def localize(db_path, image_ids, current, frames, camera, conf, **kw):
        sim3, seen = in_model[kw["model_ids"][0]]
        empty = np.zeros(0, dtype=np.int64)
        return {
            ids[f"renderings/{n}"]: Localization(
                sim3.inverse().apply_pose(scan[names.index(n)]), kw["model_ids"][0], empty,
                np.zeros((0, 2)), np.zeros((0, 3)), empty, 20, camera,
            )
            for n in seen
        }  # fmt: skip

    class Database:
        def read_all_images(self):
            return [dataclasses.make_dataclass("I", ["name", "image_id"])(n, i)
                    for n, i in ids.items()]  # fmt: skip

        def exists_keypoints(self, image_id):
            return True

    calls = []

    def localize_unregistered(current, db_path, conf, matched_frames=()):
        calls.append(current.source.tolist())
        return current, {"rounds": [], "unposed": {"3": "0 matches to map points"}}

    monkeypatch.setattr(
        registration, "open_database", lambda path: contextlib.nullcontext(Database())
    )
    monkeypatch.setattr(registration, "writing_database", contextlib.nullcontext)
    monkeypatch.setattr(registration, "match_to_keyframes", lambda *a, **k: None)
    monkeypatch.setattr(registration, "image_ids_by_name", lambda path: ids)
    monkeypatch.setattr(
        registration,
        "frame_images",
        lambda path: {fn: (fn + 1, f"frames/{fn:06d}.jpg") for fn in range(4)},
    )
    monkeypatch.setattr(registration, "localize_images", localize)
    monkeypatch.setattr(registration, "localize_unregistered", localize_unregistered)
    out = registration.register(poses, renderings, tmp_path / "sfm", SfMConfig())
    models = out.report["registration"]["models"]
    assert [m["registered"] for m in models] == [True, True]
    assert [m["joined_to"] for m in models] == [None, 0]
    np.testing.assert_allclose(out.pose(2), OTHER.apply_pose(poses.pose(2)), atol=1e-6)
    assert out.model_id[:3].tolist() == [0, 0, 0]
    assert calls == [["mapper", "localized", "mapper", "none"]]  # frame 3, after the join
    assert out.report["localization"]["after_registration"]["dropped"] == 0
    # with joining off, model 1 is dropped as before (and its frame localised again)
    out = registration.register(poses, renderings, tmp_path / "sfm", SfMConfig(reg_join=False))
    assert out.source.tolist()[2] == "none"
    assert "3 needed" in out.report["registration"]["models"][1]["failure"]
