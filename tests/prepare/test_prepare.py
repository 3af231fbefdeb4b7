"""egoloc prepare-ego4d on a fake download of real clips (conftest.py): the frame mapping read
back frame by frame, both video layouts, adoption, resume after a kill, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import pytest

import egoloc.prepare.frames as frames_module
from egoloc.cli import main as egoloc_main
from egoloc.errors import InputError
from egoloc.prepare.command import Prepared, PrepareOptions, prepare
from egoloc.prepare.frames import ADOPT_LAYOUTS, FRAME_PATTERN, MARKER, PARTIAL

from .conftest import (
    CLIP_A1,
    CLIP_A2,
    CLIP_B1,
    SIZES,
    VIDEO_A,
    VIDEO_B,
    FakeDownload,
    build_download,
    draw_number,
    read_file_number,
    write_code_video,
)


def run(download: FakeDownload, out: Path, **options) -> Prepared:
    options.setdefault("egoloc_data", download.egoloc.parent)
    return prepare(
        PrepareOptions(ego4d=download.root, split="val", out=out, progress=False, **options)
    )


def assert_mapping(download: FakeDownload, out: Path, clips=None) -> None:
    """Every clip frame k on disk shows video frame video_start_frame + 6 k, and the clip has
    exactly its frames."""
    for uid, clip in download.clips.items():
        if clips is not None and uid not in clips:
            continue
        files = sorted((out / "frames" / uid).glob("*.jpg"))
        assert [f.name for f in files] == [f"color_{k:07d}.jpg" for k in range(clip.length)]
        shown = [read_file_number(f) for f in files]
        assert shown == [clip.start + 6 * k for k in range(clip.length)], uid


def test_full_scale_videos_frame_by_frame(download, tmp_path):
    result = run(download, tmp_path / "ds")
    assert result.ok and not result.failed and not result.notes
    assert_mapping(download, tmp_path / "ds")
    outcomes = {o.clip_uid: o for o in result.outcomes}
    assert {o.kind for o in outcomes.values()} == {"full_scale"}
    assert outcomes[CLIP_A1].size == SIZES[VIDEO_A] and outcomes[CLIP_B1].size == SIZES[VIDEO_B]
    second = download.clips[CLIP_A2]  # starts at video frame 243: decoding began at a key frame
    assert outcomes[CLIP_A2].decoded < second.start + 6 * (second.length - 1) + 1
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert manifest["frames"] == {"root": "frames", "pattern": FRAME_PATTERN}
    assert manifest["vq3d"] == "vq3d.json" and manifest["mapping"] == "mapping.json"
    assert list(manifest["renderings"]) == ["unict_Scooter mechanic_31"]
    assert result.report.usable("vq3d") == (8, 8)


def test_clip_files_frame_by_frame(tmp_path, ego4d_dir):
    download = build_download(tmp_path, ego4d_dir, full_scale=False, clips=True)
    result = run(download, tmp_path / "ds", workers=2)
    assert result.ok, result.failed
    assert {o.kind for o in result.outcomes} == {"clips"}
    assert_mapping(download, tmp_path / "ds")


@pytest.mark.parametrize("layout", sorted(ADOPT_LAYOUTS))
def test_adopted_frames_by_their_explicit_numbering(download, tmp_path, layout):
    pattern, offset = ADOPT_LAYOUTS[layout]
    source = tmp_path / "extracted"
    for uid, clip in download.clips.items():
        for k in range(clip.length):  # each file shows the clip frame it is
            path = source / pattern.format(clip_uid=uid, frame_number=k + offset)
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), draw_number(k, *SIZES[clip.video_uid]))
    result = run(download, tmp_path / "ds", adopt=source, adopt_layout=layout)
    assert result.ok, result.failed
    for uid, clip in download.clips.items():
        files = sorted((tmp_path / "ds" / "frames" / uid).glob("*.jpg"))
        assert [read_file_number(f) for f in files] == list(range(clip.length))


def test_adoption_never_guesses_the_numbering(download, tmp_path):
    source = tmp_path / "extracted"
    (source / CLIP_A1).mkdir(parents=True)
    with pytest.raises(InputError, match="never guessed"):
        run(download, tmp_path / "ds", adopt=source)
    # 0-based files declared 1-based: the clip is refused, naming the file below the offset
    cv2.imwrite(str(source / CLIP_A1 / "frame_0000000.jpg"), draw_number(0, 96, 72))
    result = run(download, tmp_path / "ds", adopt=source, adopt_layout="ego4d-vq2d")
    message = result.failed[CLIP_A1]
    assert "frame_0000000.jpg" in message and "no file numbered below 1" in message
    assert "\n" not in message and not (tmp_path / "ds" / "frames" / CLIP_A1).exists()


def test_resume_after_a_kill(download, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    written = []
    real_write = frames_module._write_jpeg

    def killed_after_five(path, image):
        written.append(path)
        if len(written) == 5:
            raise KeyboardInterrupt
        real_write(path, image)

    monkeypatch.setattr(frames_module, "_write_jpeg", killed_after_five)
    with pytest.raises(KeyboardInterrupt):
        run(download, out)
    killed = written[0].parent.name
    assert not (out / "frames" / killed).exists()  # only its partial folder, never in place
    assert (out / "frames" / PARTIAL / killed).is_dir()
    monkeypatch.undo()
    result = run(download, out)
    assert result.ok and not any(o.skipped for o in result.outcomes)
    assert not any((out / "frames" / PARTIAL).iterdir())
    assert_mapping(download, out)
    again = run(download, out)
    assert all(o.skipped for o in again.outcomes)
    (out / "frames" / CLIP_B1 / MARKER).unlink()  # renamed into place, killed before its marker
    third = run(download, out)
    redone = {o.clip_uid for o in third.outcomes if not o.skipped}
    assert redone == {CLIP_B1} and third.ok
    assert_mapping(download, out)


def test_missing_video_fails_its_clips_only(download, tmp_path):
    download.video(VIDEO_B).unlink()
    result = run(download, tmp_path / "ds")
    message = result.failed[CLIP_B1]
    assert str(download.video(VIDEO_B)) in message and "expected the video of clip" in message
    assert "\n" not in message and set(result.failed) == {CLIP_B1}
    assert result.ready == sorted([CLIP_A1, CLIP_A2]) and not result.ok
    vq2d = json.loads((tmp_path / "ds" / "vq2d.json").read_text())
    assert {c["clip_uid"] for v in vq2d["videos"] for c in v["clips"]} == {CLIP_A1, CLIP_A2}
    assert_mapping(download, tmp_path / "ds", {CLIP_A1, CLIP_A2})


def test_truncated_video(download, tmp_path):
    path = download.video(VIDEO_A)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    result = run(download, tmp_path / "ds")
    assert set(result.failed) == {CLIP_A1, CLIP_A2}
    for uid in (CLIP_A1, CLIP_A2):
        assert str(path) in result.failed[uid] and "\n" not in result.failed[uid]
        assert not (tmp_path / "ds" / "frames" / uid).exists()
    assert result.ready == [CLIP_B1]


def test_video_shorter_than_its_clip(download, tmp_path):
    clip = download.clips[CLIP_B1]
    write_code_video(download.video(VIDEO_B), 0, clip.start + 6 * clip.length - 30, (96, 54))
    result = run(download, tmp_path / "ds")
    message = result.failed[CLIP_B1]
    assert f"expected at least {clip.start + 6 * (clip.length - 1) + 1} frames" in message
    assert "5 of the clip's 18 frames are past its end" in message
    assert not (tmp_path / "ds" / "frames" / CLIP_B1 / MARKER).exists()


def test_annotation_file_of_another_split(download, tmp_path):
    data = download.vq2d()
    for video in data["videos"]:
        video["split"] = "train"
    download.write_vq2d(data)
    with pytest.raises(InputError, match=r"vq_val.json: videos\[\]\.split: expected \"val\""):
        run(download, tmp_path / "ds")


def test_nan_in_a_field_the_loader_does_not_read_is_named_not_copied(download, tmp_path):
    """Found by benchmarks/faults.py: the loader skips a "description", the copy written of it
    ended in "Out of range float values are not JSON compliant"."""
    data = download.vq2d()
    data["videos"][0]["clips"][0]["description"] = float("nan")
    download.write_vq2d(data)
    with pytest.raises(
        InputError, match=r"vq_val.json: videos\[0\]\.clips\[0\]\.description: expected a finite"
    ):
        run(download, tmp_path / "ds")


def test_a_malformed_mapping_is_refused_naming_it(download, tmp_path):
    """Found by benchmarks/faults.py: a clip entry of the wrong type was an AttributeError."""
    path = download.egoloc / "metadata" / "mapping_vq2d_to_vq3d_queries_annotations_val.json"
    mapping = json.loads(path.read_text())
    video = next(iter(mapping))
    mapping[video][next(iter(mapping[video]))] = 7
    path.write_text(json.dumps(mapping))
    with pytest.raises(InputError, match=rf"{path.name}: .*expected an object keyed by annotation"):
        run(download, tmp_path / "ds")


def test_clip_uid_absent_from_the_download(download, tmp_path):
    result = run(download, tmp_path / "ds", clips=(CLIP_A1, "00000000-0000-0000-0000-000000000000"))
    assert (
        "expected a clip of this file (--clips)"
        in result.failed["00000000-0000-0000-0000-000000000000"]
    )  # noqa: E501
    assert result.ready == [CLIP_A1]


def test_box_off_the_frame_mapping(download, tmp_path):
    data = download.vq2d()
    clip = next(c for v in data["videos"] for c in v["clips"] if c["clip_uid"] == CLIP_A1)
    clip["annotations"][0]["query_sets"]["1"]["visual_crop"]["video_frame_number"] += 1
    download.write_vq2d(data)
    result = run(download, tmp_path / "ds")
    assert (
        "video_frame_number: expected video_start_frame + 6 x frame_number"
        in result.failed[CLIP_A1]
    )  # noqa: E501
    assert set(result.ready) == {CLIP_A2, CLIP_B1}


def test_rendering_folder_without_its_list(download, tmp_path):
    listing = download.egoloc / "geo_register" / "unict_3dscan_001" / "geo.txt"
    listing.unlink()
    result = run(download, tmp_path / "ds")
    assert any(str(listing) in n and "expected the 'name X Y Z' list" in n for n in result.notes)
    assert result.ready == sorted(download.clips) and not result.ok
    assert result.manifest.renderings == {}
    assert "no reference renderings" in result.report.warnings[0]


def test_without_side_files_a_vq2d_dataset_and_what_vq3d_needs(download, tmp_path, capsys):
    code = egoloc_main(
        [
            "prepare-ego4d",
            "--ego4d",
            str(download.root),
            "--split",
            "val",
            "--out",
            str(tmp_path / "ds"),
            "--no-progress",
        ]  # noqa: E501
    )
    printed = capsys.readouterr().out
    assert code == 1
    for name in ("the VQ3D-to-VQ2D mapping", "the per-scan intrinsics", "the reference renderings"):
        assert f"VQ3D needs {name}: not found" in printed
    assert (
        "github.com/Wayne-Mai/EgoLoc" in printed and "github.com/EGO4D/episodic-memory" in printed
    )
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert manifest["mapping"] is None and manifest["vq2d"] == "vq2d.json"


def test_the_command_prints_the_table(download, tmp_path, capsys):
    data = download.vq2d()  # a clip without a clip_uid, as the real training files have
    data["videos"][0]["clips"].append({**data["videos"][0]["clips"][0], "clip_uid": None})
    download.write_vq2d(data)
    argv = ["prepare-ego4d", "--ego4d", str(download.root), "--split", "val"]
    argv += ["--out", str(tmp_path / "ds"), "--egoloc-data", str(download.egoloc), "--no-progress"]
    assert egoloc_main(argv) == 0
    printed = capsys.readouterr().out
    print(printed)
    assert "3 clips; VQ2D queries usable: 15 of 15; VQ3D queries usable: 8 of 8" in printed
    assert "1 clips without a clip_uid skipped" in printed


def test_train_split_needs_no_side_files(download, tmp_path):
    data = download.vq2d()
    for video in data["videos"]:
        video["split"] = "train"
    (download.annotations / "vq_train.json").write_text(json.dumps(data))
    result = prepare(
        PrepareOptions(download.root, "train", tmp_path / "ds", frames="annotated", progress=False)
    )
    assert result.ok and result.manifest.vq3d is None and result.manifest.mapping is None
    counts = {
        uid: len(list((tmp_path / "ds" / "frames" / uid).glob("*.jpg"))) for uid in download.clips
    }  # noqa: E501
    assert all(counts[uid] < clip.length for uid, clip in download.clips.items())
    assert result.report.usable() == (15, 15)


def make_test_split(download: FakeDownload) -> None:
    """The fake download's files as a test split: no tracks nor titles, a template of empty
    query sets."""
    data = download.vq2d()
    for video in data["videos"]:
        video["split"] = "test"
        for clip in video["clips"]:
            for annotation in clip["annotations"]:
                for q in annotation.get("query_sets", {}).values():
                    q.pop("response_track", None), q.pop("object_title", None)
    (download.annotations / "vq_test_unannotated.json").write_text(json.dumps(data))
    vq3d = json.loads((download.annotations / "vq3d_val.json").read_text())
    for video in vq3d["videos"]:
        video["split"] = "test"
        for clip in video["clips"]:
            for annotation in clip["annotations"]:
                if annotation:
                    annotation["query_sets"] = {k: {} for k in annotation["query_sets"]}
    (download.egoloc / "metadata" / "vq3d_test_unannotated_template.json").write_text(
        json.dumps(vq3d)
    )  # noqa: E501
    metadata = download.egoloc / "metadata"
    shutil.copy(
        metadata / "mapping_vq2d_to_vq3d_queries_annotations_val.json",
        metadata / "mapping_vq2d_to_vq3d_queries_annotations_test.json",
    )


def test_test_split_is_one_dataset_with_its_template(download, tmp_path):
    make_test_split(download)
    result = prepare(
        PrepareOptions(
            download.root, "test", tmp_path / "ds", egoloc_data=download.egoloc, progress=False
        )  # noqa: E501
    )
    assert result.ok, (result.failed, result.notes)
    assert result.manifest.template == tmp_path / "ds" / "vq3d_template.json"
    assert result.manifest.vq3d is None and result.report.usable("vq3d") == (8, 8)
