"""The pose-scaling benchmark's own measurements: its error figures and its reading of the
peer's COLMAP text model."""

from __future__ import annotations

import importlib.util
import sys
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
    assert budgeted != peer
    peer_path = tmp_path / "peer-1200.json"
    bench.write_json(peer_path, {"frames": 1200, "total_s": 50.0, "stopped": None,
                                 "peak_rss_mb": 90.0, "measured_with": peer})  # fmt: skip
    # it finished within the new budget: the same measurement
    assert bench.earlier_record(peer_path, budgeted, fresh=False) is not None
    bench.write_json(peer_path, {"frames": 1200, "total_s": 70.0, "stopped": None,
                                 "peak_rss_mb": 90.0, "measured_with": peer})  # fmt: skip
    assert bench.earlier_record(peer_path, budgeted, fresh=False) is None  # 60 s would stop it
    bench.write_json(peer_path, {"frames": 1200, "total_s": None, "peak_rss_mb": 90.0,
                                 "stopped": {"step": "mapping", "after_s": 60.0},
                                 "measured_with": budgeted})  # fmt: skip
    assert bench.earlier_record(peer_path, budgeted, fresh=False) is not None
    # a record stopped by a budget is not the full measurement
    assert bench.earlier_record(peer_path, peer, fresh=False) is None
    path.write_text('{"frames": 1200, "total')  # cut short
    assert bench.earlier_record(path, setup, fresh=False) is None


def test_the_budget_stops_the_step_it_runs_out_in():
    quick = [sys.executable, "-c", "pass"]
    slow = [sys.executable, "-c", "import time; time.sleep(60)"]
    steps, stopped = bench.run_steps([("features", quick), ("matching", slow),
                                      ("mapping", quick)], budget_s=1.0)  # fmt: skip
    assert stopped is not None and stopped["step"] == "matching"
    assert 1.0 <= stopped["after_s"] < 30.0  # killed at the budget, not after the sleep
    assert sorted(steps) == ["features", "matching"]  # mapping never started
    steps, stopped = bench.run_steps([("features", quick), ("mapping", quick)], budget_s=None)
    assert stopped is None and sorted(steps) == ["features", "mapping"]
    failing = [sys.executable, "-c", "import sys; sys.exit('no database')"]
    with pytest.raises(RuntimeError, match="matching.*no database"):
        bench.run_steps([("matching", failing)], budget_s=None)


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
    assert child.peer_budget_s == 60.0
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
