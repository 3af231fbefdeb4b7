"""benchmarks/results.py: the results page regenerated from a small set of benchmark JSON
files (one of each kind of table), and a bad file named."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "results.py"
_spec = importlib.util.spec_from_file_location("results", _PATH)
assert _spec is not None and _spec.loader is not None
results = importlib.util.module_from_spec(_spec)
sys.modules["results"] = results  # its dataclasses resolve their module through it
_spec.loader.exec_module(results)


def _metrics(succ: float, l2: float, moved_l2: float) -> dict:
    return {
        "succ": succ, "succ_star": succ, "l2": l2, "angle": 0.5, "qwp": 100.0,
        "median_l2": l2 / 2, "over_1m": 3, "moved": {"mean_l2": moved_l2},
        "unmoved": {"mean_l2": 0.25},
    }  # fmt: skip


def _write(folder: Path, name: str, data: object) -> None:
    (folder / name).write_text(json.dumps(data))


def test_the_page_has_a_table_per_benchmark_with_its_command_and_seeds(tmp_path):
    data = tmp_path / "json"
    data.mkdir()
    _write(data, "vq3d_seed23.json", {
        "seed": 23, "machine": "x86_64, 2 CPU cores",
        "default": _metrics(77.8, 1.699, 3.9), "paper": _metrics(50.0, 2.588, 4.1),
        "decision_s_per_clip": {"default": 5.5, "paper": 0.0},
    })  # fmt: skip
    _write(data, "training_seed0.json", {
        "seed": 0, "proposal_recall": 0.785, "top1_accuracy": 0.424, "ap": 0.359,
        "num_proposals": 200, "at_paper_k": {"proposal_recall": 0.885}, "machine": "cpu",
    })  # fmt: skip
    _write(data, "ablations_default.json", {"decision": [
        {"variant": "clip consensus + the crop's place (default)", **_metrics(83.3, 0.15, 0.4)},
        {"variant": "network", "skipped": "no depth weights given"},
    ]})  # fmt: skip
    figures = {"images": 25, "posed": 25, "flagged": 0, "median_error_m": 0.0006,
               "p90_error_m": 0.0015, "max_error_m": 0.0025, "wrong_unflagged": 0,
               "seconds": 346.5, "cpu_seconds": 90.0}  # fmt: skip
    peer = {**figures, "posed": 0, "median_error_m": None, "cpu_seconds": None}
    _write(data, "real_renderings_2026-12-25.json",
           {"scans": {"scan_003": {"ours": figures, "peer": peer}}})  # fmt: skip
    _write(data, "mystery_1_2026-12-20.json", {"seed": 1, "speed": 2.5, "label": "x"})
    render = {"seed": 0, "frames": 60, "difficulty": "medium", "cpu_cores": 2}
    _write(data, "render_seed0.json", {**render, "median_center_error_rel": 0.000238})
    out = tmp_path / "docs" / "RESULTS.md"
    out.parent.mkdir()
    assert results.main(["--from", str(data), "--out", str(out)]) == 0
    page = out.read_text()
    # the known benchmarks in their order, the unknown one last
    heads = [line for line in page.splitlines() if line.startswith("## ")]
    assert heads == ["## vq3d", "## ablations", "## training", "## real_renderings", "## render",
                     "## mystery"]  # fmt: skip
    # a row per scan and pipeline, errors in millimetres
    assert "| scan_003 ours | 25 | 25 | 0 | 0.600 | 1.500 | 2.500 | 0 | 346.5 | 90.0 |" in page
    assert "| scan_003 peer | 25 | 0 | 0 | - | 1.500 | 2.500 | 0 | 346.5 | - |" in page
    # a command is the one that wrote the file: its settings read from the file
    assert (
        "2 CPU cores: `python benchmarks/render.py --seed 0 --frames 60 --difficulty medium "
        "--json render_seed0.json`" in page
    )
    assert "| 0 | 60 | - | - | - | - | - | 0.00024 | - |" in page
    # each file with its seed's role, the machine and the command that wrote it
    assert (
        "### `vq3d_seed23.json`, seed 23 (report), written " in page
        and ", x86_64, 2 CPU cores: `python benchmarks/vq3d.py --seed 23 --json vq3d_seed23.json`"
        in page
    )
    assert "Seeds: 7 tuning, 9 tuning, 10 check, 11 check, 23 report" in page
    # one row per configuration, the decision time read from the file's own entry
    row = "| default | 77.8 | 77.8 | 1.699 | 0.850 | 3 | 0.500 | 100.0 | 3.900 | 0.250 | 5.500 |"
    assert row in page
    assert "| paper | 50.0 |" in page
    # one row per file where the file is one measurement; a missing figure is a dash
    assert "| 0 | 0.785 | 0.424 | 0.359 | 200 | 0.885 | - | cpu |" in page
    assert "seed 0 (report), written" in page
    assert "`python benchmarks/training.py --seed 0 --json training_seed0.json`" in page
    # an ablation's skipped row says why; an unknown benchmark shows its top-level numbers
    assert "| decision: network | skipped: no depth weights given |" in page
    assert "| seed | seed | speed |" in page and "| 1 | 1 | 2.500 |" in page
    # a date in the file name is the figure's date (git keeps no modification times)
    assert "`mystery_1_2026-12-20.json`, seed 1, written 2026-12-20, machine not recorded" in page
    assert "generated" in page and "benchmarks/results.py --from json" in page
    assert not list(out.parent.glob(".*"))  # written atomically: no temporary file left


def test_a_file_that_is_not_a_json_object_is_named(tmp_path, capsys):
    (tmp_path / "vq3d_seed7.json").write_text("[1, 2]")
    assert results.main(["--from", str(tmp_path), "--out", str(tmp_path / "R.md")]) == 2
    err = capsys.readouterr().err.strip()
    assert "vq3d_seed7.json" in err and "a JSON object written by a benchmark" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "R.md").exists()
    assert results.main(["--from", str(tmp_path / "none"), "--out", str(tmp_path / "R.md")]) == 2
    assert "*.json" in capsys.readouterr().err
