"""The official VQ3D metric: hand-computed cases, the real validation file, the CLI."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from egoloc.cli import main
from egoloc.data.ego4d.predictions import Prediction, fill_vq3d_template
from egoloc.data.ego4d.records import QueryKey
from egoloc.data.ego4d.vq3d import Box3D, VQ3DQuery, load_vq3d, write_vq3d
from egoloc.errors import InputError
from egoloc.evaluation import METRIC_KEYS, evaluate, score_query, success_threshold

VQ3D = "vq3d_val.json"
TEMPLATE = "vq3d_test_unannotated_template.json"

SIZE_A = [0.3, 0.4, 1.2]  # diagonal sqrt(0.09 + 0.16 + 1.44) = 1.3
SIZE_B = [1.2, 0.4, 0.3]  # diagonal 1.3
ROT_Z90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _key(i: int) -> QueryKey:
    return QueryKey("clip-a", 0, str(i))


def _gt(centres_scan: list[tuple[list[float], list[float]]]) -> list[VQ3DQuery]:
    """Queries 1..n whose two boxes have the given centres in the scan frame. The file stores
    annotation-frame centres: scan [x, y, z] is annotation [-y, x, z]."""

    def box(c: list[float], size: list[float]) -> Box3D:
        return Box3D(center=[-c[1], c[0], c[2]], rotation=[0.1, 0.0, 0.2], size=size)

    return [
        VQ3DQuery(_key(i + 1), "video-a", "scan-a", "mug", box(c1, SIZE_A), box(c2, SIZE_B))
        for i, (c1, c2) in enumerate(centres_scan)
    ]


def _gt_file(tmp_path: Path, centres_scan: list[tuple[list[float], list[float]]]) -> Path:
    path = tmp_path / "gt.json"
    write_vq3d(path, _gt(centres_scan), split="val")
    return path


def _pose(R: np.ndarray, t: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


# c1 = (2, 0, 0), c2 = (2, 0, 0.6) in the scan frame: midpoint (2, 0, 0.3), d_gt = 0.6,
# m = 1.3, threshold = 6 * (0.6 + exp(-1.3)) = 6 * (0.6 + 0.2725318) = 5.2351907.
CLOSE = ([2.0, 0.0, 0.0], [2.0, 0.0, 0.6])


def test_success_threshold_by_hand() -> None:
    (close,) = _gt([CLOSE])
    assert success_threshold(close) == pytest.approx(5.2351907, abs=1e-6)
    # Far apart: d_gt = 3, threshold = 6 * (3 + 0.2725318) = 19.6351907.
    (far,) = _gt([([0.0, 0.0, 0.0], [3.0, 0.0, 0.0])])
    assert success_threshold(far) == pytest.approx(19.6351907, abs=1e-6)


def test_hand_computed_metrics(tmp_path: Path) -> None:
    gt = _gt_file(tmp_path, [CLOSE] * 4)
    preds = {
        # d = ||(0, 4, 0)|| = 4 < 5.235: success; L2 = sqrt(16 + 0.09) = 4.0112342.
        # Identity pose: g = c1 = (2, 0, 0); angle((1, 0, 1), g) = pi / 4 = 0.7853982.
        _key(1): Prediction([2.0, 4.0, 0.3], [1.0, 0.0, 1.0], np.eye(4)),
        # d = 5.3 > 5.235: failure; L2 = 5.6. Pose R = Rz(90 deg), centre (0, 0, -1):
        # g = R^T (c1 - t) = R^T (2, 0, 1) = (0, -2, 1); p = (0, -1, 2):
        # cos = (2 + 2) / (sqrt(5) sqrt(5)) = 0.8, angle = 0.6435011.
        _key(2): Prediction([2.0, 0.0, 5.6], [0.0, -1.0, 2.0], _pose(ROT_Z90, [0, 0, -1])),
        # At the midpoint: success, L2 = 0.3, but no query-frame vector.
        _key(3): Prediction([2.0, 0.0, 0.3]),
        # _key(4): no prediction. And one prediction outside the ground truth:
        QueryKey("clip-a", 7, "1"): Prediction([0.0, 0.0, 0.0]),
    }
    result = evaluate(gt, preds)
    m = result.metrics
    assert set(m) == set(METRIC_KEYS)
    assert (m["total"], m["n_world"], m["n_query"]) == (4, 3, 2)
    assert m["succ"] == pytest.approx(25.0)  # only query 1 succeeds with both vectors: 1 / 4
    assert m["succ_star"] == pytest.approx(200.0 / 3.0)  # queries 1 and 3 of 3 with a world vector
    assert m["qwp"] == pytest.approx(50.0)  # queries 1 and 2: 2 / 4
    assert m["l2"] == pytest.approx((4.0112342 + 5.6 + 0.3) / 3.0, abs=1e-6)  # 3.3037447
    assert m["angle"] == pytest.approx((0.7853982 + 0.6435011) / 2.0, abs=1e-6)  # 0.7144496
    rows = {r.key: r for r in result.rows}
    assert [r.key for r in result.rows] == [_key(i) for i in range(1, 5)]
    assert rows[_key(1)].success and not rows[_key(2)].success and rows[_key(3)].success
    assert rows[_key(2)].l2 == pytest.approx(5.6)
    assert rows[_key(3)].angle is None and not rows[_key(3)].has_query
    assert rows[_key(4)].l2 is None and not rows[_key(4)].has_world
    assert result.extra_keys == [QueryKey("clip-a", 7, "1")]
    assert result.counts == {"missing": 1, "no_pose": 0, "invalid": 0, "extra": 1}
    table = result.format_table()
    assert "25.00" in table and "66.67" in table and "not in ground truth 1" in table


def test_far_apart_annotations_widen_the_threshold(tmp_path: Path) -> None:
    far = ([0.0, 0.0, 0.0], [3.0, 0.0, 0.0])  # midpoint (1.5, 0, 0), threshold 19.635
    same = ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])  # threshold 6 * exp(-1.3) = 1.635
    gt = _gt_file(tmp_path, [far, far, same])
    preds = {
        _key(1): Prediction([1.5, 19.0, 0.0]),  # d = 19 < 19.635: success
        _key(2): Prediction([1.5, 19.7, 0.0]),  # d = 19.7 > 19.635: failure
        _key(3): Prediction([1.5, 19.0, 0.0]),  # d = sqrt(2.25 + 361) = 19.06 > 1.635
    }
    rows = evaluate(gt, preds).rows
    assert [r.success for r in rows] == [True, False, False]
    # L2 uses the first box only: sqrt(1.5^2 + 19^2) = sqrt(363.25) = 19.0591186.
    assert rows[0].l2 == pytest.approx(19.0591186, abs=1e-6)


def test_missing_predictions_fail_without_error(tmp_path: Path) -> None:
    result = evaluate(_gt_file(tmp_path, [CLOSE] * 3), {})
    assert result.metrics == {
        "succ": 0.0,
        "succ_star": None,
        "l2": None,
        "angle": None,
        "qwp": 0.0,
        "total": 3,
        "n_world": 0,
        "n_query": 0,
    }
    assert result.counts["missing"] == 3
    assert "-" in result.format_table()


def test_query_vector_without_pose_counts_but_has_no_angle(tmp_path: Path) -> None:
    gt = _gt_file(tmp_path, [CLOSE, CLOSE])
    preds = {
        _key(1): Prediction([2.0, 0.0, 0.3], [0.0, 0.0, 1.0]),  # success, no pose
        _key(2): Prediction([2.0, 0.0, 0.3], [0.0, 0.0, 1.0], np.eye(4)),
    }
    result = evaluate(gt, preds)
    m = result.metrics
    assert (m["succ"], m["qwp"], m["n_query"]) == (100.0, 100.0, 2)
    # Only query 2 has an angle: g = (2, 0, 0), p = (0, 0, 1): pi / 2.
    assert m["angle"] == pytest.approx(math.pi / 2)
    assert result.rows[0].angle is None and result.counts["no_pose"] == 1


def test_score_query_needs_labels() -> None:
    unlabelled = VQ3DQuery(_key(1), "video-a", "scan-a")
    with pytest.raises(ValueError):
        score_query(unlabelled, Prediction([0.0, 0.0, 0.0]))


def _perfect_predictions(path: Path) -> dict[QueryKey, Prediction]:
    """World = box-1 centre; query frame at (1, 2, 3) rotated about z; its vector matches."""
    pose = _pose(ROT_Z90, [1.0, 2.0, 3.0])
    return {
        q.key: Prediction(q.box1.center_scan, ROT_Z90.T @ (q.box1.center_scan - pose[:3, 3]), pose)
        for q in load_vq3d(path).queries
    }


def test_perfect_prediction_on_val(ego4d_dir: Path, tmp_path: Path) -> None:
    submission = tmp_path / "submission.json"
    fill_vq3d_template(ego4d_dir / VQ3D, _perfect_predictions(ego4d_dir / VQ3D), submission)
    result = evaluate(ego4d_dir / VQ3D, submission)
    m = result.metrics
    assert (m["total"], m["n_world"], m["n_query"]) == (164, 164, 164)
    assert (m["succ"], m["succ_star"], m["qwp"]) == (100.0, 100.0, 100.0)
    assert m["l2"] == pytest.approx(0.0, abs=1e-12)
    assert m["angle"] == pytest.approx(0.0, abs=1e-6)
    assert result.split == "val" and result.counts["extra"] == 0


def test_invalid_predictions_are_counted_and_missing(ego4d_dir: Path, tmp_path: Path) -> None:
    submission = tmp_path / "submission.json"
    fill_vq3d_template(ego4d_dir / VQ3D, _perfect_predictions(ego4d_dir / VQ3D), submission)
    data = json.loads(submission.read_text())
    qsets = data["videos"][0]["clips"][0]["annotations"][1]["query_sets"]
    qsets["3"]["pred_3d_vec_world"] = [1.0, 2.0]  # wrong length: this query has no world vector
    qsets["1"]["query_frame_pose"][0][0] = float("nan")  # not finite: no pose, so no angle
    submission.write_text(json.dumps(data))  # json writes NaN, as a careless writer would
    result = evaluate(ego4d_dir / VQ3D, submission)
    m = result.metrics
    assert result.counts["invalid"] == 2 and result.counts["missing"] == 1
    assert (m["n_world"], m["n_query"]) == (163, 163)
    assert m["succ"] == pytest.approx(100.0 * 163 / 164)
    assert m["succ_star"] == pytest.approx(100.0)
    assert sum(r.angle is not None for r in result.rows) == 162


def test_a_huge_finite_prediction_is_invalid_not_an_overflow(
    ego4d_dir: Path, tmp_path: Path
) -> None:
    """1e308 is finite, but its squared distance is not: the query is counted invalid and the
    metrics stay finite and can be written (it ended in a JSON traceback)."""
    submission = tmp_path / "submission.json"
    fill_vq3d_template(ego4d_dir / VQ3D, _perfect_predictions(ego4d_dir / VQ3D), submission)
    data = json.loads(submission.read_text())
    qsets = data["videos"][0]["clips"][0]["annotations"][1]["query_sets"]
    qsets["3"]["pred_3d_vec_world"] = [1e308, 0.0, 0.0]
    qsets["1"]["query_frame_pose"][0][3] = -1e308
    submission.write_text(json.dumps(data))
    result = evaluate(ego4d_dir / VQ3D, submission)
    assert result.counts["invalid"] == 2
    assert all(v is None or math.isfinite(v) for v in result.metrics.values())
    out = tmp_path / "metrics.json"
    out.write_text(json.dumps(result.to_json(), allow_nan=False))  # the writer's strictness
    assert json.loads(out.read_text())["metrics"]["n_world"] == 163


def test_other_split_and_foreign_clips_refused(ego4d_dir: Path, tmp_path: Path) -> None:
    template = load_vq3d(ego4d_dir / TEMPLATE)
    test_sub = tmp_path / "test.json"
    fill_vq3d_template(template, {template.queries[0].key: Prediction([0.0, 0.0, 0.0])}, test_sub)
    with pytest.raises(InputError, match="split 'val'"):
        evaluate(ego4d_dir / VQ3D, test_sub)
    data = json.loads(test_sub.read_text())
    for video in data["videos"]:
        video["split"] = "val"
    relabelled = tmp_path / "relabelled.json"
    relabelled.write_text(json.dumps(data))
    with pytest.raises(InputError, match="clip_uid.*clips of the ground truth"):
        evaluate(ego4d_dir / VQ3D, relabelled)
    with pytest.raises(InputError, match="videos"):
        evaluate(ego4d_dir / VQ3D, {"videos": []})


def test_unlabelled_ground_truth_refused(ego4d_dir: Path) -> None:
    with pytest.raises(InputError, match="labelled"):
        evaluate(ego4d_dir / TEMPLATE, {})


def test_cli_end_to_end(ego4d_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    submission = tmp_path / "submission.json"
    preds = _perfect_predictions(ego4d_dir / VQ3D)
    del preds[next(iter(preds))]  # one query without a prediction
    fill_vq3d_template(ego4d_dir / VQ3D, preds, submission)
    out_json, out_csv = tmp_path / "out" / "metrics.json", tmp_path / "out" / "per_query.csv"
    argv = ["evaluate", "--annotations", str(ego4d_dir / VQ3D), "--predictions", str(submission)]
    assert main([*argv, "--json", str(out_json), "--per-query", str(out_csv)]) == 0
    printed = capsys.readouterr().out
    assert "Succ" in printed and "164 queries" in printed
    written = json.loads(out_json.read_text())
    assert written["metrics"]["total"] == 164 and written["metrics"]["n_world"] == 163
    assert written["metrics"]["succ"] == pytest.approx(100.0 * 163 / 164)
    assert written["counts"]["missing"] == 1 and written["split"] == "val"
    with out_csv.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 164
    assert rows[0]["l2"] == "" and rows[0]["success"] == "0"
    assert rows[1]["success"] == "1" and float(rows[1]["l2"]) == pytest.approx(0.0)
    # A bad input is one line on stderr and exit code 2.
    assert main(["evaluate", "--annotations", str(ego4d_dir / VQ3D), "--predictions", "x"]) == 2
    assert "egoloc evaluate: error: x: expected an existing file" in capsys.readouterr().err


def test_evaluation_does_not_import_torch() -> None:
    code = "import sys, egoloc.cli, egoloc.evaluation; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
