"""The checks of egoloc.data.validate on a prepared fake download, each message; infer.py on the
prepared dataset up to the first stage that needs real content; train.py's checks."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from egoloc.data.ego4d.mapping import link_vq3d_to_vq2d, load_mapping
from egoloc.data.ego4d.vq2d import load_vq2d
from egoloc.data.ego4d.vq3d import load_vq3d
from egoloc.data.manifest import Manifest
from egoloc.data.validate import validate_dataset
from egoloc.errors import InputError
from egoloc.prepare.command import PrepareOptions, prepare

from .conftest import CLIP_A1, CLIP_B1

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def dataset(download, tmp_path) -> Path:
    out = tmp_path / "ds"
    opts = PrepareOptions(download.root, "val", out, egoloc_data=download.egoloc, progress=False)
    assert prepare(opts).ok
    return out


def first_query(out: Path, clip: str):
    return load_vq2d(out / "vq2d.json").by_clip(clip)[0]


def test_a_ready_dataset_passes(dataset):
    report = validate_dataset(Manifest.load(dataset))
    assert report.ok and report.usable() == (15, 15) and report.usable("vq3d") == (8, 8)
    assert report.table().splitlines()[0].split() == [
        "clip",
        "video",
        "frames",
        "size",
        "VQ2D",
        "VQ3D",
        "problems",
    ]  # noqa: E501


def test_missing_visual_crop_frame_names_the_pattern_and_the_file(dataset):
    q = first_query(dataset, CLIP_A1)
    missing = dataset / "frames" / CLIP_A1 / f"color_{q.visual_crop.frame_number:07d}.jpg"
    missing.unlink()
    report = validate_dataset(Manifest.load(dataset))
    (problem,) = report.all_problems()
    assert str(missing) in problem and "the visual crop of" in problem
    assert "pattern {clip_uid}/color_{frame_number:07d}.jpg" in problem
    with pytest.raises(InputError, match="1 problems, the first: clip " + CLIP_A1):
        report.refuse("infer.py")


def test_no_frames_and_frames_short_of_the_annotations(dataset):
    for f in (dataset / "frames" / CLIP_B1).glob("*.jpg"):
        f.unlink()
    last = max(int(f.stem[6:]) for f in (dataset / "frames" / CLIP_A1).glob("*.jpg"))
    needed = max(
        n
        for q in load_vq2d(dataset / "vq2d.json").by_clip(CLIP_A1)
        for n in (
            q.query_frame,
            q.visual_crop.frame_number,
            *(b.frame_number for b in q.response_track),
        )
    )  # noqa: E501
    for k in range(needed, last + 1):
        (dataset / "frames" / CLIP_A1 / f"color_{k:07d}.jpg").unlink()
    problems = validate_dataset(Manifest.load(dataset)).all_problems()
    assert any(p.startswith(f"clip {CLIP_B1}: no frames: expected ") for p in problems)
    assert any(
        f"its frames end at {needed - 1} but its annotations reach frame {needed}" in p
        for p in problems
    )  # noqa: E501


def test_frame_size_of_another_shape(dataset):
    q = first_query(dataset, CLIP_A1)
    path = dataset / "frames" / CLIP_A1 / f"color_{q.visual_crop.frame_number:07d}.jpg"
    cv2.imwrite(str(path), np.zeros((50, 100, 3), np.uint8))
    (problem,) = validate_dataset(Manifest.load(dataset)).all_problems()
    assert f"{path} is 100x50: expected the annotations' 1440x1080 or that shape scaled" in problem


def test_titles_of_linked_queries_must_agree(dataset):
    data = json.loads((dataset / "vq3d.json").read_text())
    clip = next(c for v in data["videos"] for c in v["clips"] if c["clip_uid"] == CLIP_B1)
    qset = next(a for a in clip["annotations"] if a)["query_sets"]
    key, q = next((k, q) for k, q in qset.items() if q)
    q["object_title"] = "a different object"
    (dataset / "vq3d.json").write_text(json.dumps(data))
    (problem,) = validate_dataset(Manifest.load(dataset)).all_problems()
    assert "title 'a different object', expected the object_title of its mapped VQ2D" in problem
    with pytest.raises(InputError, match="different releases"):
        link_vq3d_to_vq2d(
            load_vq3d(dataset / "vq3d.json"),
            load_vq2d(dataset / "vq2d.json"),
            load_mapping(dataset / "mapping.json"),
        )  # noqa: E501


def test_mapping_entry_missing_and_renderings(dataset):
    data = json.loads((dataset / "mapping.json").read_text())
    for clips in data.values():
        clips.pop(CLIP_B1, None)
    (dataset / "mapping.json").write_text(json.dumps(data))
    listing = (dataset / "scans" / "unict_3dscan_001" / "geo.txt").read_text().split()
    (dataset / "scans" / "unict_3dscan_001" / listing[0]).unlink()
    report = validate_dataset(Manifest.load(dataset))
    (problem,) = report.all_problems()
    assert (
        problem.startswith(f"clip {CLIP_B1}: clip {CLIP_B1} annotation 0 query set")
        and "no entry in the mapping" in problem
    )  # noqa: E501
    gone = dataset / "scans" / "unict_3dscan_001" / listing[0]
    expected = f"scan 'unict_Scooter mechanic_31': 1 of 35 rendering images missing ({gone})"
    assert report.warnings == [expected]


def _infer():
    spec = importlib.util.spec_from_file_location("infer", REPO / "infer.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["infer"] = module
    spec.loader.exec_module(module)
    return module


def test_the_checks_and_the_pipeline_share_one_load_of_the_files(dataset, monkeypatch):
    import egoloc.data.annotations as annotations
    from egoloc.pipeline import Dataset

    manifest = Manifest.load(dataset)
    files = annotations.load_annotations(manifest)
    assert files.vq3d is not None and files.mapping and files.vq3d_path == manifest.vq3d

    def refuse(path, *args, **kwargs):
        raise AssertionError(f"{path} read again")

    for name in ("load_vq2d", "load_vq3d", "load_mapping"):
        monkeypatch.setattr(annotations, name, refuse)
    assert validate_dataset(manifest, annotations=files).ok
    loaded = Dataset.from_manifest(manifest, annotations=files)
    assert loaded.vq2d is files.vq2d and loaded.vq3d is files.vq3d
    with pytest.raises(AssertionError, match="read again"):  # without them, it loads
        validate_dataset(manifest)


@pytest.mark.slow
def test_infer_on_the_prepared_dataset(dataset, tmp_path, monkeypatch):
    import egoloc.data.annotations as annotations

    infer = _infer()
    loads = []
    load_vq2d = annotations.load_vq2d
    monkeypatch.setattr(annotations, "load_vq2d", lambda p: loads.append(p) or load_vq2d(p))
    summary = infer.main(data=dataset, out=tmp_path / "run", report=False)
    assert len(loads) == 1  # the dataset checks and the pipeline read the files once
    # the frames are block codes, not a scene: the pose stage is the first that needs content
    assert set(summary["failed_clips"]) == {
        CLIP_A1,
        CLIP_B1,
        "f9cbfb3a-d2e2-4f30-9c01-ee341b5e8887",
    }  # noqa: E501
    predictions = json.loads((tmp_path / "run" / "predictions.json").read_text())
    qsets = [
        q
        for v in predictions["videos"]
        for c in v["clips"]
        for a in c["annotations"]
        if a
        for q in a["query_sets"].values()
    ]  # noqa: E501
    assert len(qsets) == 8 and all(q.get("pred_3d_vec_world") is None for q in qsets)
    frame = dataset / "frames" / CLIP_B1 / "color_0000001.jpg"
    frame.unlink()
    with pytest.raises(InputError, match="passes the checks before infer.py"):
        infer.main(data=dataset, out=tmp_path / "run2", report=False)


def _train():
    spec = importlib.util.spec_from_file_location("train_script", REPO / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_train_refuses_a_split_without_frames_naming_the_file(dataset):
    from egoloc.models.datamodule import VQ2DDataModule

    train = _train()
    for f in (dataset / "frames").rglob("*.jpg"):
        f.unlink()
    with pytest.raises(InputError, match=r"pattern \{clip_uid\}/color_\{frame_number:07d\}\.jpg"):
        train.check_data(VQ2DDataModule(train=[str(dataset)]), ("train", "val"))


@pytest.mark.slow
def test_train_makes_a_missing_listed_world(tmp_path, monkeypatch):
    from egoloc.models.datamodule import VQ2DDataModule

    train = _train()
    monkeypatch.chdir(tmp_path)
    worlds = tmp_path / "worlds.yaml"
    worlds.write_text(
        "work/tiny:\n  seed: 3\n  settings: {scenes: 1, clips_per_scene: 1, frames: 12, "
        "queries_per_clip: 1, difficulty: easy, width: 64, height: 48, renderings_per_scan: 0}\n"
    )
    train.check_data(VQ2DDataModule(train=["work/tiny"]), ("train",), worlds)
    assert (tmp_path / "work" / "tiny" / "manifest.json").is_file()
