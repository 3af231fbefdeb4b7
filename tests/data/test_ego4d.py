"""Ego4D records and JSON I/O, on the real validation fixtures (copies are mutated, never the
originals)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from egoloc.data.ego4d.intrinsics import FisheyeIntrinsics, load_intrinsics, write_intrinsics
from egoloc.data.ego4d.mapping import link_vq3d_to_vq2d, load_mapping, write_mapping
from egoloc.data.ego4d.predictions import (
    PREDICTION_KEYS,
    Prediction,
    fill_vq3d_template,
    load_predictions,
)
from egoloc.data.ego4d.records import ClipInfo, FrameBox, QueryKey
from egoloc.data.ego4d.renderings import load_renderings, write_renderings
from egoloc.data.ego4d.vq2d import VQ2DQuery, load_vq2d, write_vq2d
from egoloc.data.ego4d.vq3d import Box3D, VQ3DQuery, load_vq3d, write_vq3d
from egoloc.errors import InputError
from egoloc.geometry.camera import Camera

VQ2D = "vq_val_vq3d.json"
VQ3D = "vq3d_val.json"
TEMPLATE = "vq3d_test_unannotated_template.json"
MAPPING = "mapping_vq2d_to_vq3d_queries_annotations_val.json"
INTRINSICS = "scan_to_intrinsics_egoloc.json"
RENDERINGS = "geo_unict_3dscan_001.txt"


def _mutated(src: Path, dst: Path, edit) -> Path:
    """Copy a JSON fixture to ``dst`` after ``edit(data)`` changed it in memory."""
    data = json.loads(src.read_text())
    edit(data)
    dst.write_text(json.dumps(data))
    return dst


def _strip_predictions(data: dict) -> dict:
    for video in data["videos"]:
        for clip in video["clips"]:
            for annotation in clip["annotations"]:
                for qset in annotation.get("query_sets", {}).values():
                    for key in PREDICTION_KEYS:
                        qset.pop(key, None)
    return data


# ----------------------------------------------------------------------------- VQ3D


def test_vq3d_val_counts_and_placeholders(ego4d_dir: Path) -> None:
    vq3d = load_vq3d(ego4d_dir / VQ3D)
    assert vq3d.split == "val"
    assert len({c.video_uid for c in vq3d.clips.values()}) == 17
    assert len(vq3d.clips) == 44
    assert vq3d.n_annotations == 74 and vq3d.n_placeholders == 5
    assert len(vq3d.queries) == 164 == len(vq3d.by_key)
    assert all(q.is_annotated and q.object_title for q in vq3d.queries)
    # The first clip's annotation 0 is a placeholder: its queries keep index 1.
    first = vq3d.clips["6c641082-044e-46a7-ad5f-85568119e09e"]
    assert first.n_annotations == 2 and first.scan_uid == "unict_Scooter mechanic_31"
    indices = {q.key.annotation_index for q in vq3d.queries if q.key.clip_uid == first.clip_uid}
    assert indices == {1}
    assert vq3d.raw["videos"][0]["clips"][0]["annotations"][0] == {}
    # Query order is file order, query-set order included.
    assert [q.key.qset_id for q in vq3d.queries[:3]] == ["3", "1", "2"]


def test_vq3d_box_values_and_scan_frame(ego4d_dir: Path) -> None:
    q = load_vq3d(ego4d_dir / VQ3D).by_key[QueryKey("6c641082-044e-46a7-ad5f-85568119e09e", 1, "3")]
    assert q.object_title == "binding wire"
    np.testing.assert_allclose(
        q.box1.center, [-2.846816749527613, 0.6058122059511082, 0.9545435628776114]
    )
    # annotation [x, y, z] -> scan [y, -x, z]
    np.testing.assert_allclose(
        q.box1.center_scan, [0.6058122059511082, 2.846816749527613, 0.9545435628776114]
    )
    size = [0.09708485372702313, 0.016916472210307794, 0.10497203143554086]
    assert q.box1.diagonal == pytest.approx(math.sqrt(sum(s * s for s in size)))
    np.testing.assert_allclose(q.box2.rotation[2], -0.03712541388677795)


def test_box3d_hand_values() -> None:
    box = Box3D(center=[1.0, 2.0, 3.0], rotation=[0, 0, 0], size=[3.0, 4.0, 12.0])
    np.testing.assert_allclose(box.center_scan, [2.0, -1.0, 3.0])
    assert box.diagonal == pytest.approx(13.0)  # sqrt(9 + 16 + 144)
    with pytest.raises(InputError, match="size"):
        Box3D(center=[0, 0, 0], rotation=[0, 0, 0], size=[1.0, 0.0, 1.0])


def test_test_template_loads_unannotated(ego4d_dir: Path) -> None:
    template = load_vq3d(ego4d_dir / TEMPLATE)
    assert template.split == "test"
    assert len(template.queries) == 264 and template.n_placeholders == 7
    assert all(
        q.box1 is None and q.box2 is None and q.object_title is None for q in template.queries
    )
    assert template.queries[0].annotation_uid == "efb4f9ca-42ce-4fd3-9817-01f58078331e"
    assert template.queries[0].scan_uid == "unict_Bike mechanic_34"


def test_vq3d_write_read_round_trip(ego4d_dir: Path, tmp_path: Path) -> None:
    vq3d = load_vq3d(ego4d_dir / VQ3D)
    out = tmp_path / "vq3d.json"
    write_vq3d(out, vq3d.queries, split="val")
    back = load_vq3d(out)
    # The whole video tree comes back: placeholders (gaps in indices), order, boxes.
    assert back.raw["videos"] == vq3d.raw["videos"]
    assert [q.key for q in back.queries] == [q.key for q in vq3d.queries]
    assert back.n_placeholders == 5


# ----------------------------------------------------------------------------- VQ2D and mapping


def test_vq2d_counts_and_clips(ego4d_dir: Path) -> None:
    vq2d = load_vq2d(ego4d_dir / VQ2D)
    assert vq2d.split == "val" and vq2d.n_invalid == 0
    assert len({c.video_uid for c in vq2d.clips.values()}) == 17
    assert len(vq2d.clips) == 44
    assert sum(c.n_annotations for c in vq2d.clips.values()) == 76
    assert len(vq2d.queries) == 228
    clip = vq2d.clips["1839af1c-6999-4bc4-87f7-550dd9be4b91"]
    assert (clip.fps, clip.clip_start_frame, clip.clip_end_frame) == (5.0, 0, 14400)
    assert (clip.video_start_sec, clip.video_end_sec) == (1800.0, 2280.0)
    assert clip.source_clip_uid == "92470157-e06e-41ef-a038-665242deb89c"
    assert [q.key.clip_uid for q in vq2d.by_clip(clip.clip_uid)] == [clip.clip_uid] * 3
    assert vq2d.by_clip("no-such-clip") == []
    assert all(q.response_track and q.object_title for q in vq2d.queries)


def test_vq2d_box_conversion(ego4d_dir: Path) -> None:
    vq2d = load_vq2d(ego4d_dir / VQ2D)
    assert vq2d.queries[0].key.qset_id == "3"  # file order: this annotation lists "3" first
    q = vq2d.by_key[QueryKey("1839af1c-6999-4bc4-87f7-550dd9be4b91", 0, "1")]
    assert q.query_frame == 1589 and q.object_title == "phone"
    crop = q.visual_crop
    # x, y, width, height = 1600.59, 161.31, 199.54, 275.07 -> x2 = 1800.13, y2 = 436.38
    np.testing.assert_allclose(crop.xyxy, [1600.59, 161.31, 1800.13, 436.38])
    assert (crop.frame_number, crop.original_width, crop.original_height) == (1475, 1920, 1080)
    first = q.response_track[0]  # y is slightly negative in the file
    np.testing.assert_allclose(first.xyxy, [1050.13, -0.14, 1050.13 + 193.07, -0.14 + 80.74])
    assert first.frame_number == 1543 and first.video_frame_number == 63258
    # Every box agrees with the raw file through the writer's conversion back.
    raw_qset = vq2d.raw["videos"][0]["clips"][0]["annotations"][0]["query_sets"]["1"]
    for box, raw in zip(q.response_track, raw_qset["response_track"], strict=True):
        back = box.to_ego4d()
        assert back.keys() == raw.keys()
        for k in raw:
            assert back[k] == pytest.approx(raw[k], abs=1e-9)


def test_framebox_rejects_empty() -> None:
    with pytest.raises(InputError):
        FrameBox(0, 10.0, 10.0, 10.0, 20.0, original_width=100, original_height=100)


def test_vq2d_write_read_round_trip(ego4d_dir: Path, tmp_path: Path) -> None:
    vq2d = load_vq2d(ego4d_dir / VQ2D)
    out = tmp_path / "vq2d.json"
    write_vq2d(out, vq2d.queries, vq2d.clips, split="val")
    back = load_vq2d(out)
    assert back.clips == vq2d.clips
    assert len(back.queries) == len(vq2d.queries)
    for a, b in zip(vq2d.queries, back.queries, strict=True):
        assert (a.key, a.video_uid, a.query_frame, a.object_title) == (
            b.key,
            b.video_uid,
            b.query_frame,
            b.object_title,
        )
        np.testing.assert_allclose(a.visual_crop.xyxy, b.visual_crop.xyxy)
        assert len(a.response_track) == len(b.response_track)
        np.testing.assert_allclose(
            [x.xyxy for x in a.response_track], [x.xyxy for x in b.response_track]
        )


def test_vq2d_invalid_query_sets(ego4d_dir: Path, tmp_path: Path) -> None:
    def invalidate(data: dict) -> None:
        data["videos"][0]["clips"][0]["annotations"][0]["query_sets"]["2"]["is_valid"] = False

    path = _mutated(ego4d_dir / VQ2D, tmp_path / "vq2d.json", invalidate)
    skipped = load_vq2d(path)
    assert len(skipped.queries) == 227 and skipped.n_invalid == 1
    assert QueryKey("1839af1c-6999-4bc4-87f7-550dd9be4b91", 0, "2") not in skipped.by_key
    kept = load_vq2d(path, include_invalid=True)
    assert len(kept.queries) == 228
    assert not kept.by_key[QueryKey("1839af1c-6999-4bc4-87f7-550dd9be4b91", 0, "2")].is_valid


def test_mapping_reaches_every_vq3d_query(ego4d_dir: Path) -> None:
    vq3d, vq2d = load_vq3d(ego4d_dir / VQ3D), load_vq2d(ego4d_dir / VQ2D)
    mapping = load_mapping(ego4d_dir / MAPPING)
    assert len(mapping) == 164
    pairs = link_vq3d_to_vq2d(vq3d, vq2d, mapping)
    assert [q3.key for q3, _ in pairs] == [q.key for q in vq3d.queries]
    assert all(q3.object_title == q2.object_title for q3, q2 in pairs)
    # Indices differ where the VQ3D clip starts with a placeholder.
    key = QueryKey("6c641082-044e-46a7-ad5f-85568119e09e", 1, "3")
    assert mapping[key] == QueryKey(key.clip_uid, 0, "3")


def test_missing_link_names_the_query(ego4d_dir: Path) -> None:
    vq3d, vq2d = load_vq3d(ego4d_dir / VQ3D), load_vq2d(ego4d_dir / VQ2D)
    mapping = load_mapping(ego4d_dir / MAPPING)
    key = vq3d.queries[5].key
    del mapping[key]
    with pytest.raises(InputError, match=key.clip_uid) as e:
        link_vq3d_to_vq2d(vq3d, vq2d, mapping)
    assert "mapping" in str(e.value)


def test_mapping_write_read_round_trip(ego4d_dir: Path, tmp_path: Path) -> None:
    vq3d, mapping = load_vq3d(ego4d_dir / VQ3D), load_mapping(ego4d_dir / MAPPING)
    out = tmp_path / "mapping.json"
    write_mapping(out, mapping, vq3d.clips)
    assert load_mapping(out) == mapping
    # the real file again: every annotation index of every clip, {} for placeholders
    assert json.loads(out.read_text()) == json.loads((ego4d_dir / MAPPING).read_text())
    key = next(iter(mapping))
    with pytest.raises(InputError, match="same clip"):
        write_mapping(tmp_path / "x.json", {key: QueryKey("other", 0, "1")}, vq3d.clips)
    with pytest.raises(InputError, match="one of the clips"):
        write_mapping(tmp_path / "x.json", {key: key}, {})


def test_writers_add_the_keys_they_are_given(tmp_path: Path) -> None:
    crop = FrameBox(3, 10.0, 10.0, 20.0, 30.0, original_width=64, original_height=48)
    key = QueryKey("clip", 0, "1")
    clips = {
        "clip": ClipInfo("clip", "video", fps=5.0, extra={"annotation_complete": True}),
        "empty": ClipInfo("empty", "video"),
    }
    q2 = VQ2DQuery(key, "video", 5, crop, (crop,), "cup", extra={"errors": [], "x": 1})
    header = {"version": "1", "date": "230101", "description": "d"}
    write_vq2d(tmp_path / "2d.json", [q2], clips, "val", header, {"warnings": []})
    raw = json.loads((tmp_path / "2d.json").read_text())
    assert {k: raw[k] for k in header} == header
    clip = raw["videos"][0]["clips"][0]
    assert clip["annotation_complete"] is True and raw["videos"][0]["clips"][1]["annotations"] == []
    assert clip["annotations"][0]["warnings"] == []
    assert {"errors": [], "x": 1}.items() <= clip["annotations"][0]["query_sets"]["1"].items()
    back = load_vq2d(tmp_path / "2d.json")
    assert back.queries == [q2] and list(back.clips) == ["clip", "empty"]
    # VQ3D: the given clips, those without queries and trailing placeholders included
    q3 = VQ3DQuery(QueryKey("clip", 1, "1"), "video", "scan")
    clips3 = {
        "clip": ClipInfo("clip", "video", n_annotations=3, scan_uid="scan"),
        "empty": ClipInfo("empty", "video", scan_uid="scan"),
    }
    write_vq3d(tmp_path / "3d.json", [q3], "val", clips=clips3, header={"version": "1.0"})
    back3 = load_vq3d(tmp_path / "3d.json")
    assert back3.raw["version"] == "1.0" and list(back3.clips) == ["clip", "empty"]
    assert back3.clips["clip"].n_annotations == 3 and back3.n_placeholders == 2
    with pytest.raises(InputError, match="scan_uid"):
        write_vq3d(tmp_path / "x.json", [q3], "val", clips={"clip": ClipInfo("clip", "video")})


# ----------------------------------------------------------------------------- bad input


def test_missing_file_and_malformed_json(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="nope.json.*existing file"):
        load_vq3d(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"videos": [')
    with pytest.raises(InputError, match="bad.json.*valid JSON"):
        load_vq2d(bad)
    with pytest.raises(InputError, match="videos"):
        load_vq3d(_write(tmp_path / "empty.json", {"version": "1"}))


def _write(path: Path, data: object) -> Path:
    path.write_text(json.dumps(data))
    return path


def test_query_set_without_boxes(ego4d_dir: Path, tmp_path: Path) -> None:
    def drop(data: dict) -> None:
        del data["videos"][3]["clips"][0]["annotations"][1]["query_sets"]["1"]["3d_annotation_2"]

    path = _mutated(ego4d_dir / VQ3D, tmp_path / "vq3d.json", drop)
    field = "videos[3].clips[0].annotations[1].query_sets['1'].3d_annotation_2"
    with pytest.raises(InputError) as e:
        load_vq3d(path)
    assert str(path) in str(e.value) and field in str(e.value)


def test_zero_size_box(ego4d_dir: Path, tmp_path: Path) -> None:
    def flatten(data: dict) -> None:
        data["videos"][3]["clips"][0]["annotations"][0]["query_sets"]["2"]["visual_crop"][
            "width"
        ] = 0.0

    path = _mutated(ego4d_dir / VQ2D, tmp_path / "vq2d.json", flatten)
    field = "videos[3].clips[0].annotations[0].query_sets['2'].visual_crop.width"
    with pytest.raises(InputError, match="positive") as e:
        load_vq2d(path)
    assert str(path) in str(e.value) and field in str(e.value)


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d["videos"][1]["clips"][0].update(clip_uid=7), "videos[1].clips[0].clip_uid"),
        (lambda d: d["videos"][2].update(clips={}), "videos[2].clips"),
        (lambda d: d["videos"][0]["clips"][0]["annotations"].append({"x": 1}), "annotations[2]"),
        (
            lambda d: d["videos"][0]["clips"][0]["annotations"][1]["query_sets"]["1"][
                "3d_annotation_1"
            ]["position"].update(x="1.0"),
            "query_sets['1'].3d_annotation_1.position.x",
        ),
        (lambda d: d["videos"][0].pop("scan_uid"), "videos[0].scan_uid"),
        (lambda d: d["videos"][5].update(split="test"), "split"),
    ],
)
def test_vq3d_wrong_types(ego4d_dir: Path, tmp_path: Path, edit, field: str) -> None:
    path = _mutated(ego4d_dir / VQ3D, tmp_path / "vq3d.json", edit)
    with pytest.raises(InputError) as e:
        load_vq3d(path)
    assert str(path) in str(e.value) and field in str(e.value)


def test_duplicate_clip_refused(ego4d_dir: Path, tmp_path: Path) -> None:
    path = _mutated(
        ego4d_dir / VQ3D,
        tmp_path / "vq3d.json",
        lambda d: d["videos"][1]["clips"].append(d["videos"][0]["clips"][0]),
    )
    with pytest.raises(InputError, match="unique"):
        load_vq3d(path)


def test_mapping_bad_entry(ego4d_dir: Path, tmp_path: Path) -> None:
    def corrupt(data: dict) -> None:
        clips = data["0066ab25-04ad-41b2-89ab-283d2bfa1c4b"]
        clips["6c641082-044e-46a7-ad5f-85568119e09e"]["1"]["3"] = {"ai": "zero", "qset_id": "3"}

    path = _mutated(ego4d_dir / MAPPING, tmp_path / "mapping.json", corrupt)
    with pytest.raises(InputError, match=r"\['1'\]\['3'\]\.ai.*integer"):
        load_mapping(path)


# ----------------------------------------------------------------------------- predictions


def _predictions_for(keys: list[QueryKey]) -> dict[QueryKey, Prediction]:
    pose = np.eye(4)
    pose[:3, 3] = [0.5, -1.0, 1.5]
    out = {}
    for i, key in enumerate(keys):
        world = np.array([i, 1.0, 2.0])
        out[key] = Prediction(world, world - pose[:3, 3], pose)
    out[keys[-1]] = Prediction(world=None, query=None, query_pose=None)
    return out


def test_fill_template_round_trip(ego4d_dir: Path, tmp_path: Path) -> None:
    template = load_vq3d(ego4d_dir / TEMPLATE)
    keys = [q.key for q in template.queries[::5]]
    preds = _predictions_for(keys)
    out = tmp_path / "submission.json"
    fill_vq3d_template(ego4d_dir / TEMPLATE, preds, out)
    written = json.loads(out.read_text())
    original = json.loads((ego4d_dir / TEMPLATE).read_text())
    # Nothing but prediction keys changed: same tree, same key order, same placeholders.
    assert json.dumps(_strip_predictions(json.loads(out.read_text()))) == json.dumps(original)
    qset = written["videos"][0]["clips"][0]["annotations"][0]["query_sets"]["2"]
    assert qset["pred_3d_vec_world"] == [0.0, 1.0, 2.0]
    assert qset["pred_3d_vec_query_frame"] == qset["pred_3d_vec"] == [-0.5, 2.0, 0.5]
    assert qset["query_frame_pose"][0] == [1.0, 0.0, 0.0, 0.5]
    # The prediction without a world vector leaves the key out and writes nulls.
    last = keys[-1]
    raw_last = _qset(written, last)
    assert "pred_3d_vec_world" not in raw_last and raw_last["query_frame_pose"] is None
    # And load_predictions reads back what was written.
    back = load_predictions(out)
    assert back.split == "test" and not back.invalid
    assert set(back.predictions) == set(keys)
    for key, pred in preds.items():
        got = back.predictions[key]
        for name in ("world", "query", "query_pose"):
            a, b = getattr(pred, name), getattr(got, name)
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(a, b)


def _qset(raw: dict, key: QueryKey) -> dict:
    for video in raw["videos"]:
        for clip in video["clips"]:
            if clip["clip_uid"] == key.clip_uid:
                return clip["annotations"][key.annotation_index]["query_sets"][key.qset_id]
    raise KeyError(key)


def test_fill_replaces_old_predictions_of_the_val_file(ego4d_dir: Path, tmp_path: Path) -> None:
    vq3d = load_vq3d(ego4d_dir / VQ3D)
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    fill_vq3d_template(vq3d, _predictions_for([q.key for q in vq3d.queries]), first)
    fill_vq3d_template(first, {vq3d.queries[0].key: Prediction(world=[1.0, 2.0, 3.0])}, second)
    back = load_predictions(second)
    assert list(back.predictions) == [vq3d.queries[0].key]
    # Ground-truth boxes survive the fill.
    assert _strip_predictions(json.loads(second.read_text()))["videos"] == vq3d.raw["videos"]


def test_fill_refuses_unknown_keys_and_bad_values(ego4d_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.json"
    # Annotation 0 of this clip is a placeholder: no query there.
    placeholder = QueryKey("6c641082-044e-46a7-ad5f-85568119e09e", 0, "1")
    with pytest.raises(InputError, match="6c641082.*annotation 0"):
        fill_vq3d_template(ego4d_dir / VQ3D, {placeholder: Prediction(world=[0, 0, 0])}, out)
    assert not out.exists()
    with pytest.raises(InputError, match="finite"):
        Prediction(world=[0.0, float("nan"), 1.0])
    with pytest.raises(InputError, match="shape"):
        Prediction(query=[0.0, 1.0])
    with pytest.raises(InputError, match="rigid"):
        Prediction(query_pose=np.diag([2.0, 1.0, 1.0, 1.0]))


def test_load_predictions_invalid_and_official_key(ego4d_dir: Path, tmp_path: Path) -> None:
    def predict(data: dict) -> None:
        qsets = data["videos"][0]["clips"][0]["annotations"][1]["query_sets"]
        qsets["3"]["pred_3d_vec_world"] = [1.0, 2.0]  # wrong length
        qsets["3"]["pred_3d_vec"] = [0.0, 0.0, 1.0]  # official name only
        qsets["1"]["pred_3d_vec_world"] = [1.0, 2.0, 3.0]
        qsets["1"]["query_frame_pose"] = [[1, 0], [0, 1]]

    path = _mutated(ego4d_dir / VQ3D, tmp_path / "p.json", predict)
    got = load_predictions(path)
    clip = "6c641082-044e-46a7-ad5f-85568119e09e"
    k3, k1 = QueryKey(clip, 1, "3"), QueryKey(clip, 1, "1")
    assert set(got.invalid) == {k3, k1}
    assert "pred_3d_vec_world" in got.invalid[k3] and "query_frame_pose" in got.invalid[k1]
    assert got.predictions[k3].world is None
    np.testing.assert_array_equal(got.predictions[k3].query, [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(got.predictions[k1].world, [1.0, 2.0, 3.0])
    assert got.predictions[k1].query_pose is None
    assert len(got.clip_uids) == 44


# ----------------------------------------------------------------------------- cameras, scans


def test_intrinsics(ego4d_dir: Path, tmp_path: Path) -> None:
    intr = load_intrinsics(ego4d_dir / INTRINSICS)
    assert set(intr) == {
        "unict_Baker_32",
        "unict_Scooter mechanic_31",
        "unict_Bike mechanic_34",
        "unict_Carpenter_33",
    }
    assert set(intr["unict_Scooter mechanic_31"]) == {(1440, 1080), (1920, 1080)}
    cam = intr["unict_Bike mechanic_34"][(1440, 1080)]
    assert (cam.width, cam.height) == (1440, 1080)
    np.testing.assert_array_equal(
        cam.colmap_params,
        [641.6797178849386, 720.0, 540.0, 0.07091705016669456, -0.005081857490635613],
    )
    assert cam.camera == Camera("RADIAL_FISHEYE", 1440, 1080, cam.colmap_params)
    out = tmp_path / "intr.json"
    write_intrinsics(out, {s: list(r.values()) for s, r in intr.items()})
    assert load_intrinsics(out) == intr
    assert json.loads(out.read_text()) == json.loads((ego4d_dir / INTRINSICS).read_text())


@pytest.mark.parametrize(
    "key", ["(1920, 1080)", "1920x1080", "['1920', '1080']", " ('1920','1080') "]
)
def test_intrinsics_key_forms(tmp_path: Path, key: str) -> None:
    params = {"f": 1000.0, "cx": 960.0, "cy": 540.0, "k1": 0.1, "k2": 0.01}
    path = _write(tmp_path / "i.json", {"scan": {key: params}})
    assert load_intrinsics(path) == {
        "scan": {(1920, 1080): FisheyeIntrinsics(**params, width=1920, height=1080)}
    }


def test_intrinsics_bad(tmp_path: Path) -> None:
    params = {"f": 1000.0, "cx": 960.0, "cy": 540.0, "k1": 0.1, "k2": 0.01}
    with pytest.raises(InputError, match="resolution"):
        load_intrinsics(_write(tmp_path / "a.json", {"scan": {"big": params}}))
    with pytest.raises(InputError, match=r"\.f.*positive"):
        load_intrinsics(_write(tmp_path / "b.json", {"scan": {"(2, 2)": {**params, "f": 0}}}))
    with pytest.raises(InputError, match="k2"):
        params.pop("k2")
        load_intrinsics(_write(tmp_path / "c.json", {"scan": {"(2, 2)": params}}))


def test_renderings(ego4d_dir: Path, tmp_path: Path) -> None:
    rows = load_renderings(ego4d_dir / RENDERINGS)
    assert len(rows) == 35
    name, centre = rows[0]
    assert name == "geo_0.jpg"
    np.testing.assert_array_equal(
        centre, [-3.0811916408087128, 2.143785600945426, 2.035484279353679]
    )
    assert rows[-1][0] == "geo_34.jpg"
    out = tmp_path / "r.txt"
    write_renderings(out, rows)
    back = load_renderings(out)
    assert [n for n, _ in back] == [n for n, _ in rows]
    np.testing.assert_array_equal(np.stack([c for _, c in back]), np.stack([c for _, c in rows]))
    with pytest.raises(InputError):
        write_renderings(tmp_path / "s.txt", [("a b.jpg", np.zeros(3))])


@pytest.mark.parametrize(
    "bad", ["geo_x.jpg 1.0 2.0", "geo_x.jpg 1.0 two 3.0", "geo_x.jpg 1 2 nan", "geo_0.jpg 1 2 3"]
)
def test_renderings_malformed_line(ego4d_dir: Path, tmp_path: Path, bad: str) -> None:
    lines = (ego4d_dir / RENDERINGS).read_text().splitlines()
    lines.insert(2, bad)
    path = tmp_path / "r.txt"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="r.txt: line 3"):
        load_renderings(path)


def test_writers_refuse_inconsistent_records(ego4d_dir: Path, tmp_path: Path) -> None:
    vq3d = load_vq3d(ego4d_dir / VQ3D)
    a, b = vq3d.queries[0], vq3d.queries[1]  # same clip
    moved = VQ3DQuery(b.key, b.video_uid, "another scan", b.object_title, b.box1, b.box2)
    with pytest.raises(InputError, match="scan_uid"):
        write_vq3d(tmp_path / "x.json", [a, moved], split="val")
    vq2d = load_vq2d(ego4d_dir / VQ2D)
    with pytest.raises(InputError, match="ClipInfo"):
        write_vq2d(tmp_path / "y.json", vq2d.queries, {}, split="val")
    with pytest.raises(InputError, match="both 3D boxes"):
        VQ3DQuery(a.key, a.video_uid, a.scan_uid, a.object_title, a.box1, None)
    assert not (tmp_path / "x.json").exists() and not (tmp_path / "y.json").exists()
