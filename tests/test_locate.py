"""``egoloc locate``: words, confidence, parsing, bad inputs (fast) and one synthetic clip end to
end (slow)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from egoloc.cli import main
from egoloc.data.video import write_video
from egoloc.geometry.camera import Camera
from egoloc.locate.answer import (
    EXIT_BAD_INPUT,
    EXIT_NO_RECONSTRUCTION,
    LocateError,
    confidence,
    confidence_level,
    describe_direction,
    format_time,
    model_info,
)
from egoloc.locate.config import LocateConfig
from egoloc.locate.inputs import load_intrinsics, load_query_photo, parse_box, parse_time
from egoloc.locate.run import locate
from egoloc.utils.io import write_json

# ------------------------------------------------------------------------------ words


def test_direction_words_of_hand_picked_vectors():
    assert describe_direction([0, 0, 2], "metres") == "2.00 m straight ahead, at eye level"
    # 15.5 degrees left, 17.8 degrees down
    v = [-0.5, 0.6, 1.8]
    assert describe_direction(v, "metres") == "1.96 m ahead, slightly to your left, below eye level"
    assert describe_direction([1, 0, 1], "metres").startswith("1.41 m ahead and to your right")
    assert (
        describe_direction([1, 0, 0], "reconstruction") == "1.00 units to your right, at eye level"
    )
    assert describe_direction([-1, -0.5, -1], "metres").endswith(
        "behind you, to your left, above eye level"
    )
    assert describe_direction([0.05, 0, -1], "metres") == "1.00 m behind you, at eye level"
    assert describe_direction([0, -3, 0.1], "metres") == "3.00 m above you"
    assert describe_direction([0, 3, 0.1], "metres") == "3.00 m below you"


def test_direction_words_use_the_world_vertical():
    # a camera pitched 40 degrees down sees the object at its image centre: the object is
    # ahead and below eye level, not "at eye level"
    a = math.radians(40)
    up_cam = [0.0, -math.cos(a), -math.sin(a)]
    assert (
        describe_direction([0, 0, 1], "metres", up_cam) == "1.00 m straight ahead, below eye level"
    )
    # a camera rolled 90 degrees (phone held sideways, no rotation tag): camera +x is down
    rolled_up = [-1.0, 0.0, 0.0]
    assert describe_direction([0, -1, 1], "metres", rolled_up).startswith(
        "1.41 m ahead and to your"
    )


# ------------------------------------------------------------------------------ confidence


def test_confidence_known_answer():
    value, terms = confidence([0.8, 0.6], [200, 50], 100)
    assert terms == pytest.approx({"score": 0.7, "views": 0.875, "pose": 1.0})
    assert value == pytest.approx(0.6125)
    value, terms = confidence([0.9], [30], 20)  # one view on weak poses
    assert terms == pytest.approx({"score": 0.9, "views": 0.75, "pose": 0.25})
    assert value == pytest.approx(0.16875)
    assert confidence([], [], 100)[0] == 0.0


def test_confidence_levels():
    assert [confidence_level(v) for v in (0.0, 0.29, 0.3, 0.59, 0.6, 1.0)] == [
        "low", "low", "medium", "medium", "high", "high",
    ]  # fmt: skip


# ------------------------------------------------------------------------------ parsing


def test_times_and_boxes():
    assert parse_time("12.5") == 12.5 and parse_time("12s") == 12.0
    assert parse_time("1:05") == 65 and parse_time("1:02:03.5") == 3723.5
    assert format_time(75.44) == "1:15.4" and format_time(3725) == "1:02:05.0"
    np.testing.assert_array_equal(parse_box("1,2,30.5,40"), [1, 2, 30.5, 40])
    for bad in ("a,b,c,d", "1,2,3", "5,5,4,9", "1,2,3,nan"):
        with pytest.raises(LocateError, match="--query-box") as e:
            parse_box(bad)
        assert e.value.exit_code == EXIT_BAD_INPUT
    with pytest.raises(LocateError, match="not a time"):
        parse_time("noon")


# ------------------------------------------------------------------------------ query photo


def _textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _write(path, rgb):
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def test_query_photo_and_box(tmp_path):
    photo = _textured(60, 80)
    path = _write(tmp_path / "q.png", photo)
    np.testing.assert_array_equal(load_query_photo(path), photo)
    np.testing.assert_array_equal(load_query_photo(path, [10, 5, 50, 45.5]), photo[5:46, 10:50])
    # a box reaching outside is clipped to the photo
    assert load_query_photo(path, [-20, -20, 40, 30]).shape == (30, 40, 3)


@pytest.mark.parametrize(
    "make, box, match",
    [
        (lambda p: p, None, "does not exist"),
        (lambda p: p.write_text("not an image") and p, None, "not an image I can read"),
        (lambda p: _write(p, _textured(10, 80)), None, "only 80x10 pixels"),
        (lambda p: _write(p, np.full((60, 80, 3), 128, np.uint8)), None, "blank"),
        (lambda p: _write(p, _textured(60, 80)), [100, 100, 200, 200], "outside"),
        (lambda p: _write(p, _textured(60, 80)), [0, 0, 10, 60], "box in the photo is only"),
    ],
)
def test_bad_query_photos(tmp_path, make, box, match):
    path = make(tmp_path / "q.jpg")
    with pytest.raises(LocateError, match=match) as e:
        load_query_photo(path, box)
    assert e.value.exit_code == EXIT_BAD_INPUT and e.value.advice


def test_intrinsics_file(tmp_path):
    cam = Camera.radial_fisheye(400.0, 320.0, 240.0, 0.05, 0.0, 640, 480)
    write_json(tmp_path / "cam.json", cam.to_dict())
    assert load_intrinsics(tmp_path / "cam.json", 640, 480) == cam
    half = load_intrinsics(tmp_path / "cam.json", 320, 240)
    np.testing.assert_allclose(half.params, [200.0, 160.0, 120.0, 0.05, 0.0])
    with pytest.raises(LocateError, match="frames are 240x320") as e:
        load_intrinsics(tmp_path / "cam.json", 240, 320)  # a portrait video
    assert e.value.exit_code == EXIT_BAD_INPUT
    write_json(tmp_path / "bad.json", {"model": "PINHOLE", "width": 640})
    with pytest.raises(LocateError, match="not a camera I can read"):
        load_intrinsics(tmp_path / "bad.json", 640, 480)


def test_model_info_tells_a_synthetic_model_from_others(tmp_path):
    import torch

    cases = {
        "rec.pt": ({"egoloc": {"trained_on": "synthetic-0-medium"}}, True),
        "ego.pt": ({"egoloc": {"trained_on": ["synthetic-0-medium", "ego4d-vq2d-train"]}}, False),
        "asset.pt": (
            {"hyper_parameters": {"detector": {"weights": "asset:detector_synthetic.pt"}}},
            True,
        ),
        "coco.pt": ({"hyper_parameters": {"detector": {"weights": "coco"}}}, False),
    }
    for name, (data, synthetic) in cases.items():
        torch.save(data, tmp_path / name)
        info = model_info(tmp_path / name)
        assert info.synthetic_only is synthetic, name
        assert (info.warning() is not None) is synthetic
    assert model_info(tmp_path / "ego.pt").trained_on == "synthetic-0-medium, ego4d-vq2d-train"
    assert model_info(tmp_path / "coco.pt").trained_on.startswith("unknown")
    assert "train.py on Ego4D VQ2D" in model_info(tmp_path / "rec.pt").warning()


# ------------------------------------------------------------------------------ bad input, CLI


@pytest.fixture
def photo(tmp_path):
    return _write(tmp_path / "keys.png", _textured(64, 64))


def _run(capsys, *args):
    code = main(["locate", *map(str, args)])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def test_cli_not_a_video(tmp_path, photo, capsys):
    bad = tmp_path / "holiday.mp4"
    bad.write_bytes(b"\x00\x01garbage" * 100)
    code, err = _run(capsys, "--video", bad, "--query", photo, "--out", tmp_path / "o")
    assert code == EXIT_BAD_INPUT
    assert "holiday.mp4 is not a video I can read" in err and "What to try" in err


def test_cli_missing_video_and_unreadable_photo(tmp_path, photo, capsys):
    code, err = _run(capsys, "--video", tmp_path / "nope.mp4", "--query", photo)
    assert code == EXIT_BAD_INPUT and "does not exist" in err
    broken = tmp_path / "keys.jpg"
    broken.write_bytes(b"\xff\xd8 not really a jpeg")
    code, err = _run(capsys, "--video", tmp_path / "nope.mp4", "--query", broken)
    assert code == EXIT_BAD_INPUT and "not an image I can read" in err


def test_cli_tiny_photo_and_bad_box(tmp_path, capsys):
    tiny = _write(tmp_path / "tiny.png", _textured(10, 10))
    code, err = _run(capsys, "--video", tmp_path / "v.mp4", "--query", tiny)
    assert code == EXIT_BAD_INPUT and "too small" in err
    big = _write(tmp_path / "big.png", _textured(64, 64))
    code, err = _run(capsys, "--video", tmp_path / "v.mp4", "--query", big, "--query-box", "1,2")
    assert code == EXIT_BAD_INPUT and "--query-box" in err


def test_cli_video_too_short(tmp_path, photo, capsys):
    video = write_video([_textured(64, 96, i) for i in range(10)], tmp_path / "short.mp4", fps=5)
    code, err = _run(capsys, "--video", video, "--query", photo, "--out", tmp_path / "o")
    assert code == EXIT_NO_RECONSTRUCTION
    assert "too short" in err and "10 frames" in err and "Record a longer video" in err


def test_cli_video_too_dark(tmp_path, photo, capsys):
    frames = [(_textured(64, 96, i) // 25).astype(np.uint8) for i in range(20)]
    video = write_video(frames, tmp_path / "night.mp4", fps=5)
    code, err = _run(capsys, "--video", video, "--query", photo, "--out", tmp_path / "o")
    assert code == EXIT_NO_RECONSTRUCTION and "too dark" in err and "lights" in err


def test_at_and_at_frame_exclude_each_other(tmp_path, photo):
    with pytest.raises(LocateError, match="Both --at and --at-frame"):
        locate(tmp_path / "v.mp4", photo, tmp_path / "o", at_seconds=1.0, at_frame=3)


def test_query_time_outside_the_video(tmp_path, photo):
    video = write_video([_textured(64, 96, i) for i in range(20)], tmp_path / "v.mp4", fps=5)
    with pytest.raises(
        LocateError, match=r"frame 99 is not in the video.*to 0:03\.8 \(frame 19\)"
    ) as e:
        locate(video, photo, tmp_path / "o", LocateConfig(progress=False), at_frame=99)
    assert e.value.source == "--at-frame"
    with pytest.raises(LocateError, match="time 60.0 is not in the video"):
        locate(video, photo, tmp_path / "o", LocateConfig(progress=False), at_seconds=60.0)


def test_static_video_cannot_be_reconstructed(tmp_path, photo):
    """A camera that never moves: no parallax, no reconstruction (about 2 s)."""
    still = _textured(120, 160)
    video = write_video([still] * 30, tmp_path / "tripod.mp4", fps=5)
    with pytest.raises(LocateError, match="could not be reconstructed") as e:
        locate(video, photo, tmp_path / "o", LocateConfig(progress=False), model=_random_model())
    assert e.value.exit_code == EXIT_NO_RECONSTRUCTION and "Move the camera" in e.value.advice


# ------------------------------------------------------------------------------ report


def _scene(tmp_path, exact_poses):
    """A hand-made clip: 12 frames of a camera sliding sideways past an object 3 m ahead, the
    decoded video, exact poses and sparse points, and the object's score signal."""
    from egoloc.data.video import decode_video
    from egoloc.geometry.localize import to_camera_frame
    from egoloc.geometry.pose import look_at
    from egoloc.retrieval.result import QueryResponse

    n, camera = 12, Camera.pinhole(80.0, 80.0, 48.0, 32.0, 96, 64)
    video = write_video([_textured(64, 96, i) for i in range(n)], tmp_path / "v.mp4", fps=5)
    clip = decode_video(video, tmp_path / "frames", progress=False)
    eyes = np.stack([np.linspace(0, 1.1, n), np.zeros(n), np.zeros(n)], 1)
    T = look_at(eyes, eyes + [0.0, 0.0, 1.0], np.array([0.0, -1.0, 0.0]))
    points = np.random.default_rng(0).uniform([-2, -1, 2], [3, 1, 5], (300, 3))
    poses = exact_poses(T, points, camera)
    target = np.array([0.5, 0.2, 3.0])
    centres = camera.project(to_camera_frame(target, T[: n - 1]))
    boxes = np.concatenate([centres - 4, centres + 4], 1)
    scores = np.r_[np.full(5, 0.05), np.full(6, 0.8)]
    response = QueryResponse("video", 0, "1", n - 1, np.arange(n - 1), scores, boxes)
    return clip, poses, response, target


def test_report_of_a_found_object(tmp_path, exact_poses):
    from egoloc.locate.answer import ModelInfo, assemble_answer
    from egoloc.report.locate import write_report
    from egoloc.report.ply import MARKER_COLORS, read_ply
    from egoloc.vq3d import LocalizationConfig, localize_query

    clip, poses, response, target = _scene(tmp_path, exact_poses)
    config = LocateConfig()
    response = response.select(config.pipeline.peaks)
    location = localize_query(response, poses, None, LocalizationConfig(method="triangulate"))
    np.testing.assert_allclose(location.world, target, atol=1e-6)
    info = ModelInfo(tmp_path / "m.pt", "synthetic-0-easy", True)
    answer = assemble_answer(clip, poses, response, location, 11, 11, None, info, [], tmp_path)
    assert answer.found and answer.frames_used == tuple(range(5, 11))
    lines = answer.lines()
    assert lines[0] == answer.headline() and lines[0].startswith("Last seen at 0:02.0 (frame 10")
    assert any(line.startswith("Vector from the query camera") for line in lines)
    assert any(line.startswith("Confidence: 0.") and "(6 views)" in line for line in lines)
    assert any(line.startswith("Warning: The retrieval model") for line in lines)
    assert answer.direction.startswith(f"{np.linalg.norm(target - [1.1, 0, 0]):.2f} units ahead")
    page = write_report(
        answer, clip, poses, response, location, _textured(40, 30), tmp_path, config
    )
    html = page.read_text()
    assert answer.headline() in html and "the object circled" in html
    assert html.count('src="response_') == 6 + 1  # the gallery and the best view
    # the 3D view: the answer, and the response frames with their thumbnails
    import json
    import re

    view = json.loads(re.search(r'id="scene3d-view-0">(.*?)</script>', html)[1])
    np.testing.assert_allclose(view["object"], target, atol=1e-3)
    assert [r["frame"] for r in view["responses"]] == list(range(5, 11))
    assert all((tmp_path / r["image"]).is_file() for r in view["responses"])
    cloud, rgb = read_ply(tmp_path / "scene.ply")
    red = np.all(rgb == MARKER_COLORS["object"], axis=1)
    np.testing.assert_allclose(cloud[red].mean(0), target, atol=0.05)
    np.testing.assert_allclose(cloud[: len(poses.points3d)], poses.points3d, atol=1e-5)


def test_report_of_an_object_not_found(tmp_path, exact_poses):
    from egoloc.locate.answer import ModelInfo, assemble_answer
    from egoloc.report.locate import write_report
    from egoloc.retrieval.peaks import PeakConfig

    clip, poses, response, _ = _scene(tmp_path, exact_poses)
    config = LocateConfig()
    response = response.select(PeakConfig(score_threshold=0.9))  # nothing scores that high
    info = ModelInfo(tmp_path / "m.pt", "ego4d", False)
    answer = assemble_answer(clip, poses, response, None, 11, 11, None, info, [], tmp_path)
    assert not answer.found and answer.exit_code == 4
    assert "best score 0.80" in answer.reason
    html = write_report(answer, clip, poses, response, None, _textured(40, 30), tmp_path, config)
    text = html.read_text()
    assert 'class="headline failed"' in text and "Not found" in text
    assert "synthetic world" not in text and "circled" not in text
    assert "No answer to show: the object was not found in the video" in text  # in the 3D view
    assert (tmp_path / "scene.ply").is_file() and (tmp_path / "map.png").is_file()


def test_metric_scale_puts_the_answer_in_metres(tmp_path, exact_poses):
    from egoloc.locate.answer import ModelInfo, assemble_answer
    from egoloc.locate.run import load_depth, metric_scale
    from egoloc.models.depth_net import load_depth_model
    from egoloc.vq3d import LocalizationConfig, localize_query

    clip, poses, response, target = _scene(tmp_path, exact_poses)
    assert metric_scale(clip, poses, 11, None, 3)[0] is None
    # a random network predicts a depth of about 9.4 m everywhere: the scale is that over the
    # points' z-depths (2 to 5 units), whatever it means
    net = load_depth_model(None, arch="dpt_small")
    depth = float(np.median(net.predict(clip.read(0))))
    scale, why = metric_scale(clip, poses, 11, net, 3)
    assert why is None and depth / 5 < scale < depth / 2
    response = response.select(LocateConfig().pipeline.peaks)
    location = localize_query(response, poses, None, LocalizationConfig(method="triangulate"))
    info = ModelInfo(tmp_path / "m.pt", "ego4d", False)
    answer = assemble_answer(clip, poses, response, location, 11, 11, scale, info, [], tmp_path)
    assert answer.units == "metres" and answer.metric_scale == scale
    np.testing.assert_allclose(answer.vector, location.query * scale)
    assert answer.direction.startswith(f"{np.linalg.norm(location.query) * scale:.2f} m ahead")
    with pytest.raises(LocateError, match="depth network .* cannot be loaded") as e:
        load_depth(LocateConfig(depth_model=str(tmp_path / "none.pth")))
    assert e.value.exit_code == EXIT_BAD_INPUT


def test_back_projection_with_the_network_uses_the_loaded_one(tmp_path, monkeypatch, exact_poses):
    """``depth: network`` back-projects with the network that was loaded (``--depth-model``),
    and without one the usual cache's file is named before any long step."""
    import dataclasses

    from egoloc.locate.run import _localize, load_depth
    from egoloc.stages.models import Models
    from egoloc.vq3d import LocalizationConfig

    class ThreeMetres:
        """The object's z-depth in every frame (the camera slides sideways past it)."""

        def predict(self, image, input_size=None):
            return np.full(image.shape[:2], 3.0, np.float32)

    clip, poses, response, target = _scene(tmp_path, exact_poses)
    config = LocateConfig()
    network = LocalizationConfig(method="backproject", depth="network")
    net_config = dataclasses.replace(
        config, pipeline=dataclasses.replace(config.pipeline, localization=network)
    )
    response = response.select(config.pipeline.peaks)
    location, note = _localize(response, poses, clip, Models(None, ThreeMetres()), net_config)
    assert note is None and location.frames == tuple(range(5, 11))
    np.testing.assert_allclose(location.world, target, atol=1e-6)
    monkeypatch.setenv("EGOLOC_CACHE", str(tmp_path / "cache"))
    assert load_depth(config) is None  # triangulation, SfM depth as the fallback: no network
    with pytest.raises(LocateError, match="depth_anything_v2_metric_hypersim_vits.pth"):
        load_depth(net_config)


def test_cli_missing_model(tmp_path, photo, capsys):
    video = write_video([_textured(64, 96, i) for i in range(20)], tmp_path / "v.mp4", fps=5)
    code, err = _run(
        capsys, "--video", video, "--query", photo, "--model", tmp_path / "x.pt", "--out", tmp_path
    )
    assert code == EXIT_BAD_INPUT and "retrieval model" in err and "--model" in err


def _handed_to_locate(monkeypatch, capsys, *args):
    """What ``egoloc locate ARGS`` hands :func:`locate` (which is not run)."""
    import egoloc.locate.command
    from egoloc.locate.answer import LocateAnswer

    seen = {}

    def record(video, query, out, config, **kwargs):
        seen.update(video=video, query=query, out=out, config=config, **kwargs)
        return LocateAnswer(False, "not run", 0, 0.0, 0)

    monkeypatch.setattr(egoloc.locate.command, "locate", record)
    code = main(["locate", *map(str, args)])
    assert code == 4 and capsys.readouterr().out.startswith("Not found: not run")
    return seen


def test_cli_keeps_its_flags_and_exposes_the_whole_pipeline(tmp_path, monkeypatch, capsys):
    from egoloc.locate.config import default_pipeline

    seen = _handed_to_locate(
        monkeypatch, capsys, "--video", tmp_path / "kitchen.mp4", "--query", "keys.jpg",
        "--query-box", "1,2,30,40", "--at-frame", "7", "--max-side", "320", "--depth-model",
        "d.pth", "--no-report", "--pipeline.peaks.score_threshold", "0.4",
        "--pipeline.sfm.overlap=5",
    )  # fmt: skip
    config = seen["config"]
    assert seen["out"] == Path("locate-kitchen") and seen["query"] == Path("keys.jpg")
    np.testing.assert_array_equal(seen["query_box"], [1, 2, 30, 40])
    assert seen["at_frame"] == 7 and seen["at_seconds"] is None
    assert (config.max_side, config.depth_model, config.report) == (320, "d.pth", False)
    assert config.pipeline.peaks.score_threshold == 0.4 and config.pipeline.sfm.overlap == 5
    assert config.pipeline.localization == default_pipeline().localization
    seen = _handed_to_locate(
        monkeypatch, capsys, "--video", "v.mp4", "--query", "k.jpg", "--at", "1:05",
        "--out", tmp_path,
    )  # fmt: skip
    assert seen["at_seconds"] == 65 and seen["out"] == tmp_path and seen["query_box"] is None


def test_cli_reads_yaml_with_the_defaults_of_locate(tmp_path, monkeypatch, capsys):
    from egoloc.locate.config import default_pipeline

    repo = Path(__file__).resolve().parents[1]
    seen = _handed_to_locate(
        monkeypatch, capsys, "--config", repo / "configs" / "locate.yaml", "--video", "v.mp4",
        "--query", "k.jpg",
    )  # fmt: skip
    assert seen["config"] == LocateConfig()  # configs/locate.yaml spells out the defaults
    # a partial section keeps the defaults of locate's pipeline for the rest
    (tmp_path / "mine.yaml").write_text(
        "device: cuda\npipeline:\n  localization:\n    method: backproject\n"
    )
    seen = _handed_to_locate(
        monkeypatch, capsys, "--config", tmp_path / "mine.yaml", "--video", "v.mp4", "--query",
        "k.jpg",
    )  # fmt: skip
    config = seen["config"]
    assert config.device == "cuda" and config.pipeline.localization.method == "backproject"
    assert config.pipeline.peaks == default_pipeline().peaks


def test_cli_help_lists_the_pipeline_section(capsys):
    with pytest.raises(SystemExit) as e:
        main(["locate", "--help"])
    text = capsys.readouterr().out
    assert e.value.code == 0 and "egoloc locate" in text
    assert "--pipeline.peaks.score_threshold" in text and "--query_box" in text


# ------------------------------------------------------------------------------ end to end

# A seeded synthetic clip whose walk pycolmap reconstructs (40 frames, 320x240, 8 s at 5 fps).
E2E_SEED = 3
E2E_SETTINGS = dict(
    scenes=1, clips_per_scene=1, frames=40, queries_per_clip=3, width=320, height=240,
    renderings_per_scan=0,
)  # fmt: skip


@pytest.fixture(scope="module")
def synthetic_case(tmp_path_factory):
    """A synthetic clip encoded as an mp4, the photo of one queried object (its visual crop),
    the truth (the object's centre in the query camera's frame, the true poses) and one output
    folder shared by the tests, so the clip is decoded and reconstructed once."""
    from egoloc.data.ego4d.vq2d import load_vq2d
    from egoloc.data.synthetic.export import generate_world
    from egoloc.data.synthetic.settings import WorldSettings
    from egoloc.data.synthetic.truth import load_clip_truth, query_object
    from egoloc.geometry.localize import to_camera_frame

    root = tmp_path_factory.mktemp("locate_e2e")
    manifest = generate_world(root / "world", E2E_SEED, WorldSettings(**E2E_SETTINGS))
    queries = list(load_vq2d(manifest.vq2d).by_key.values())
    # the query with the longest response track: the object is well seen before the query
    query = max(queries, key=lambda q: (len(q.response_track), q.key.qset_id))
    clip_uid = query.key.clip_uid
    truth = load_clip_truth(manifest, clip_uid)
    frames = [manifest.frames.read(clip_uid, f) for f in manifest.frames.frame_numbers(clip_uid)]
    video = write_video(frames, root / "walk.mp4", fps=5)
    x1, y1, x2, y2 = np.round(query.visual_crop.xyxy).astype(int)
    photo = _write(root / "photo.png", frames[query.visual_crop.frame_number][y1:y2, x1:x2])
    # where the object is at the end of its response track (objects may be carried)
    centre = truth.object_centre(
        query_object(manifest, query.key), query.response_track[-1].frame_number
    )
    vector = to_camera_frame(centre, truth.T_world_cam[query.query_frame])
    return {
        "video": video, "photo": photo, "query": query, "truth": truth, "vector": vector,
        "out": root / "out",
    }  # fmt: skip


def _random_model(bias: float = 0.0):
    """A small randomly initialised detector and head: the plumbing does not depend on what a
    model has learnt. A very negative ``bias`` makes a head that recognises nothing."""
    import torch

    from egoloc.locate.answer import ModelInfo
    from egoloc.models.detector import DetectorConfig, FrozenDetector
    from egoloc.models.module import CropConfig, RetrievalModel
    from egoloc.models.siamese import HeadConfig, SiameseHead

    torch.manual_seed(0)
    detector = FrozenDetector(
        DetectorConfig(
            backbone="resnet18", weights=None, num_proposals=32, roi_size=4, min_size=240,
            max_size=320, fpn_channels=16, returned_layers=(1, 2), anchor_sizes=(8, 16, 32),
        )
    )  # fmt: skip
    head = SiameseHead(
        HeadConfig(in_channels=16, channels=16, num_blocks=1, hidden=16, embed_dim=8, groups=4)
    )
    with torch.no_grad():
        head.bias.fill_(bias)
    model = RetrievalModel(detector, head, CropConfig(context=4, size=32)).eval()
    return model, ModelInfo(Path("random.pt"), "nothing (random weights)", False)


@pytest.mark.slow
def test_every_stage_runs_on_a_synthetic_video(synthetic_case):
    """Decoding, self-calibration, SfM, one-pass retrieval, selection, localisation and the
    report on an 8 s synthetic walk, with a random model (its answer is not judged)."""
    case = synthetic_case
    out, query = case["out"], case["query"]
    answer = locate(
        case["video"], case["photo"], out, at_frame=query.query_frame, model=_random_model()
    )
    assert answer.query_frame == query.query_frame and answer.query_time == pytest.approx(
        query.query_frame / 5
    )
    assert list(answer.timings) == [
        "decode",
        "models",
        "poses",
        "scale",
        "retrieval",
        "decision",
        "localisation",
        "report",
    ]
    # self-calibration found the synthetic camera's focal length
    from egoloc.geometry.sfm.record import ClipPoses

    poses = ClipPoses.load(out / "work" / "sfm")
    assert poses.posed.mean() > 0.9
    assert poses.camera.params[0] == pytest.approx(case["truth"].camera.params[0], rel=0.05)
    for name in (
        "index.html",
        "map.png",
        "scores.png",
        "query.jpg",
        "query_frame.jpg",
        "scene.ply",
    ):
        assert (out / name).stat().st_size > 500, name
    import json

    saved = json.loads((out / "answer.json").read_text())
    assert saved["found"] == answer.found and saved["units"] == "reconstruction"
    assert saved["model"]["trained_on"] == "nothing (random weights)"
    if not answer.found:
        assert answer.exit_code == 4 and answer.reason


@pytest.mark.slow
def test_an_object_never_seen_is_not_found(synthetic_case):
    """A model that scores every proposal near 0: no sighting, exit code 4, a failed report."""
    case = synthetic_case
    out, query = case["out"], case["query"]
    blind = _random_model(bias=-30.0)
    answer = locate(case["video"], case["photo"], out, at_frame=query.query_frame, model=blind)
    assert not answer.found and answer.exit_code == 4 and answer.vector is None
    assert answer.reason.startswith("the object was not found in the video")
    assert "best score 0.00" in answer.reason
    assert answer.lines()[0].startswith("Not found: the object was not found")
    assert 'class="headline failed"' in (out / "index.html").read_text()


@pytest.mark.slow
def test_the_shipped_model_finds_the_object_of_a_synthetic_video(synthetic_case, capsys):
    """With the shipped synthetic model the answer is compared with the truth up to the
    reconstruction's scale: within 10 degrees, and within 30 % of the distance once scaled.
    (The model alone scores this walk's 13 x 16 px object 0.19-0.43, below a sighting; the
    clip-level decision finds it where its candidates agree in 3D.)"""
    from egoloc.data.synthetic.truth import centre_errors
    from egoloc.geometry.sfm.record import ClipPoses
    from egoloc.report.ply import MARKER_COLORS, read_ply

    case = synthetic_case
    out, query = case["out"], case["query"]
    answer = locate(case["video"], case["photo"], out, at_frame=query.query_frame)
    assert answer.found, answer.reason
    track = [b.frame_number for b in query.response_track]
    assert min(track) - 2 <= answer.last_seen_frame <= max(track) + 2
    v, t = answer.vector, case["vector"]
    angle = math.degrees(math.acos(float(v @ t) / (np.linalg.norm(v) * np.linalg.norm(t))))
    assert angle < 10.0, (v, t)
    truth = case["truth"]
    poses = ClipPoses.load(out / "work" / "sfm")
    _, sim3 = centre_errors(poses.T_world_cam, truth.T_world_cam, truth.room_size)
    assert np.linalg.norm(sim3.scale * v - t) < 0.3 * np.linalg.norm(t), (sim3.scale * v, t)
    assert answer.units == "reconstruction" and " units " in answer.direction
    assert 0.0 < answer.confidence <= 1.0 and answer.frames_used
    # honest about the model
    assert answer.model.synthetic_only
    import html as html_text

    html = html_text.unescape((out / "index.html").read_text())  # the page escapes quotes
    assert "trained only on egoloc's synthetic world" in html and answer.direction in html
    # the PLY marks the object where the answer puts it
    cloud, rgb = read_ply(out / "scene.ply")
    red = np.all(rgb == MARKER_COLORS["object"], axis=1)
    np.testing.assert_allclose(cloud[red].mean(0), answer.world, atol=0.05 * answer.distance)
    # the command on the same folder reuses the frames, poses and scores
    code = main(["locate", "--video", str(case["video"]), "--query", str(case["photo"]),
                 "--at-frame", str(query.query_frame), "--out", str(out)])  # fmt: skip
    printed = capsys.readouterr().out
    assert code == 0 and printed.startswith("Last seen at") and "Time per step" in printed
    assert "Warning: The retrieval model" in printed
