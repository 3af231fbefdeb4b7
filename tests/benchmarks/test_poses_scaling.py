"""The pose-scaling benchmark's own measurements: its error figures and its reading of the
peer's COLMAP text model."""

from __future__ import annotations

import importlib.util
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egoloc.geometry.pose import make_pose
from egoloc.geometry.sim3 import Sim3

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "poses_scaling.py"
_spec = importlib.util.spec_from_file_location("poses_scaling", _PATH)
assert _spec is not None and _spec.loader is not None
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    return make_pose(R, rng.uniform(-2, 2, (n, 3)))


def test_errors_hand_computed():
    true = _poses(4)
    est = true.copy()
    est[:, :3, 3] += np.array([[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.3], [0.4, 0, 0]])
    e = bench.errors_against_truth(est, true, room=2.0, align=False)
    # centre errors 0.05, 0.10, 0.15, 0.20 of the room; orientations untouched
    assert e["median_center_error_rel"] == pytest.approx(0.125)
    assert e["p90_center_error_rel"] == pytest.approx(0.185)  # 0.15 + 0.7 of the last step
    assert e["median_rotation_error_deg"] == pytest.approx(0.0, abs=1e-6)


def test_alignment_removes_a_similarity_and_only_then():
    true = _poses(10, seed=1)
    sim = Sim3(0.3, Rotation.from_euler("xyz", [10, -40, 70], degrees=True).as_matrix(),
               np.array([1.0, -2.0, 0.5]))  # fmt: skip
    est = sim.inverse().apply_pose(true)  # the same cameras in another frame and scale
    aligned = bench.errors_against_truth(est, true, room=5.0, align=True)
    assert aligned["median_center_error_rel"] == pytest.approx(0.0, abs=1e-9)
    assert aligned["median_rotation_error_deg"] == pytest.approx(0.0, abs=1e-4)
    raw = bench.errors_against_truth(est, true, room=5.0, align=False)
    assert raw["median_center_error_rel"] > 0.1
    assert raw["median_rotation_error_deg"] > 10


def test_no_posed_frame_gives_no_figure():
    e = bench.errors_against_truth(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)), 3.0, align=False)
    assert set(e.values()) == {None}


def test_reads_colmap_text_poses(tmp_path):
    T = _poses(2, seed=3)
    lines = ["# Image list with two lines of data per image:"]
    for i, pose in enumerate(T):
        R_cw = pose[:3, :3].T
        t_cw = -R_cw @ pose[:3, 3]
        qx, qy, qz, qw = Rotation.from_matrix(R_cw).as_quat()
        lines.append(f"{i + 1} {qw} {qx} {qy} {qz} {t_cw[0]} {t_cw[1]} {t_cw[2]} 1 {i:06d}.jpg")
        lines.append("10.0 20.0 -1" if i == 0 else "")
    (tmp_path / "images.txt").write_text("\n".join(lines) + "\n")
    read = bench.read_colmap_text_images(tmp_path / "images.txt")
    assert sorted(read) == ["000000.jpg", "000001.jpg"]
    np.testing.assert_allclose(read["000001.jpg"], T[1], atol=1e-9)


def test_time_exponent_is_the_log_log_slope():
    records = [{"frames": 300, "total_s": 100.0}, {"frames": 2400, "total_s": 800.0}]
    assert bench.time_exponent(records) == pytest.approx(1.0)
    records[-1]["total_s"] = 100.0 * 8**1.5
    assert bench.time_exponent(records) == pytest.approx(1.5)
    assert bench.time_exponent(records[:1]) is None


def test_a_length_measured_with_the_same_settings_is_reused_and_only_then(tmp_path):
    import argparse

    args = argparse.Namespace(seed=11, threads=2, colmap="colmap", peer_budget_s=None)
    setup = bench.measured_with(args, "ours", 1200)
    assert setup["sfm"]["num_threads"] == 2 and setup["frames"] == 1200
    path = tmp_path / "ours-1200.json"
    assert bench.earlier_record(path, setup, fresh=False) is None  # nothing measured yet
    bench.write_json(path, {"frames": 1200, "total_s": 410.0, "peak_rss_mb": 525.6,
                            "measured_with": setup})  # fmt: skip
    assert bench.earlier_record(path, setup, fresh=False) is None  # from before "aligned"
    bench.write_json(path, {"frames": 1200, "total_s": 410.0, "peak_rss_mb": 525.6,
                            "aligned": {}, "measured_with": setup})  # fmt: skip
    again = bench.earlier_record(path, setup, fresh=False)
    assert again is not None and again["reused"] and again["total_s"] == 410.0
    assert bench.earlier_record(path, setup, fresh=True) is None
    other = bench.measured_with(
        argparse.Namespace(seed=11, threads=1, colmap="colmap", peer_budget_s=None), "ours", 1200
    )
    assert bench.earlier_record(path, other, fresh=False) is None
    peer = bench.measured_with(args, "peer", 1200)
    assert "sfm" not in peer and bench.earlier_record(path, peer, fresh=False) is None
    budgeted = bench.measured_with(argparse.Namespace(**{**vars(args), "peer_budget_s": 60.0}),
                                   "peer", 1200)  # fmt: skip
    assert budgeted == peer  # a budget bounds one run; it is not a setting of the record
    peer_path = tmp_path / "peer-1200.json"
    bench.write_json(peer_path, {"frames": 1200, "total_s": None, "peak_rss_mb": 90.0,
                                 "stopped": {"step": "mapping", "after_s": 60.0},
                                 "measured_with": {**peer, "budget_s": 60.0}})  # fmt: skip
    # a stopped record from before the budget left the settings is still found (to continue)
    found = bench.earlier_record(peer_path, peer, fresh=False)
    assert found is not None and found["stopped"]["step"] == "mapping"
    path.write_text('{"frames": 1200, "total')  # cut short
    assert bench.earlier_record(path, setup, fresh=False) is None


def test_the_budget_stops_the_step_it_runs_out_in(tmp_path):
    quick = [sys.executable, "-c", "print('done')"]
    slow = [sys.executable, "-c", "import time; time.sleep(60)"]
    steps, stopped, started = bench.run_steps([("features", quick), ("matching", slow),
                                               ("mapping", quick)], 1.0, tmp_path)  # fmt: skip
    assert stopped is not None and stopped["step"] == "matching"
    assert 1.0 <= stopped["after_s"] < 30.0  # killed at the budget, not after the sleep
    assert sorted(steps) == sorted(started) == ["features", "matching"]  # mapping never started
    assert started["features"] <= started["matching"]
    steps, stopped, _ = bench.run_steps([("features", quick), ("mapping", quick)], None, tmp_path)
    assert stopped is None and sorted(steps) == ["features", "mapping"]
    log = (tmp_path / "features.log").read_text().splitlines()
    assert [ln for ln in log if not ln.startswith("#")] == ["done", "done"]  # appended to
    failing = [sys.executable, "-c", "import sys; sys.exit('no database')"]
    with pytest.raises(RuntimeError, match="(?s)matching.*matching.log.*no database"):
        bench.run_steps([("matching", failing)], None, tmp_path)


def _snapshot(folder: Path, images: int, written: float) -> Path:
    folder.mkdir(parents=True)
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        data = images.to_bytes(8, "little") if name == "images.bin" else b""
        (folder / name).write_bytes(data)
        os.utime(folder / name, (written, written))
    return folder


def test_the_mapper_continues_from_the_last_snapshot_of_its_first_model(tmp_path):
    snaps = tmp_path / "snapshots"
    assert bench.resume_snapshot(snaps, readable=lambda _: True) is None  # no folder yet
    # COLMAP names snapshots by a timestamp that can overflow: their order is their times
    _snapshot(snaps / "-200", 50, 1000.0)
    _snapshot(snaps / "-900", 100, 1010.0)
    _snapshot(snaps / "-100", 150, 1020.0)
    (snaps / "-050").mkdir()  # begun when the budget stopped the mapper: nothing in it
    assert bench.resume_snapshot(snaps, readable=lambda _: True) == (snaps / "-100", 1020.0)
    assert bench.snapshot_images(snaps / "-100") == 150
    # one the kill cut short in the middle of its files is passed over for the one before
    assert bench.resume_snapshot(snaps, readable=lambda f: f.name != "-100") == (
        snaps / "-900",
        1010.0,
    )
    # a later, smaller snapshot is a second model: continuing from it would lose the first
    _snapshot(snaps / "-300", 50, 1030.0)
    assert bench.resume_snapshot(snaps, readable=lambda _: True) == (snaps / "-100", 1020.0)
    assert bench.resume_snapshot(snaps, readable=lambda _: False) is None


def test_a_snapshot_cut_short_does_not_read(tmp_path):
    import pycolmap

    from egoloc.geometry.camera import Camera

    rec = pycolmap.Reconstruction()
    cam = Camera.radial_fisheye(240.0, 240.0, 180.0, 0.06, 0.0, 480, 360).to_colmap()
    cam.camera_id = 1
    rec.add_camera_with_trivial_rig(cam)
    for i in range(1, 4):
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([0.1 * i, 0.0, 0.0]))
        image = pycolmap.Image(name=f"{i:06d}.jpg", camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(image, rigid)
    rec.add_point3D(np.array([0.0, 0.0, 3.0]), pycolmap.Track(), np.zeros(3, dtype=np.uint8))
    model = tmp_path / "snapshot"
    model.mkdir()
    rec.write(str(model))
    assert bench.model_readable(model) and bench.snapshot_images(model) == 3
    images = model / "images.bin"
    images.write_bytes(images.read_bytes()[: images.stat().st_size // 2])
    assert not bench.model_readable(model)
    assert not bench.model_readable(tmp_path / "absent")


def test_what_a_continued_peer_run_keeps():
    stopped = {"step": "mapping", "after_s": 900.0}
    old = {"s_per_step": {"features": 10.0, "matching": 90.0, "mapping": 800.0},
           "stopped": stopped}  # fmt: skip
    # from before the mapper wrote snapshots: its 800 s cannot be continued
    assert bench.carried_over(old) == {"features": 10.0, "matching": 90.0, "mapping": 0.0}
    new = {**old, "s_per_step": {**old["s_per_step"], "mapping": 700.0}, "parts": [{}]}
    assert bench.carried_over(new) == {"features": 10.0, "matching": 90.0, "mapping": 700.0}
    in_matching = {**new, "stopped": {"step": "matching", "after_s": 50.0}}
    assert bench.carried_over(in_matching) == {}  # a half-matched database: start again
    assert bench.carried_over({**new, "stopped": None}) == {}


FAKE_COLMAP = """#!{python}
# A stand-in for COLMAP's command line: the mapper registers one image every 0.01 s and writes
# a snapshot (an images.bin that opens with its count) as COLMAP does; started from scratch,
# it stalls after 12 images (a long bundle adjustment) for the budget to stop it there.
import os, sys, time
cmd, argv = sys.argv[1], sys.argv[2:]
opt = dict(zip(argv[0::2], argv[1::2]))
def model(folder, names):
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "images.bin"), "wb") as f:
        f.write(len(names).to_bytes(8, "little") + "\\n".join(names).encode())
if cmd == "feature_extractor":
    open(opt["--database_path"], "w").close()
elif cmd == "mapper":
    print("mapper", " ".join(argv))
    names = sorted(os.listdir(opt["--image_path"]))
    done = []
    if "--input_path" in opt:
        done = open(opt["--input_path"] + "/images.bin", "rb").read()[8:].decode().split()
    freq = int(opt["--Mapper.snapshot_images_freq"])
    for name in names[len(done):]:
        time.sleep(0.01 if len(done) != 12 or "--input_path" in opt else 600)
        done.append(name)
        if len(done) % freq == 0:
            model(os.path.join(opt["--Mapper.snapshot_path"], str(-time.time_ns())), done)
    model(opt["--output_path"] if "--input_path" in opt else opt["--output_path"] + "/0", done)
elif cmd == "model_converter":
    names = open(os.path.join(opt["--input_path"], "images.bin"), "rb").read()[8:].decode().split()
    os.makedirs(opt["--output_path"], exist_ok=True)
    with open(os.path.join(opt["--output_path"], "images.txt"), "w") as f:
        for i, name in enumerate(names):
            f.write(f"{{i + 1}} 1 0 0 0 {{i % 3}} {{i // 3}} {{i % 5}} 1 {{name}}\\n\\n")
"""


@pytest.fixture
def fake_peer(tmp_path, monkeypatch):
    """The stand-in ``colmap`` program, snapshots every 5 images that read when they hold
    any, and the arguments of a 30-frame peer run in ``tmp_path``: ``(argv, out)``."""
    colmap = tmp_path / "colmap"
    colmap.write_text(FAKE_COLMAP.format(python=sys.executable))
    colmap.chmod(0o755)
    monkeypatch.setattr(bench, "SNAPSHOT_IMAGES", 5)
    monkeypatch.setattr(bench, "model_readable", lambda folder: bench.snapshot_images(folder) > 0)
    argv = ["--seed", "3", "--json", str(tmp_path / "s.json"), "--work", str(tmp_path / "work"),
            "--colmap", str(colmap)]  # fmt: skip
    return argv, tmp_path / "work" / "peer-30.json"


def test_a_stopped_peer_is_continued_from_its_mappers_snapshot(tmp_path, fake_peer):
    base, out = fake_peer
    argv = [*base, "--peer-budget-s", "10"]
    args = bench.parse_args([*argv, "--one", "peer", "--length", "30", "--out", str(out)])
    first = bench.run_peer(args, 30)  # the budget stops the mapper where it stalls
    assert first["stopped"]["step"] == "mapping" and first["total_s"] is None
    kept_images = first["resume_from"]["images"]
    assert kept_images == 10  # its snapshots: 5 and 10 images
    ran = first["parts"][0]["ran_s"]["mapping"]
    assert 0 < first["s_per_step"]["mapping"] < ran  # only the work up to the snapshot counts
    assert first["stopped"]["after_s"] >= sum(first["parts"][0]["ran_s"].values())
    bench.write_json(out, {**first, "peak_rss_mb": 1.0, "measured_with": {}})
    again = bench.parse_args([*base, "--resume", "--one", "peer", "--length", "30",
                              "--out", str(out)])  # fmt: skip
    done = bench.run_peer(again, 30)
    assert done["stopped"] is None and done["posed_fraction"] == 1.0 and done["models"] == 1
    assert [p["continued_from"] for p in done["parts"]] == [
        None,
        {"snapshot": first["resume_from"]["snapshot"], "images": kept_images},
    ]
    assert sorted(done["parts"][1]["ran_s"]) == ["mapping"]  # features and matching kept
    assert done["s_per_step"]["features"] == first["s_per_step"]["features"]
    assert done["s_per_step"]["mapping"] == pytest.approx(
        first["s_per_step"]["mapping"] + done["parts"][1]["ran_s"]["mapping"]
    )
    assert done["total_s"] == pytest.approx(sum(done["s_per_step"].values()))
    log = (tmp_path / "work" / "peer-30" / "mapping.log").read_text()
    assert log.count("--input_path") == 2  # the command line (#) and the fake's echo of it


@pytest.fixture
def ctrl_c():
    """Python's Ctrl-C handler while the test runs: a shell that starts pytest in the background
    without job control (``nohup pytest &`` in a script) leaves SIGINT ignored, and then the
    interrupt never reaches the run."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _interrupt_when(ready):
    """A thread that sends this process SIGINT (a Ctrl-C) once ``ready()`` holds."""

    def watch():
        deadline = time.monotonic() + 60
        while not ready() and time.monotonic() < deadline:
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGINT)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def test_an_interrupted_peer_records_where_it_stopped_and_is_continued(tmp_path, fake_peer, ctrl_c):
    argv, out = fake_peer
    snapshots = tmp_path / "work" / "peer-30" / "snapshots"
    args = bench.parse_args([*argv, "--one", "peer", "--length", "30", "--out", str(out)])
    # no budget: Ctrl-C comes once the mapper has stalled after its 10-image snapshot
    watcher = _interrupt_when(lambda: snapshots.is_dir() and len(list(snapshots.iterdir())) == 2)
    try:
        first = bench.run_peer(args, 30)
    except KeyboardInterrupt:
        pytest.fail("the interrupt reached past run_peer: nothing was recorded")
    watcher.join()
    assert first["stopped"]["step"] == "mapping" and first["stopped"]["interrupted"] is True
    assert first["total_s"] is None and first["resume_from"]["images"] == 10
    assert first["stopped"]["after_s"] < 60  # the fake mapper was killed, not waited for
    bench.write_json(out, {**first, "peak_rss_mb": 1.0, "measured_with": {}})
    again = bench.parse_args([*argv, "--resume", "--one", "peer", "--length", "30",
                              "--out", str(out)])  # fmt: skip
    done = bench.run_peer(again, 30)
    assert done["stopped"] is None and done["posed_fraction"] == 1.0
    assert done["parts"][1]["continued_from"]["images"] == 10


def _errors(median, p90, rot):
    return dict(zip(bench.ERROR_KEYS, (median, p90, rot), strict=True))


def test_the_peer_comparison_full_and_lower_bound():
    ours = [
        {"frames": 300, "total_s": 500.0, "posed_fraction": 1.0, **_errors(3e-4, 5e-4, 0.05),
         "aligned": _errors(2e-4, 4e-4, 0.04)},
        {"frames": 1200, "total_s": 400.0, "posed_fraction": 0.99, **_errors(3e-4, 5e-4, 0.05),
         "aligned": _errors(2e-4, 4e-4, 0.04)},
        {"frames": 2400, "total_s": 450.0, "posed_fraction": 1.0, **_errors(3e-4, 5e-4, 0.05),
         "aligned": _errors(2e-4, 4e-4, 0.04)},
    ]  # fmt: skip
    peer = [
        {"frames": 300, "total_s": 1250.0, "stopped": None, "posed_fraction": 0.98,
         **_errors(2.5e-4, 3e-4, 0.03)},
        {"frames": 1200, "total_s": None, "stopped": {"step": "mapping", "after_s": 2400.0},
         "posed_fraction": None, **_errors(None, None, None)},
    ]  # fmt: skip
    out = bench.compare_with_peer(ours, peer)
    assert out["speedup_vs_peer"] == pytest.approx(2.5)  # at 300, the longest it finished
    assert out["speedup_vs_peer_at_least"] == {"frames": 1200, "value": pytest.approx(6.0)}
    side = out["vs_peer"]
    assert side["frames"] == 300 and side["posed_fraction"] == {"ours": 1.0, "peer": 0.98}
    # our errors after the same fit as the peer's, not those through our registration
    assert side["median_center_error_rel"] == {"ours": 2e-4, "peer": 2.5e-4}
    assert side["p90_center_error_rel"] == {"ours": 4e-4, "peer": 3e-4}
    assert side["posed_no_less"] and side["error_no_worse"]
    ours[0]["posed_fraction"] = 0.97
    peer[0]["median_center_error_rel"] = 1.5e-4
    side = bench.compare_with_peer(ours, peer)["vs_peer"]
    assert not side["posed_no_less"] and not side["error_no_worse"]
    peer[0]["median_center_error_rel"] = None  # the peer posed too few frames for a fit
    assert bench.compare_with_peer(ours, peer)["vs_peer"]["error_no_worse"] is None
    assert bench.compare_with_peer(ours, peer[:1])["speedup_vs_peer_at_least"] is None
    nothing = bench.compare_with_peer(ours, [])
    assert nothing["speedup_vs_peer"] is None and nothing["vs_peer"] is None


def test_the_measuring_process_gets_every_setting_its_record_depends_on(tmp_path):
    argv = ["--seed", "11", "--json", str(tmp_path / "s.json"), "--peer", "--peer-budget-s", "60"]
    args = bench.parse_args(argv)
    out = tmp_path / "peer-1200.json"
    child = bench.parse_args(bench.child_args(args, "peer", 1200, out))
    assert (child.one, child.length, child.out) == ("peer", 1200, out)
    assert bench.measured_with(child, "peer", 1200) == bench.measured_with(args, "peer", 1200)
    assert child.peer_budget_s == 60.0 and not child.resume
    resumed = bench.parse_args(bench.child_args(args, "peer", 1200, out, resume=True))
    assert resumed.resume
    unbudgeted = bench.parse_args(bench.child_args(bench.parse_args(argv[:4]), "ours", 300, out))
    assert unbudgeted.peer_budget_s is None


def test_a_budget_that_is_not_positive_is_refused(capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(["--seed", "1", "--json", "x.json", "--peer-budget-s", "0"])
    assert (
        "--peer-budget-s: expected a positive number of seconds, got 0.0" in capsys.readouterr().err
    )


def test_the_peer_runs_at_the_lengths_asked_for_among_ours(capsys):
    base = ["--seed", "1", "--json", "x.json", "--frames", "300,1200,2400", "--peer"]
    assert bench.parse_args(base).peer_lengths == [300, 1200]  # up to --peer-max-frames
    assert bench.parse_args([*base, "--peer-frames", "1200"]).peer_lengths == [1200]
    with pytest.raises(SystemExit):
        bench.parse_args([*base, "--peer-frames", "600"])
    assert "--peer-frames: expected lengths among --frames" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.parse_args([*base, "--peer-frames", "12oo"])
    assert "--peer-frames: expected comma-separated integers" in capsys.readouterr().err
