"""The Rerun recording (``--rerun FILE.rrd``): written from hand-built inputs and read back with
Rerun's own reader, its failures told before the long work, and infer.py end to end (slow)."""

from __future__ import annotations

import re
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.consensus import Hypothesis
from egoloc.geometry.localize import to_camera_frame
from egoloc.geometry.pose import look_at
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.report.recording import (
    INSTALL,
    ClipView,
    QueryView,
    check_recording_target,
    write_recording,
)
from egoloc.retrieval.peaks import PeakConfig
from egoloc.retrieval.result import QueryResponse
from egoloc.stages.consensus import ClipDecision, LiftedCandidates
from egoloc.vq3d import QueryLocation

pytest.importorskip("rerun", reason="rerun-sdk (the test extra) reads the recordings back")

N = 12  # frames of the hand-built clip
TARGET = np.array([0.5, 0.2, 3.0])  # the object, world frame


def _images(seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (64, 96, 3), dtype=np.uint8) for _ in range(N)]


def _poses(exact_poses) -> ClipPoses:
    """A camera sliding 1.1 m sideways past points 2-5 m ahead, every frame posed exactly."""
    camera = Camera.pinhole(80.0, 80.0, 48.0, 32.0, 96, 64)
    eyes = np.stack([np.linspace(0, 1.1, N), np.zeros(N), np.zeros(N)], 1)
    T = look_at(eyes, eyes + [0.0, 0.0, 1.0], np.array([0.0, -1.0, 0.0]))
    points = np.random.default_rng(1).uniform([-2, -1, 2], [3, 1, 5], (200, 3))
    return exact_poses(T, points, camera, inliers=0)


def _response(poses: ClipPoses) -> QueryResponse:
    """The object's box (and a worse second candidate) in frames 0-10, scoring high from 5 on;
    its query frame is 11."""
    assert poses.camera is not None
    centres = poses.camera.project(to_camera_frame(TARGET, poses.T_world_cam[: N - 1]))
    boxes = np.concatenate([centres - 4, centres + 4], 1)
    scores = np.r_[np.full(5, 0.05), np.full(6, 0.8)].astype(np.float32)
    candidates = np.stack([boxes, boxes + 20], axis=1)
    response = QueryResponse(
        "c1", 0, "1", N - 1, np.arange(N - 1), scores, boxes,
        candidate_boxes=candidates, candidate_scores=np.stack([scores, scores / 2], 1),
    )  # fmt: skip
    return response.select(PeakConfig(strategy="peak_window", window_ratio=0.8))


def _decision(response: QueryResponse) -> ClipDecision:
    lifted = LiftedCandidates(
        points=np.stack([TARGET, TARGET + 0.01, TARGET + [2.0, 0, 0]]),
        scores=np.array([0.8, 0.8, 0.3]),
        frames=np.array([6, 7, 3]),
        boxes=np.zeros((3, 4)),
        depths=np.full(3, 3.0),
        sigmas=np.full(3, 0.15),
        considered=3,
        no_pose=0,
        no_depth=0,
    )
    # the object's place seen in frames 6 and 7 (chosen), a look-alike 2 m away in frame 3
    hypotheses = [
        Hypothesis(TARGET, np.array([0, 1]), np.array([6, 7]), np.array([0.8, 0.8]), 1.6, 0.1, 0.8),
        Hypothesis(TARGET + [2, 0, 0], np.array([2]), np.array([3]), np.array([0.3]), 0.3, 0, 0.3),
    ]  # fmt: skip
    return ClipDecision(response, hypotheses, 0, None, lifted)


def _read_back(path: Path) -> tuple[set[str], dict[str, set[int]], list[str]]:
    """``(static entities, {entity: frames on the "frame" line}, text log lines)`` of a
    recording, read with Rerun's own reader."""
    static, frames, texts, _ = _read_columns(path)
    return static, frames, texts


def _read_columns(
    path: Path,
) -> tuple[set[str], dict[str, set[int]], list[str], dict[tuple[str, int], set[str]]]:
    """:func:`_read_back` and the components logged per ``(entity, frame)``."""
    from rerun.chunk import RrdReader

    static: set[str] = set()
    frames: dict[str, set[int]] = defaultdict(set)
    columns: dict[tuple[str, int], set[str]] = defaultdict(set)
    texts: list[str] = []
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        parts = {n for n in batch.schema.names if ":" in n}
        if chunk.is_static:
            static.add(chunk.entity_path)
        else:
            assert "frame" in chunk.timeline_names and "time" in chunk.timeline_names
            for frame in batch.column("frame").to_pylist():
                frames[chunk.entity_path].add(frame)
                columns[chunk.entity_path, frame] |= parts
        if "TextLog:text" in batch.schema.names:
            texts += [t for row in batch.column("TextLog:text").to_pylist() for t in row]
    return static, frames, texts, columns


def test_a_posed_clip_is_recorded_with_its_scene_boxes_scores_and_answer(tmp_path, exact_poses):
    images, poses = _images(), _poses(exact_poses)
    response = _response(poses)
    poses = poses.unpose(np.arange(N) == 3)  # one frame the mapper did not register
    selected = {s.frame for s in response.selected}
    assert selected == set(range(5, 11))
    location = QueryLocation(TARGET, None, poses.T_world_cam[N - 1], "metres", frames=(5, 6))
    query = QueryView("query_0_1", response, location, _decision(response), TARGET + 0.1, "mug")
    clip = ClipView("c1", range(N), images.__getitem__, poses, [query])
    path = write_recording(tmp_path / "run.rrd", [clip], progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]  # no temporary left

    static, frames, texts, columns = _read_columns(path)
    world, q = "/clips/c1/world", "/clips/c1/world/query_0_1"
    assert {f"{world}/points", f"{world}/camera_path"} <= static
    assert {f"{q}/{part}" for part in ("answer", "vector", "truth", "error", "clusters")} <= static
    assert f"{q}/lifted" in static
    assert frames[f"{world}/camera/image"] == set(range(N))
    assert frames[f"{world}/camera"] == set(range(N))
    pose = {"Transform3D:translation", "Transform3D:mat3x3", "Pinhole:image_from_camera"}
    assert all(pose <= columns[f"{world}/camera", f] for f in range(N) if f != 3)
    assert columns[f"{world}/camera", 3] == {"Clear:is_recursive"}  # no stale pose at frame 3
    assert frames["/clips/c1/query_0_1/score"] == set(range(N - 1))
    assert frames["/clips/c1/query_0_1/selected"] == selected
    boxes = f"{world}/camera/image/query_0_1"
    assert frames[f"{boxes}/candidates"] == set(range(N - 1)) | {N - 1}  # cleared at frame 11
    assert frames[f"{boxes}/chosen"] == selected | {N - 1}
    assert texts == []  # nothing missing


def test_the_recorded_values_are_the_inputs_scaled_to_the_recorded_image(tmp_path, exact_poses):
    """Frames wider than ``max_side`` are shrunk, and their pinhole and boxes with them."""
    from rerun.chunk import RrdReader

    poses = _poses(exact_poses)
    big = [np.kron(im, np.ones((4, 4, 1), np.uint8)) for im in _images()]  # 384 x 256
    poses.camera = poses.camera.scaled(384, 256)
    response = _response(poses)
    clip = ClipView("c1", range(N), big.__getitem__, poses, [QueryView("q", response)])
    path = write_recording(tmp_path / "run.rrd", [clip], max_side=96, progress=False)
    got = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for column in ("Pinhole:resolution", "Pinhole:image_from_camera", "Boxes2D:centers"):
            if column in batch.schema.names and chunk.entity_path.endswith(("camera", "chosen")):
                frames = batch.column("frame").to_pylist()
                got[column] = dict(zip(frames, batch.column(column).to_pylist(), strict=True))
    assert got["Pinhole:resolution"][0] == [[96, 64]]
    K = np.array(got["Pinhole:image_from_camera"][0]).reshape(3, 3).T  # stored column-major
    np.testing.assert_allclose(K, [[80, 0, 48], [0, 80, 32], [0, 0, 1]], atol=1e-4)
    chosen = response.selected[0]
    centre = (np.array(chosen.box[:2]) + chosen.box[2:]) / 2 / 4
    np.testing.assert_allclose(got["Boxes2D:centers"][chosen.frame][0], centre, atol=1e-3)


def test_a_clip_without_poses_or_answer_keeps_frames_and_scores_and_says_why(tmp_path, exact_poses):
    poses = ClipPoses.unposed(range(N), failure="the mapper registered no image")
    response = _response(_poses(exact_poses))
    location = QueryLocation(None, None, None, "reconstruction", reason="no reconstruction")
    clip = ClipView(
        "c2", range(N), _images().__getitem__, poses,
        [QueryView("query_0_1", response, location), QueryView("query_1_1", None)],
        failure="the mapper registered no image",
    )  # fmt: skip
    static, frames, texts = _read_back(write_recording(tmp_path / "x.rrd", [clip], progress=False))
    assert frames["/clips/c2/world/camera/image"] == set(range(N))
    assert frames["/clips/c2/query_0_1/score"] == set(range(N - 1))
    assert not any(p.endswith(("points", "answer", "camera_path")) for p in static)
    assert "/clips/c2/world/camera" not in frames  # no pose, no pinhole
    joined = "\n".join(texts)
    assert "no camera poses" in joined and "the mapper registered no image" in joined
    assert "query_0_1: no answer (no reconstruction)" in joined
    assert "query_1_1: no score signal" in joined


def test_a_failed_write_leaves_no_file_under_the_complete_name(tmp_path, exact_poses):
    images = _images()

    def read(frame: int) -> np.ndarray:
        if frame == 7:
            raise InputError(f"frame {frame}", None, "a readable frame")
        return images[frame]

    clip = ClipView("c1", range(N), read, _poses(exact_poses), [])
    with pytest.raises(InputError, match="frame 7"):
        write_recording(tmp_path / "run.rrd", [clip], progress=False)
    assert list(tmp_path.iterdir()) == []


def test_unwritable_targets_are_named_before_any_work(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match=r"file/x\.rrd: expected a writable path"):
        check_recording_target(tmp_path / "file" / "x.rrd")
    with pytest.raises(InputError, match="not a folder"):
        check_recording_target(tmp_path)
    assert check_recording_target(tmp_path / "new" / "x.rrd") == tmp_path / "new" / "x.rrd"
    assert list((tmp_path / "new").iterdir()) == []  # the probe is gone


def test_locate_records_its_answer_or_why_there_is_none(tmp_path, exact_poses):
    from egoloc.data.video import decode_video, write_video
    from egoloc.locate.answer import ModelInfo, assemble_answer
    from egoloc.locate.config import LocateConfig
    from egoloc.locate.run import _record

    video = write_video(_images(), tmp_path / "v.mp4", fps=5)
    clip = decode_video(video, tmp_path / "frames", progress=False)
    poses = _poses(exact_poses)
    info = ModelInfo(tmp_path / "m.pt", "ego4d", False)
    config = LocateConfig(progress=False)
    found = _response(poses)
    location = QueryLocation(TARGET, None, poses.T_world_cam[N - 1], "reconstruction")
    answer = assemble_answer(clip, poses, found, location, 11, 11, None, info, [], tmp_path)
    _record(str(tmp_path / "a.rrd"), answer, clip, poses, found, None, location, config)
    static, frames, texts = _read_back(tmp_path / "a.rrd")
    assert frames["/clips/video/world/camera/image"] == set(range(N))
    assert "/clips/video/world/query/answer" in static and answer.headline() in texts
    missed = found.select(PeakConfig(score_threshold=0.9))  # nothing scores that high
    answer = assemble_answer(clip, poses, missed, None, 11, 11, None, info, [], tmp_path)
    _record(str(tmp_path / "b.rrd"), answer, clip, poses, missed, None, None, config)
    static, frames, texts = _read_back(tmp_path / "b.rrd")
    assert not any(p.endswith("/answer") for p in static)
    assert frames["/clips/video/query/score"] == set(range(N - 1))
    assert f"query: no answer ({answer.reason})" in texts


def test_without_the_sdk_rerun_says_how_to_install_it_at_once(tmp_path, monkeypatch, capsys, infer):
    from egoloc.cli import main

    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    with pytest.raises(InputError, match=rf"--rerun: .*{re.escape(INSTALL)}"):
        check_recording_target(tmp_path / "x.rrd")
    out = tmp_path / "out"
    with pytest.raises(InputError, match=re.escape(INSTALL)):
        infer.main(out=out, rerun=tmp_path / "x.rrd")
    assert not out.exists()  # no world made
    # egoloc locate: before the video is even opened
    code = main(["locate", "--video", "none.mp4", "--query", "none.jpg", "--rerun", "x.rrd"])
    err = capsys.readouterr().err
    assert code == 2 and INSTALL in err and "none.mp4" not in err


@pytest.mark.slow
def test_infer_records_every_clip_and_query_of_the_run(tmp_path, infer_run):
    """The shared run of infer.py answered again from the command line (poses and scores from
    its caches), with a recording: every clip's frames, scene and query scores, and each
    answer beside its truth."""
    from egoloc.data.ego4d.vq2d import load_vq2d
    from egoloc.data.manifest import Manifest

    rrd = tmp_path / "rec" / "run.rrd"
    assert infer_run.cli("--report", "false", "--rerun", str(rrd)) == 0
    static, frames, _ = _read_back(rrd)
    manifest = Manifest.load(infer_run.out / "world")
    queries = Counter(key.clip_uid for key in load_vq2d(manifest.vq2d).by_key)
    clips = {p.split("/")[2] for p in static | set(frames) if p.startswith("/clips/")}
    assert clips == set(queries) and len(clips) == 2
    for clip in clips:
        camera = frames[f"/clips/{clip}/world/camera/image"]
        assert camera == set(manifest.frames.frame_numbers(clip))
        assert f"/clips/{clip}/world/points" in static and frames[f"/clips/{clip}/world/camera"]
        scores = {
            p for p in frames if p.startswith(f"/clips/{clip}/query_") and p.endswith("/score")
        }
        assert len(scores) == queries[clip]
    answers = {p for p in static if p.endswith("/answer")}
    assert {p.replace("/answer", "/truth") for p in answers} <= static  # registered: the truth
