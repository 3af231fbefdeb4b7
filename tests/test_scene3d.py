"""The 3D view of the reports: the scene builders, the page data, the VQ3D report's HTML, and
the viewer drawn by a real (headless) Chromium."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from egoloc.data.ego4d.records import FrameBox, QueryKey
from egoloc.data.ego4d.vq2d import VQ2DFile, VQ2DQuery
from egoloc.data.ego4d.vq3d import Box3D, VQ3DFile, VQ3DQuery
from egoloc.data.frames import FrameSource
from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.consensus import Hypothesis
from egoloc.geometry.localize import to_camera_frame
from egoloc.geometry.pose import look_at
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.geometry.sim3 import Sim3
from egoloc.report.page import ReportPage
from egoloc.report.ply import MARKER_COLORS, sparse_point_colors
from egoloc.report.scene3d import (
    COLORS,
    MAX_POINTS,
    Scene3D,
    clip_scene,
    decimals,
    query_scene,
    save_thumbnails,
    scene_fragments,
    viewer_script,
)

CAMERA = Camera.pinhole(120.0, 120.0, 80.0, 60.0, 160, 120)


def _walk(exact_poses, n: int, n_points: int, observe: bool = True, seed: int = 0) -> ClipPoses:
    """A camera walking three quarters of a circle at eye height (z up) looking at the middle
    of a room of uniform random points; observations by projection when ``observe``."""
    a = np.linspace(0, 1.5 * np.pi, n)
    eyes = np.stack([2 * np.cos(a), 2 * np.sin(a), np.full(n, 1.6)], 1)
    T = look_at(eyes, np.tile([0.0, 0.0, 0.8], (n, 1)), np.array([0.0, 0.0, 1.0]))
    points = np.random.default_rng(seed).uniform([-4, -4, 0], [4, 4, 3], (n_points, 3))
    return exact_poses(T, points, CAMERA, observe, inliers=200)


def _frame(i: int) -> np.ndarray:
    """Frame ``i`` of the walk: a colour gradient that differs from frame to frame."""
    y, x = np.mgrid[0:120, 0:160]
    return np.stack([x * 1.5, y * 2, np.full_like(x, 20 * i % 256)], -1).astype(np.uint8)


def _hypotheses(*places: tuple[tuple[float, float, float], float]) -> list[Hypothesis]:
    return [
        Hypothesis(np.array(c), np.arange(2), np.array([3, 5]), np.array([0.5, 0.6]), s, 0.1, 0.6)
        for c, s in places
    ]


def _json_blobs(text: str) -> dict[str, object]:
    return {
        m[1]: json.loads(m[2])
        for m in re.finditer(r'<script type="application/json" id="([^"]+)">(.*?)</script>', text)
    }


# ------------------------------------------------------------------------------ the builders


def test_clip_scene_subsamples_to_the_cap_and_keeps_each_points_colour(exact_poses):
    poses = _walk(exact_poses, 20, 3000, observe=False)
    colors = np.random.default_rng(1).integers(0, 256, (3000, 3), dtype=np.uint8)
    scene = clip_scene(poses, unit="m", colors=colors, max_points=500)
    assert scene.points.shape == (500, 3) and scene.total_points == 3000
    # every kept point is one of the clip's, with its own colour, and the draw is repeatable
    rows = [int(np.flatnonzero((poses.points3d == p).all(1))[0]) for p in scene.points]
    assert len(set(rows)) == 500
    np.testing.assert_array_equal(scene.colors, colors[rows])
    np.testing.assert_array_equal(clip_scene(poses, unit="m", max_points=500).points, scene.points)
    assert (clip_scene(poses, unit="m", max_points=500).colors == 160).all()  # no colours: grey
    whole = clip_scene(poses, unit="m")
    assert len(whole.points) == 3000 <= MAX_POINTS
    np.testing.assert_array_equal(whole.points, poses.points3d)


def test_colours_are_looked_up_for_the_kept_points_only(exact_poses):
    poses = _walk(exact_poses, 12, 800)
    frames = list(range(12))
    full = sparse_point_colors(800, poses.observations, frames, _frame)
    scene = clip_scene(poses, unit="m", read_image=_frame, max_points=300)
    rows = [int(np.flatnonzero((poses.points3d == p).all(1))[0]) for p in scene.points]
    np.testing.assert_array_equal(scene.colors, full[rows])
    assert len(np.unique(scene.colors, axis=0)) > 50  # really taken from the frames


def test_scale_and_model_apply_to_every_coordinate_and_frustums_fit_the_image(exact_poses):
    poses = _walk(exact_poses, 10, 200, observe=False)
    poses.model_id[7:] = 1  # the last frames are another reconstruction
    poses.point_model_id[150:] = 1
    one = clip_scene(poses, unit="m", model_id=0)
    two = clip_scene(poses, unit="units", scale=2.0, model_id=0)
    np.testing.assert_array_equal(one.frames, np.arange(7))
    assert one.total_points == 150 and two.scale == 2.0
    np.testing.assert_allclose(two.points, 2 * one.points)
    np.testing.assert_allclose(two.T_world_cam[:, :3, 3], 2 * one.T_world_cam[:, :3, 3])
    assert two.size == pytest.approx(2 * one.size)
    np.testing.assert_allclose(one.up, [0, 0, 1], atol=1e-3)  # from upright cameras
    np.testing.assert_allclose(one.times, np.arange(7) / 5)
    target, truth = np.array([0.5, 0.2, 0.8]), np.array([0.5, 0.5, 0.8])
    views = [
        query_scene(s, title="q", query_frame=6, query_pose=poses.T_world_cam[6],
                    responses=[(2, (0, 0, 9, 9), 0.7), (8, (0, 0, 9, 9), 0.9)],
                    target=target, truth=truth, hypotheses=_hypotheses((tuple(target), 2.0)))
        for s in (one, two)
    ]  # fmt: skip
    assert [c.frame for c in views[0].responses] == [2]  # frame 8 is in the other model
    assert views[1].distance == pytest.approx(2 * views[0].distance)
    assert views[1].error == pytest.approx(2 * views[0].error)
    assert views[0].error == pytest.approx(0.3)
    np.testing.assert_allclose(views[1].target, 2 * target)
    np.testing.assert_allclose(views[1].clusters, [2 * target])
    # a frustum: the camera centre, then the image corners at its depth, in that order
    q = views[0].query
    assert q is not None and q.time == pytest.approx(1.2)
    np.testing.assert_allclose(q.frustum[0], poses.T_world_cam[6][:3, 3])
    corners = CAMERA.project(to_camera_frame(q.frustum[1:], poses.T_world_cam[6]))
    np.testing.assert_allclose(corners, [[0, 0], [160, 0], [160, 120], [0, 120]], atol=1e-6)
    depth = to_camera_frame(q.frustum[1:], poses.T_world_cam[6])[:, 2]
    np.testing.assert_allclose(depth, one.frustum_depth)
    # times of the clip's own clock (a variable-rate video)
    timed = clip_scene(poses, unit="m", clip_times=np.arange(10) * 0.3)
    np.testing.assert_allclose(timed.times, np.arange(10) * 0.3)


def test_without_a_reconstruction_the_view_says_what_is_missing():
    with pytest.raises(ValueError, match="no posed camera"):
        clip_scene(ClipPoses.unposed(range(5), CAMERA), unit="m")
    with pytest.raises(ValueError, match="needs a note"):
        Scene3D(None, "q")
    scene = query_scene(None, title="q", note="No 3D view: the clip has <no> reconstruction.")
    (fragment,) = scene_fragments([scene])
    assert fragment == (
        '<div class="scene3d-missing">No 3D view: the clip has &lt;no&gt; reconstruction.</div>'
    )


def test_page_data_round_trips_and_each_clip_is_written_once(exact_poses):
    poses = _walk(exact_poses, 15, 400, observe=False)
    colors = np.random.default_rng(2).integers(0, 256, (400, 3), dtype=np.uint8)
    clip = clip_scene(poses, unit="m", colors=colors)
    other = clip_scene(_walk(exact_poses, 8, 50, observe=False, seed=3), unit="units")
    first = query_scene(
        clip, title="a</script><b>", query_frame=14, query_pose=poses.T_world_cam[14],
        responses=[(3, (1, 2, 3, 4), 0.812345), (5, (1, 2, 3, 4), 0.5)],
        thumbnails={3: "report/r0.jpg"}, target=[0.1, 0.2, 0.3],
        hypotheses=_hypotheses(((0.1, 0.2, 0.3), 2.5), ((1.0, 1.0, 1.0), 1.0)), chosen=0,
    )  # fmt: skip
    second = query_scene(clip, title="b", note="No answer to show: nothing selected.")
    third = query_scene(other, title="c")
    text = "".join(scene_fragments([first, second, third], prefix="p"))
    blobs = _json_blobs(text)
    assert sorted(blobs) == ["p-clip-0", "p-clip-1", "p-view-0", "p-view-1", "p-view-2"]
    assert text.count('class="scene3d" data-view=') == 3
    data = blobs["p-clip-0"]
    d = decimals(clip.size)
    assert 10 < clip.size < 13 and d == 3  # a room of about 11 m: 1e-4 of it is a millimetre
    np.testing.assert_allclose(np.reshape(data["points"], (-1, 3)), clip.points, atol=10**-d)
    np.testing.assert_array_equal(np.reshape(data["colors"], (-1, 3)), colors)
    np.testing.assert_allclose(np.reshape(data["path"], (-1, 3)), poses.T_world_cam[:, :3, 3],
                               atol=10**-d)  # fmt: skip
    assert data["frames"] == list(range(15)) and data["unit"] == "m"
    assert data["style"]["object"] == list(MARKER_COLORS["object"]) and len(data["ramp"]) > 2
    view = blobs["p-view-0"]
    assert view["clip"] == "p-clip-0" and view["title"] == "a</script><b>"  # escaped, intact
    assert [r["frame"] for r in view["responses"]] == [3, 5]
    assert view["responses"][0] == {
        "frame": 3, "time": 0.6, "frustum": view["responses"][0]["frustum"], "score": 0.812,
        "image": "report/r0.jpg",
    }  # fmt: skip
    assert view["responses"][1]["image"] is None and len(view["query"]["frustum"]) == 15
    assert [c["chosen"] for c in view["clusters"]] == [True, False]
    assert view["distance"] == pytest.approx(first.distance, abs=10**-d)
    assert blobs["p-view-1"]["clip"] == "p-clip-0" and blobs["p-view-2"]["clip"] == "p-clip-1"
    assert blobs["p-view-1"]["note"] == "No answer to show: nothing selected."
    assert blobs["p-view-1"]["object"] is None and blobs["p-view-1"]["query"] is None


def test_decimals_keep_a_ten_thousandth_of_the_scene():
    assert [decimals(s) for s in (0.5, 5.0, 12.0, 300.0)] == [5, 4, 3, 2]
    assert decimals(1e9) == 0 and decimals(0.0) == 12


def test_a_page_of_a_300_frame_clip_stays_under_5_mb(exact_poses):
    poses = _walk(exact_poses, 300, 120_000, observe=False)
    clip = clip_scene(poses, unit="m")
    rng = np.random.default_rng(0)
    scenes = [
        query_scene(
            clip, title=f"query {i}", query_frame=299, query_pose=poses.T_world_cam[299],
            responses=[(int(f), (0, 0, 5, 5), 0.5) for f in rng.choice(299, 40, replace=False)],
            thumbnails={0: "report/r.jpg"}, target=rng.uniform(-3, 3, 3), truth=np.zeros(3),
            hypotheses=_hypotheses(*[(tuple(rng.uniform(-3, 3, 3)), 1.0) for _ in range(20)]),
        )
        for i in range(6)
    ]  # fmt: skip
    page = ReportPage("t", "h", sections=[("", f) for f in scene_fragments(scenes)])
    page.scripts.append(viewer_script())
    size = len(page.to_html().encode())
    assert len(clip.points) == MAX_POINTS and 20 * MAX_POINTS < size < 5_000_000, size


def test_save_thumbnails_keeps_the_best_in_time_order(tmp_path):
    responses = [(4, (10.0, 10.0, 50.0, 40.0), 0.3), (7, (1.0, 1.0, 9.0, 9.0), 0.9),
                 (2, (5.0, 5.0, 30.0, 30.0), 0.9), (9, (0.0, 0.0, 1.0, 1.0), 0.1)]  # fmt: skip
    saved = save_thumbnails(responses, _frame, tmp_path, "q_", 3, max_side=80)
    assert [(n, f) for n, f, _ in saved] == [("q_0.jpg", 2), ("q_1.jpg", 4), ("q_2.jpg", 7)]
    assert cv2.imread(str(tmp_path / "q_0.jpg")).shape == (60, 80, 3)


# ------------------------------------------------------------------------------ the VQ3D report


def _vq3d_run(tmp_path: Path, exact_poses):
    """A registered clip with an answered query (truth known) and an unanswered one, and a
    clip that could not be reconstructed, with their frames on disk."""
    from egoloc.pipeline import ClipResult, Dataset
    from egoloc.retrieval.result import QueryResponse, SelectedFrame
    from egoloc.stages.consensus import ClipDecision, LiftedCandidates
    from egoloc.vq3d import QueryLocation

    frames = FrameSource(tmp_path / "frames")
    for i in range(20):
        path = frames.path("clipA", i)
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor(_frame(i), cv2.COLOR_RGB2BGR))
    poses = _walk(exact_poses, 20, 1500)
    poses.sim3, poses.units = Sim3(1.0, np.eye(3), np.zeros(3)), "metres"
    target, true_centre = np.array([0.4, 0.3, 0.8]), np.array([0.7, 0.3, 0.8])
    keys = [QueryKey("clipA", 0, "1"), QueryKey("clipA", 0, "2"), QueryKey("clipB", 0, "1")]
    crop = FrameBox(0, 10, 10, 40, 40, 160, 120)
    q2s = [VQ2DQuery(k, "video", 19 if k.clip_uid == "clipA" else 9, crop) for k in keys]
    box = Box3D([-0.3, 0.7, 0.8], np.zeros(3), [0.2, 0.2, 0.2])  # its centre is true_centre
    q3s = [VQ3DQuery(keys[0], "video", "scan", "mug", box, box)]
    q3s += [VQ3DQuery(k, "video", "scan") for k in keys[1:]]
    dataset = Dataset(
        VQ2DFile(None, "val", q2s, {}, {}), VQ3DFile(None, "val", q3s, {}, {}),
        list(zip(q3s, q2s, strict=True)), frames, {}, {},
    )  # fmt: skip
    signal = QueryResponse("clipA", 0, "1", 19, np.arange(19), np.linspace(0, 0.9, 19),
                           np.tile([20.0, 20.0, 60.0, 50.0], (19, 1)))  # fmt: skip
    chosen = [SelectedFrame(f, (20.0, 20.0, 60.0, 50.0), 0.8) for f in (5, 9, 14)]
    answered = dataclasses.replace(signal, selected=chosen, strategy="peaks")
    unanswered = dataclasses.replace(signal, selected=[], strategy="peaks")
    none = np.zeros(0)
    lifted = LiftedCandidates(np.zeros((0, 3)), none, none, np.zeros((0, 4)), none, none, 0, 0, 0)
    decision = ClipDecision(
        answered, _hypotheses((tuple(target), 3.0), ((-1.0, 1.0, 0.5), 1.0)), 0, None, lifted
    )
    query_pose, unselected = poses.T_world_cam[19], "no response frame was selected"
    results = [
        ClipResult(
            "clipA",
            {
                keys[0]: QueryLocation(target, None, query_pose, "metres", (5, 9, 14)),
                keys[1]: QueryLocation(None, None, query_pose, "metres", reason=unselected),
            },
            {keys[0]: answered, keys[1]: unanswered},
            poses,
            None,
            {"poses": 1.0, "retrieval": 2.0},
            {keys[0]: decision},
        ),
        ClipResult(
            "clipB",
            {keys[2]: QueryLocation(None, None, None, "reconstruction", reason="no poses")},
            {},
            ClipPoses.unposed(range(10), CAMERA, failure="the mapper registered no frame"),
            "the mapper registered no frame",
            {"poses": 0.5},
        ),
    ]
    return dataset, results, true_centre


def test_the_vq3d_report_has_an_html_version_with_a_3d_view_per_query(tmp_path, exact_poses):
    from egoloc.pipeline import PipelineConfig
    from egoloc.report.vq3d import write_report

    dataset, results, true_centre = _vq3d_run(tmp_path, exact_poses)
    md = write_report(tmp_path / "out", dataset, results, PipelineConfig(), "Succ 0.5")
    page = tmp_path / "out" / "report.html"
    text, markdown = page.read_text(), md.read_text()
    assert md.name == "report.md" and "| clipA | 20 | 1.00 | True |" in markdown
    assert "<td>clipA</td><td>20</td><td>1.00</td><td>True</td>" in text
    assert "<pre>Succ 0.5</pre>" in text and "3 queries in 2 clips: 1 answered" in text
    blobs = _json_blobs(text)
    clips = [k for k in blobs if "-clip-" in k]
    views = [v for k, v in blobs.items() if "-view-" in k]
    assert len(clips) == 1 and [v["clip"] for v in views] == clips * 2  # the points once
    answered, unanswered = views
    assert answered["note"] is None and answered["error"] == pytest.approx(0.3, abs=1e-3)
    np.testing.assert_allclose(answered["truth"], true_centre, atol=1e-3)
    assert [c["chosen"] for c in answered["clusters"]] == [True, False]
    assert [r["frame"] for r in answered["responses"]] == [5, 9, 14]
    for r in answered["responses"]:  # each response frame's thumbnail with its box
        assert (tmp_path / "out" / r["image"]).stat().st_size > 500
    assert unanswered["note"] == "No answer to show: no response frame was selected."
    assert "No 3D view: the clip has no reconstruction (the mapper registered no frame)." in text
    assert len(blobs[clips[0]]["points"]) == 3 * 1500
    assert 'src="report/clipA_0_1_signal.png"' in text and 'src="report/clipA_0_1_map.png"' in text
    assert "https://" not in text and "http://" not in text  # nothing from the network


def test_an_unwritable_report_folder_is_named(tmp_path, exact_poses):
    from egoloc.pipeline import PipelineConfig
    from egoloc.report.vq3d import write_report

    dataset, results, _ = _vq3d_run(tmp_path, exact_poses)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "report").write_text("a file where the figures go")
    with pytest.raises(InputError, match=r"out[/\\]report: expected a folder the report can"):
        write_report(tmp_path / "out", dataset, results, PipelineConfig())


# ------------------------------------------------------------------------------ in a browser

_PROBE_HEAD = """<script>
window.addEventListener("error", (e) => { document.documentElement.dataset.errors =
  (document.documentElement.dataset.errors || "") + "error: " + e.message + "|"; });
const consoleError = console.error;
console.error = (...a) => { document.documentElement.dataset.errors =
  (document.documentElement.dataset.errors || "") + "console: " + a.join(" ") + "|";
  consoleError(...a); };
</script>"""

_PROBE_TAIL = """<script>
window.addEventListener("load", () => setTimeout(() => {
  const out = document.documentElement.dataset;
  const root = document.querySelector(".scene3d[data-view]");
  const v = root.scene3d, canvas = root.querySelector("canvas");
  const rect = canvas.getBoundingClientRect(), k = rect.width / canvas.width;
  const at = (h) => ({ clientX: rect.left + h.x * k, clientY: rect.top + h.y * k,
    button: 0, pointerId: 1, bubbles: true });
  const fire = (type, h, dx) => canvas.dispatchEvent(new PointerEvent(type,
    { ...at(h), clientX: at(h).clientX + (dx || 0) }));
  const hit = v.hits.find((h) => h.camera && h.camera !== v.query);
  fire("pointermove", hit);
  out.tip = root.querySelector(".s3-tip").textContent;
  fire("pointerdown", hit); fire("pointerup", hit);
  const img = root.querySelector(".s3-panel img");
  out.clicked = img ? img.getAttribute("src") : "none";
  const yaw = v.cam.yaw, dist = v.cam.dist;
  fire("pointerdown", hit); fire("pointermove", hit, 60); fire("pointerup", hit, 60);
  canvas.dispatchEvent(new WheelEvent("wheel", { deltaY: 300, bubbles: true, cancelable: true }));
  out.turned = String(v.cam.yaw !== yaw && v.cam.dist > dist);
  root.querySelector(".s3-reset").click();
  out.reset = String(v.cam.yaw === v.home.yaw && v.cam.dist === v.home.dist);
}, 50));
</script>"""


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    if os.environ.get("CI"):
        pytest.fail("Chromium is missing: CI must test the 3D view in a browser (.ci/run)")
    pytest.skip("Chromium is not installed (Debian: apt-get install chromium)")


def test_a_missing_chromium_skips_the_browser_test_except_in_ci(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="Chromium is not installed"):
        _chromium()
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI must test the 3D view"):
        _chromium()


def _browse(browser: str, page: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """Open a local page offline in a headless Chromium (every host name unresolvable)."""
    command = [
        browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
        "--host-resolver-rules=MAP * ~NOTFOUND", "--enable-logging=stderr", "--v=0",
        "--virtual-time-budget=5000", *args, page.resolve().as_uri(),
    ]  # fmt: skip
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=True)


@pytest.mark.slow
def test_the_report_draws_its_3d_views_in_a_real_browser(tmp_path, exact_poses):
    from egoloc.pipeline import PipelineConfig
    from egoloc.report.vq3d import write_report

    browser = _chromium()
    dataset, results, _ = _vq3d_run(tmp_path, exact_poses)
    write_report(tmp_path / "out", dataset, results, PipelineConfig(), "Succ 0.5")
    page = tmp_path / "out" / "report.html"
    text = page.read_text()
    probe = page.with_name("probe.html")  # beside the report: the same relative paths
    head = text.index("</head>")
    tail = text.rindex("</body>")
    probe.write_text(text[:head] + _PROBE_HEAD + text[head:tail] + _PROBE_TAIL + text[tail:])
    run = _browse(browser, probe, "--window-size=1200,900", "--dump-dom")
    dom = run.stdout
    console = [line for line in run.stderr.splitlines() if ":CONSOLE" in line]
    assert not console, console  # nothing logged: no script error, no warning
    assert 'data-errors="' not in dom
    states = re.findall(r'class="scene3d" data-view="[^"]+"[^>]*data-state="(\w+)"', dom)
    assert states == ["drawn", "drawn"], states
    drawn = [int(n) for n in re.findall(r'data-points="(\d+)"', dom)]  # the points in sight
    assert len(drawn) == 2 and all(1000 < n <= 1500 for n in drawn), drawn
    assert dom.count('class="s3-legend"') == 2
    assert "No answer to show: no response frame was selected." in dom  # over the 2nd view
    assert 'class="scene3d-missing"' in dom  # the clip without a reconstruction
    # hovering a response camera names its frame; clicking shows its thumbnail; drag, zoom, reset
    tip = re.search(r'data-tip="([^"]*)"', dom)[1]
    assert re.fullmatch(r"response frame (5|9|14) · 0:0\d\.\d, score 0\.80", tip), tip
    clicked = re.search(r'data-clicked="([^"]*)"', dom)[1]
    assert re.fullmatch(r"report/clipA_0_1_response_\d\.jpg", clicked), clicked
    assert 'data-turned="true"' in dom and 'data-reset="true"' in dom

    # the screenshot is not blank and holds the scene's colours
    shot = tmp_path / "shot.png"
    _browse(browser, page, "--window-size=1200,2600", f"--screenshot={shot}")
    image = cv2.cvtColor(cv2.imread(str(shot)), cv2.COLOR_BGR2RGB).astype(int)

    def pixels_near(color, tol=10):
        return int((np.abs(image - np.array(color)).max(axis=-1) <= tol).sum())

    assert pixels_near(COLORS["background"], 2) > 100_000  # the canvas is there...
    assert pixels_near(MARKER_COLORS["object"]) > 40  # ...with the answer drawn on it
    assert pixels_near(COLORS["query camera"]) > 20 and pixels_near(COLORS["response"]) > 20
    assert pixels_near(COLORS["truth"]) > 20 and pixels_near(COLORS["clusters"]) > 20
