"""infer.py end to end on a tiny synthetic world: shards, merge, submission, metrics."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import pytest

from egoloc.cli import main as egoloc_main
from egoloc.data.ego4d.predictions import load_predictions
from egoloc.data.ego4d.vq3d import load_vq3d
from egoloc.pipeline import PipelineConfig

REPO = Path(__file__).resolve().parents[1]
TINY_WORLD = {
    "scenes": 1,
    "clips_per_scene": 2,
    "frames": 40,
    "queries_per_clip": 2,
    "difficulty": "easy",
    "width": 320,
    "height": 240,
    "renderings_per_scan": 24,
}


def _infer_module():
    spec = importlib.util.spec_from_file_location("infer", REPO / "infer.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["infer"] = module  # jsonargparse resolves main's annotations through it
    spec.loader.exec_module(module)
    return module


# a tiny randomly initialised detector and head: the plumbing under test does not depend on
# what the model has learnt
TINY_DETECTOR = dict(
    backbone="resnet18", weights=None, num_proposals=16, roi_size=4, min_size=120,
    max_size=160, fpn_channels=16, returned_layers=[1, 2], anchor_sizes=[8, 16, 32],
)  # fmt: skip
TINY_HEAD = dict(in_channels=16, channels=16, num_blocks=1, hidden=16, embed_dim=8, groups=4)
TINY_CROP = {"context": 4, "size": 32}


@pytest.fixture(scope="module")
def sharded_run(tmp_path_factory, write_random_model):
    """The embedded default's code path (no --data) on a tiny world, as two shards."""
    infer = _infer_module()
    infer.DEFAULT_WORLD = TINY_WORLD
    out = tmp_path_factory.mktemp("infer")
    model = write_random_model(out / "model.pt", TINY_DETECTOR, TINY_HEAD, TINY_CROP)
    first = run(infer, out=out, model=model, num_shards=2, shard_index=0)
    partial = run(infer, out=out, model=model, num_shards=2, merge=True)
    second = run(infer, out=out, model=model, num_shards=2, shard_index=1)
    merged = run(infer, out=out, model=model, num_shards=2, merge=True)
    return infer, out, model, first, partial, second, merged


def run(infer, **kwargs):
    """infer.main with the tiny model's random detector drawn the same way every time (its
    weights are part of the retrieval cache's key)."""
    import torch

    torch.manual_seed(0)
    return infer.main(**kwargs)


@pytest.mark.slow
def test_a_partial_run_is_never_passed_off_as_complete(sharded_run):
    _, out, _, first, partial, _, _ = sharded_run
    assert first["complete"] and "shard 0 of 2" in first["table"]
    assert not partial["complete"] and partial["missing_shards"] == [1]
    assert partial["predictions"].endswith("predictions.partial.json")
    assert "INCOMPLETE" in partial["table"]


@pytest.mark.slow
def test_merged_submission_validates_and_metrics_match_the_evaluator(sharded_run, tmp_path):
    _, out, _, _, _, _, merged = sharded_run
    assert merged["complete"] and merged["missing_shards"] == []
    submission = out / "predictions.json"
    gt = load_vq3d(out / "world" / "vq3d.json")
    # the submission is the answered file filled in place: same queries, same order
    assert [q.key for q in load_vq3d(submission).queries] == [q.key for q in gt.queries]
    preds = load_predictions(submission)
    assert not preds.invalid and set(preds.predictions) <= {q.key for q in gt.queries}
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {
        "succ",
        "succ_star",
        "l2",
        "angle",
        "qwp",
        "total",
        "n_world",
        "n_query",
    }
    assert metrics["total"] == len(gt.queries)
    own = tmp_path / "evaluate.json"
    code = egoloc_main(
        [
            "evaluate",
            "--annotations",
            str(out / "world" / "vq3d.json"),
            "--predictions",
            str(submission),
            "--json",
            str(own),
        ]
    )
    assert code == 0
    assert json.loads(own.read_text())["metrics"] == metrics
    # every clip was posed and registered (the model is random: its answers are not judged)
    for clip in (out / "work").glob("*/result.json"):
        record = json.loads(clip.read_text())
        assert record["failure"] is None and record["poses"]["registered"], record["poses"]


@pytest.mark.slow
def test_settings_change_reruns_only_localisation_and_cli_reports(sharded_run, capsys):
    infer, out, model, *_ = sharded_run
    work = out / "work"
    caches = sorted(work.glob("*/vq2d_scores.npz")) + sorted(work.glob("*/sfm/poses.npz"))
    stamps = [p.stat().st_mtime_ns for p in caches]
    base = PipelineConfig()
    config = dataclasses.replace(
        base, localization=dataclasses.replace(base.localization, aggregation="mean")
    )
    summary = run(infer, out=out, model=model, pipeline=config)  # infer + merge + report
    assert summary["complete"] and (out / "report.md").is_file()
    assert [p.stat().st_mtime_ns for p in caches] == stamps  # poses and scores came from cache
    assert "Succ" in (out / "report.md").read_text()
    code = infer.cli(["--out", str(out), "--merge", "true"])
    assert code == 0 and "Succ" in capsys.readouterr().out


def test_bad_dataset_and_shard_settings_are_clear_errors(tmp_path, capsys, write_random_model):
    infer = _infer_module()
    model = write_random_model(tmp_path / "model.pt", TINY_DETECTOR, TINY_HEAD, TINY_CROP)
    assert infer.cli(["--data", str(tmp_path / "nowhere"), "--model", str(model)]) == 2
    assert "nowhere" in capsys.readouterr().err
    # a missing model is told at once, before any world is made
    assert infer.cli(["--out", str(tmp_path / "o"), "--model", str(tmp_path / "none.pt")]) == 2
    assert "none.pt" in capsys.readouterr().err and not (tmp_path / "o" / "world").exists()
    from egoloc.errors import InputError
    from egoloc.stages.shards import shard

    with pytest.raises(InputError, match="shard_index"):
        shard(["a", "b"], 2, 2)
    assert shard(["c", "a", "b"], 2, 0) == ["a", "c"] and shard(["c", "a", "b"], 2, 1) == ["b"]


def test_a_clip_without_frames_is_named(tmp_path):
    from egoloc.data.frames import FrameSource
    from egoloc.errors import InputError
    from egoloc.pipeline import clip_frames

    with pytest.raises(InputError, match="frames of clip"):
        clip_frames(FrameSource(tmp_path), "clip-x")


def test_the_embedded_default_world_is_valid_and_small():
    """The other tests swap in a tinier world; the real default must still be one the
    generator accepts, and stay small enough for the 10-minute budget on 2 cores."""
    from egoloc.data.synthetic.settings import WorldSettings

    settings = WorldSettings(**_infer_module().DEFAULT_WORLD)
    assert settings.scenes * settings.clips_per_scene * settings.frames <= 300
    assert settings.width * settings.height <= 320 * 240


def test_a_missing_model_is_told_before_any_work(tmp_path):
    from egoloc.errors import InputError

    missing = tmp_path / "no-model.pt"
    with pytest.raises(InputError, match="no-model.pt.*an existing retrieval model checkpoint"):
        _infer_module().main(out=tmp_path / "out", model=missing)
    assert not (tmp_path / "out" / "world").exists()  # no world made, no SfM run
