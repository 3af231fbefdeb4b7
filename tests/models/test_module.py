"""SiameseModule through train.py's LightningCLI on the tiny world: fit (fast_dev_run), resume,
validate, export, load for retrieval, fine-tune; and the errors of mismatched files."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import os
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from lightning import Trainer
from torch.utils.data import DistributedSampler

from egoloc.errors import InputError
from egoloc.models.datamodule import VQ2DDataModule
from egoloc.models.detector import ProposalNet, save_detector_checkpoint
from egoloc.models.module import (
    OptimConfig,
    RetrievalModel,
    ScoreConfig,
    SiameseModule,
    export_checkpoint,
    load_retrieval_model,
    module_from_checkpoint,
)

REPO = Path(__file__).resolve().parents[2]


def train_main():
    spec = importlib.util.spec_from_file_location("egoloc_train", REPO / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


def write_config(tmp_path: Path, world: Path, detector_cfg, head_cfg, **trainer) -> Path:
    config = {
        "seed_everything": 0,
        "trainer": {
            "accelerator": "cpu",
            "devices": 1,
            "default_root_dir": str(tmp_path),
            "enable_model_summary": False,
            "log_every_n_steps": 1,
            "logger": {
                "class_path": "lightning.pytorch.loggers.CSVLogger",
                "init_args": {"save_dir": str(tmp_path / "logs")},
            },
            **trainer,
        },
        "model": {
            "detector": dataclasses.asdict(detector_cfg),
            "head": dataclasses.asdict(head_cfg),
            "crop": {"context": 4, "size": 32},
            "loss": {"proposals_per_sample": 8, "num_negatives": 6},
            "optim": {"lr": 0.01, "warmup_steps": 2, "milestones": [3]},
        },
        "data": {
            "train": [str(world)],
            "val": [str(world)],
            "test": [str(world)],
            "batch_size": 4,
            "crop_variants": 2,
        },
    }
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def head_checkpoint(
    model: SiameseModule, fingerprint: str, record: str = "detector_features"
) -> dict:
    """A checkpoint dict of ``model``'s settings and head, recording ``fingerprint`` as the
    detector it was trained on (``record``: ``detector_fingerprint`` in older checkpoints)."""
    return {
        "hyper_parameters": dict(model.hparams),
        "state_dict": {f"head.{k}": v for k, v in model.head.state_dict().items()},
        "egoloc": {record: fingerprint},
    }


def test_fit_fast_dev_run(tiny_world, tiny_configs, tmp_path):
    cfg = write_config(tmp_path, tiny_world, *tiny_configs)
    train_main()(
        ["fit", "--config", str(cfg), "--trainer.fast_dev_run", "1", "--data.cache", "none"]
    )


@pytest.mark.slow
def test_a_test_run_logs_the_official_vq2d_metrics(tiny_world, tiny_configs, tmp_path):
    """``train.py test``: beside the per-frame figures, the official VQ2D metrics of the
    one-pass retrieval over the test split, equal to ``egoloc evaluate-vq2d`` on the challenge
    file it wrote."""
    from egoloc.data.manifest import Manifest
    from egoloc.evaluation_vq2d import METRICS, evaluate_vq2d

    cfg = write_config(tmp_path, tiny_world, *tiny_configs, enable_progress_bar=False)
    train_main()(["test", "--config", str(cfg)])
    rows = [
        row
        for p in (tmp_path / "logs").rglob("metrics.csv")
        for row in csv.DictReader(p.open())
        if row.get("test/stAP25")
    ]
    assert len(rows) == 1 and rows[0]["test/top1_accuracy"]
    written = tmp_path / "vq2d_test" / "source_0" / "vq2d_predictions.json"
    official = evaluate_vq2d(Manifest.load(tiny_world).vq2d, written).metrics
    for name in METRICS:
        assert float(rows[0][f"test/{name}"]) == pytest.approx(official[name], abs=1e-6)


@pytest.mark.parametrize(
    ("flag", "message"),
    [
        ("--model.score.objectness_weight=1.5", "objectness_weight: expected a number in [0, 1]"),
        ("--model.optim.name=bad", 'name: expected "sgd" or "adamw"'),
        ("--trainer.devices=4096", "trainer: devices: expected at most"),
        ("--trainer.strategy=ddp_spawn", 'trainer: strategy: expected "ddp" or "auto"'),
        ("--trainer.strategy=ddp_notebook", 'trainer: strategy: expected "ddp" or "auto"'),
    ],
)
def test_a_refused_setting_is_one_line(tiny_world, tiny_configs, tmp_path, capsys, flag, message):
    cfg = write_config(tmp_path, tiny_world, *tiny_configs)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        train_main()(["validate", "--config", str(cfg), flag])
    assert exit_.value.code == 1
    errors = [e for e in capsys.readouterr().err.splitlines() if e.startswith("train.py: error: ")]
    assert len(errors) == 1 and message in errors[0], errors


@pytest.mark.slow
def test_fit_resume_validate_export_load_finetune(tiny_world, tiny_configs, tmp_path):
    main = train_main()
    ckpts = tmp_path / "ckpt"
    cfg = write_config(
        tmp_path,
        tiny_world,
        *tiny_configs,
        max_steps=2,
        val_check_interval=2,
        limit_val_batches=1,
        num_sanity_val_steps=0,
        enable_progress_bar=False,
        callbacks=[
            {
                "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                "init_args": {"dirpath": str(ckpts), "save_last": True},
            }
        ],
    )
    main(["fit", "--config", str(cfg)])
    first = torch.load(ckpts / "last.ckpt", weights_only=True)
    assert first["global_step"] == 2
    assert not any(k.startswith("detector.") for k in first["state_dict"])
    assert any(k.startswith("head.") for k in first["state_dict"])
    main(
        [
            "fit",
            "--config",
            str(cfg),
            "--trainer.max_steps",
            "3",
            "--ckpt_path",
            str(ckpts / "last.ckpt"),
        ]
    )
    resumed = torch.load(ckpts / "last.ckpt", weights_only=True)
    assert resumed["global_step"] == 3
    assert resumed["egoloc"]["train_seconds"] > first["egoloc"]["train_seconds"] > 0
    main(["validate", "--config", str(cfg), "--ckpt_path", str(ckpts / "last.ckpt")])
    metrics = (tmp_path / "logs").rglob("metrics.csv")
    text = "".join(p.read_text() for p in metrics)
    for name in ("train/loss", "val/top1_accuracy", "val/proposal_recall", "val/ap"):
        assert name in text

    model = load_retrieval_model(ckpts / "last.ckpt")
    assert isinstance(model, RetrievalModel) and not model.head.training
    head = {k[5:]: v for k, v in resumed["state_dict"].items() if k.startswith("head.")}
    torch.testing.assert_close(model.head.state_dict(), head)
    crops = torch.rand(2, 3, 32, 32)
    props = torch.randn(7, 16, 5, 5)
    scores = model.score(model.embed_crops(crops), props)
    assert scores.shape == (2, 7) and torch.all((scores >= 0) & (scores <= 1))

    slim = export_checkpoint(ckpts / "last.ckpt", tmp_path / "model.pt")
    assert slim.stat().st_size < (ckpts / "last.ckpt").stat().st_size
    exported = load_retrieval_model(slim)
    torch.testing.assert_close(
        exported.head.state_dict(),
        {k: v.half().float() if v.is_floating_point() else v for k, v in head.items()},
    )
    tuned = SiameseModule(*tiny_configs, init_from=str(slim))
    torch.testing.assert_close(tuned.head.state_dict(), exported.head.state_dict())


@pytest.mark.slow
@pytest.mark.parametrize("name", ["train_synthetic_cpu.yaml", "train_ego4d_paper.yaml"])
def test_the_shipped_configs_resume_from_the_latest_step(tiny_world, tiny_configs, tmp_path, name):
    """``--ckpt_path last.ckpt`` (the README's resume) must continue from the latest step even
    when validation stops improving after the first check: a learning rate of 1e-12 keeps
    val/top1_accuracy where it was, so a last.ckpt written only on improvement stays at step 2."""
    shipped = yaml.safe_load((REPO / "configs" / name).read_text())["trainer"]["callbacks"]
    callbacks = []
    for cb in shipped:
        if cb["class_path"].endswith("ModelCheckpoint"):
            args = dict(cb["init_args"], dirpath=str(tmp_path / "ckpt"))
            if "every_n_train_steps" in args:
                args["every_n_train_steps"] = 2
            callbacks.append({**cb, "init_args": args})
    assert any(cb["init_args"].get("save_last") for cb in callbacks)
    cfg = write_config(
        tmp_path,
        tiny_world,
        *tiny_configs,
        max_steps=4,
        val_check_interval=2,
        limit_val_batches=1,
        num_sanity_val_steps=0,
        enable_progress_bar=False,
        callbacks=callbacks,
    )
    train_main()(["fit", "--config", str(cfg), "--model.optim.lr", "1e-12"])
    last = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=True)
    assert last["global_step"] == 4


def test_optim_schedule():
    o = OptimConfig(lr=0.02, warmup_steps=4, milestones=(10, 20), gamma=0.1)
    assert [o.factor(s) for s in (0, 3, 9)] == [0.25, 1.0, 1.0]
    assert o.factor(10) == pytest.approx(0.1) and o.factor(25) == pytest.approx(0.01)


def test_rank_is_a_weighted_geometric_mean_of_similarity_and_objectness():
    similarity = torch.tensor([[0.25, 0.81, 0.5]])
    objectness = torch.tensor([1.0, 0.01, 0.5])
    torch.testing.assert_close(ScoreConfig(0.0).rank(similarity, objectness), similarity)
    # 0.25 ** 0.5 * 1 = 0.5; 0.81 ** 0.5 * 0.01 ** 0.5 = 0.09; agreeing values keep 0.5
    torch.testing.assert_close(
        ScoreConfig(0.5).rank(similarity, objectness), torch.tensor([[0.5, 0.09, 0.5]])
    )
    torch.testing.assert_close(ScoreConfig(1.0).rank(similarity, objectness), objectness[None])
    for bad in (-0.1, 1.5):
        with pytest.raises(InputError, match="objectness_weight"):
            ScoreConfig(bad)


def test_export_sets_the_objectness_weight(tiny_configs, tmp_path):
    det, head = tiny_configs
    model = SiameseModule(det, head)
    ckpt = head_checkpoint(model, model.detector.features_fingerprint)
    del ckpt["hyper_parameters"]["score"]  # a checkpoint from before the setting existed
    torch.save(ckpt, tmp_path / "old.ckpt")
    assert load_retrieval_model(tmp_path / "old.ckpt").score_config == ScoreConfig(0.0)
    fused = load_retrieval_model(
        export_checkpoint(tmp_path / "old.ckpt", tmp_path / "w.pt", None, 0.4)
    )
    assert fused.score_config == ScoreConfig(0.4)
    similarity, objectness = torch.rand(2, 5), torch.rand(5)
    torch.testing.assert_close(
        fused.score_config.rank(similarity, objectness), similarity**0.6 * objectness**0.4
    )
    with pytest.raises(InputError, match="objectness_weight"):
        export_checkpoint(tmp_path / "old.ckpt", tmp_path / "bad.pt", None, 2.0)
    assert not (tmp_path / "bad.pt").exists()


def test_a_head_follows_its_detector_features_not_the_rpn(tiny_configs, tmp_path):
    det, head = tiny_configs
    net = ProposalNet(det)
    first = save_detector_checkpoint(tmp_path / "det.pt", net)
    with torch.no_grad():  # the RPN trained again: the backbone and FPN, so p3, are the same
        for p in net.rpn.parameters():
            p.add_(0.5)
    again = save_detector_checkpoint(tmp_path / "det_rpn.pt", net)
    trained = SiameseModule(dataclasses.replace(det, weights=str(first)), head)
    moved = SiameseModule(dataclasses.replace(det, weights=str(again)), head)
    assert trained.detector.fingerprint != moved.detector.fingerprint  # the score caches' key
    assert trained.detector.features_fingerprint == moved.detector.features_fingerprint
    torch.save(head_checkpoint(moved, trained.detector.features_fingerprint), tmp_path / "h.pt")
    load_retrieval_model(tmp_path / "h.pt")
    # a checkpoint from before the features' record names the whole file, and is held to it
    old = head_checkpoint(moved, trained.detector.fingerprint, "detector_fingerprint")
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(InputError, match="detector_fingerprint.*another detector"):
        load_retrieval_model(tmp_path / "old.pt")
    old["egoloc"]["detector_fingerprint"] = moved.detector.fingerprint
    torch.save(old, tmp_path / "old.pt")
    load_retrieval_model(tmp_path / "old.pt")
    # another backbone is another detector
    with torch.no_grad():
        next(net.backbone.parameters()).add_(0.5)
    other = save_detector_checkpoint(tmp_path / "det_other.pt", net)
    refused = SiameseModule(dataclasses.replace(det, weights=str(other)), head)
    torch.save(head_checkpoint(refused, trained.detector.features_fingerprint), tmp_path / "o.pt")
    with pytest.raises(InputError, match="detector_features.*another detector"):
        load_retrieval_model(tmp_path / "o.pt")


def test_bad_checkpoints_are_refused(tiny_configs, tmp_path):
    det, head = tiny_configs
    with pytest.raises(InputError, match="existing model checkpoint"):
        load_retrieval_model(tmp_path / "missing.ckpt")
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="hyper_parameters"):
        load_retrieval_model(tmp_path / "other.pt")
    # a head trained on one detector, loaded with another detector's weights
    weights = save_detector_checkpoint(tmp_path / "det.pt", ProposalNet(det))
    det_file = dataclasses.replace(det, weights=str(weights))
    model = SiameseModule(det_file, head)
    ckpt = head_checkpoint(model, "0" * 64)
    torch.save(ckpt, tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="another detector"):
        load_retrieval_model(tmp_path / "mismatch.pt")
    # a head of another shape than its settings say
    ckpt["egoloc"]["detector_features"] = model.detector.features_fingerprint
    ckpt["hyper_parameters"]["head"] = {**ckpt["hyper_parameters"]["head"], "hidden": 64}
    torch.save(ckpt, tmp_path / "shape.pt")
    with pytest.raises(InputError, match="head weights"):
        load_retrieval_model(tmp_path / "shape.pt")
    with pytest.raises(InputError, match="in_channels"):
        SiameseModule(det, dataclasses.replace(head, in_channels=8, channels=8, groups=4))


def test_validation_reports_metrics_per_object_size(tiny_world, tiny_configs):
    """Every tiny-world box is 22 x 18 px (side 19.9): the 16-32 px group holds every frame,
    so its figures are the overall ones, and the empty groups are not reported."""
    from lightning import Trainer

    from egoloc.models.datamodule import VQ2DDataModule

    torch.manual_seed(0)
    module = SiameseModule(*tiny_configs)
    dm = VQ2DDataModule(val=[str(tiny_world)], batch_size=3, cache="none")
    trainer = Trainer(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False,
    )  # fmt: skip
    metrics = trainer.validate(module, datamodule=dm, verbose=False)[0]
    assert metrics["val/frames_16to32px"] == len(dm.datasets["val"])
    assert "val/frames_lt16px" not in metrics and "val/frames_ge32px" not in metrics
    for name in ("top1_accuracy", "proposal_recall"):
        assert metrics[f"val/{name}_16to32px"] == pytest.approx(metrics[f"val/{name}"])
        assert f"val/{name}_lt16px" not in metrics and f"val/{name}_ge32px" not in metrics


def test_each_evaluated_frame_is_counted_in_its_own_size_group(tiny_world, tiny_configs):
    """Three frames whose boxes fall in three groups: each frame's hit, recall and group are
    recorded side by side (what the per-size figures are computed from)."""
    from egoloc.models.datamodule import VQ2DDataModule
    from egoloc.models.labels import SIZE_GROUPS, retrieval_hits

    torch.manual_seed(0)
    module = SiameseModule(*tiny_configs)
    dm = VQ2DDataModule(val=[str(tiny_world)], batch_size=3, cache="none")
    dm.setup("validate")
    dm.attach(module.crop.context, module.crop.size)
    batch = next(iter(dm.val_dataloader()))
    batch["gt_box"] = torch.tensor([[40.0, 20, 62, 38], [0, 0, 100, 80], [10, 10, 20, 20]])
    with warnings.catch_warnings():  # self.log outside a Trainer only warns
        warnings.simplefilter("ignore")
        module._evaluate(batch, "val")
    out = module.detector(batch["image"])
    queries = module.head.embed(module.detector.crop_features(batch["crop"]))
    expected = []
    for b, group in enumerate(("16to32px", "ge32px", "lt16px")):
        with torch.no_grad():
            sim = torch.sigmoid(
                module.head.logits(queries[b : b + 1], module.head.embed(out.features[b]))
            )[0]
        hit, recalled, _ = retrieval_hits(
            module.score_config.rank(sim, out.objectness[b]), out.boxes[b], batch["gt_box"][b]
        )
        expected.append((hit, recalled, list(SIZE_GROUPS).index(group)))
    assert module._eval_frames == expected


FILLED = re.compile(r"feature cache: (\d+) frames \((\d+) computed here, process (\d+) of (\d+)")


def ddp_run(config: Path, *flags: str, timeout: float = 900) -> subprocess.CompletedProcess:
    """``train.py fit`` on two CPU processes (gloo); DDP starts the second by running the
    script again, so it cannot run inside pytest's process. The run is the leader of its own
    process group: past ``timeout`` the whole group is killed (no process is left behind) and
    the test fails; on return the group is checked to be empty within 10 s."""
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "train.py"), "fit", "--config", str(config)]
        + ["--trainer.devices", "2", "--trainer.strategy", "ddp", *flags],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        pytest.fail(f"train.py under DDP still running after {timeout} s:\n{stderr[-4000:]}")
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("a process of the DDP run was left running after it returned")
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def ddp_fit(config: Path, *flags: str) -> dict[int, tuple[int, int]]:
    """:func:`ddp_run`, which must succeed. Returns per process the training frames and those
    it ran the detector on (from its log line)."""
    run = ddp_run(config, *flags)
    assert run.returncode == 0, run.stderr[-4000:]
    found = FILLED.findall(run.stderr)
    assert {int(m[3]) for m in found} == {2}
    return {int(m[2]): (int(m[0]), int(m[1])) for m in found}


def logged(logs: Path) -> list[dict[str, str]]:
    """The rows of the newest metrics.csv under ``logs``."""
    newest = max(logs.rglob("metrics.csv"), key=lambda p: p.stat().st_mtime)
    with newest.open() as f:
        return list(csv.DictReader(f))


def _one_detector_config(tmp_path: Path, world: Path, configs: tuple, **trainer) -> Path:
    """A training config on a detector file of fixed random weights (seed 0) that every
    process of a run, and any check after it, loads alike."""
    det, head = configs
    torch.manual_seed(0)
    weights = save_detector_checkpoint(tmp_path / "det.pt", ProposalNet(det))
    return write_config(tmp_path, world, dataclasses.replace(det, weights=str(weights)), head,
                        **trainer)  # fmt: skip


@pytest.mark.slow
def test_two_processes_fill_the_cache_once_and_validate_as_one(tiny_world, tiny_configs, tmp_path):
    ckpts, cache = tmp_path / "ckpt", tmp_path / "cache"
    cfg = _one_detector_config(
        tmp_path,
        tiny_world,
        tiny_configs,
        max_steps=10,
        val_check_interval=10,
        check_val_every_n_epoch=None,
        num_sanity_val_steps=0,
        enable_progress_bar=False,
        callbacks=[
            {
                "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                "init_args": {"dirpath": str(ckpts), "save_last": True},
            }
        ],
    )
    flags = ("--model.optim.milestones", "[100]", "--data.val", f"[{tiny_world}]")
    filled = ddp_fit(cfg, *flags, "--data.cache", "disk", "--data.cache_dir", str(cache))
    # 8 frames in all, each through the detector once: each process ran it on its half
    assert filled == {0: (8, 4), 1: (8, 4)}
    assert len(list(cache.glob("frame-*/*.pt"))) == 8
    rows = logged(tmp_path / "logs")
    losses = [float(r["train/loss"]) for r in rows if r["train/loss"]]
    assert len(losses) == 10 and np.mean(losses[-3:]) < np.mean(losses[:3])
    val = [r for r in rows if r["val/ap"]][-1]
    # the processes' parts of the validation frames, pooled: each of the 16 frames once
    assert float(val["val/frames_16to32px"]) == 16
    last = ckpts / "last.ckpt"
    assert torch.load(last, weights_only=True)["global_step"] == 10
    assert [p.name for p in ckpts.glob("*.ckpt") if p.name != "last.ckpt"]  # one, not two

    # one process on the same weights gets the same figures
    dm = VQ2DDataModule(val=[str(tiny_world)], batch_size=4, cache="none")
    single = Trainer(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False
    ).validate(module_from_checkpoint(last), datamodule=dm, verbose=False)[0]
    for name in ("val/top1_accuracy", "val/proposal_recall", "val/ap"):
        assert single[name] == pytest.approx(float(val[name]), abs=1e-6), name
    assert isinstance(
        load_retrieval_model(export_checkpoint(last, tmp_path / "model.pt")), RetrievalModel
    )

    # resumed under DDP, with the memory cache: filled once again, half each
    filled = ddp_fit(
        cfg, *flags, "--trainer.max_steps", "12", "--ckpt_path", str(last), "--data.cache", "memory"
    )
    assert filled == {0: (8, 4), 1: (8, 4)}
    assert torch.load(last, weights_only=True)["global_step"] == 12


@pytest.mark.slow
@pytest.mark.parametrize("failing", [0, 1])
def test_a_damaged_cache_entry_read_by_one_process_ends_the_run_in_one_line(
    tiny_world, tiny_configs, tmp_path, failing
):
    """One process of two reads a damaged disk-cache entry in its first step, while the other
    is already waiting for it in the gradients' all-reduce: the run ends (every process, no
    hang) with a non-zero status and one line naming the file, not a traceback of gloo."""
    cache = tmp_path / "cache"
    cfg = _one_detector_config(
        tmp_path,
        tiny_world,
        tiny_configs,
        num_sanity_val_steps=0,
        enable_progress_bar=False,
        enable_checkpointing=False,
    )
    disk = ("--data.cache", "disk", "--data.cache_dir", str(cache))
    train_main()(["fit", "--config", str(cfg), "--trainer.max_steps", "1", *disk])  # filled
    entries = {int(p.stem): p for p in cache.glob("gt-*/*.pt")}
    # the samples the failing process reads in the first epoch (Lightning's sampler, seed 0)
    share = DistributedSampler(range(len(entries)), num_replicas=2, rank=failing, seed=0)
    damaged = [entries[i] for i in share]
    for path in damaged:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    run = ddp_run(cfg, "--trainer.max_steps", "4", *disk, timeout=120)
    assert run.returncode != 0
    assert "Traceback" not in run.stderr, run.stderr[-4000:]
    errors = [line for line in run.stderr.splitlines() if line.startswith("train.py: error:")]
    assert len(errors) == 1, run.stderr[-4000:]
    assert f"process {failing} of 2" in errors[0]
    assert any(str(path) in errors[0] for path in damaged), errors[0]


@pytest.mark.slow
def test_bf16_mixed_trains_the_head_on_cpu_from_a_float16_cache(tiny_world, tiny_configs, tmp_path):
    ckpts, cache = tmp_path / "ckpt", tmp_path / "cache"
    cfg = write_config(
        tmp_path,
        tiny_world,
        *tiny_configs,
        max_steps=8,
        precision="bf16-mixed",
        limit_val_batches=1,
        num_sanity_val_steps=0,
        enable_progress_bar=False,
        callbacks=[
            {
                "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                "init_args": {"dirpath": str(ckpts), "save_last": True},
            }
        ],
    )
    train_main()(
        ["fit", "--config", str(cfg), "--model.optim.milestones", "[100]"]
        + ["--data.cache", "disk", "--data.cache_dir", str(cache)]
    )
    losses = [float(r["train/loss"]) for r in logged(tmp_path / "logs") if r["train/loss"]]
    assert len(losses) == 8 and all(np.isfinite(losses))
    assert np.mean(losses[-3:]) < np.mean(losses[:3])
    entry = torch.load(next(cache.glob("frame-*/*.pt")), weights_only=True)
    assert entry["feats"].dtype == torch.float16 and entry["boxes"].dtype == torch.float32
    head = torch.load(ckpts / "last.ckpt", weights_only=True)["state_dict"]
    assert all(v.dtype == torch.float32 for k, v in head.items() if v.is_floating_point())


@pytest.mark.slow
def test_the_gpu_round_trains_its_detector_then_the_head(tmp_path, capsys):
    """configs/train_synthetic_gpu.yaml as it is (its wider detector and head, bf16-mixed), the
    one command on the CPU with its rounds and steps cut to two, on a tiny synthetic world: it
    writes a detector that loads and a head checkpoint that loads on it; the same command with
    ``--trainer.fast_dev_run`` then reuses the detector, and other rounds refuse it in one
    line."""
    from egoloc.data.synthetic.export import generate_world
    from egoloc.data.synthetic.settings import WorldSettings
    from egoloc.models.detector import read_checkpoint

    settings = WorldSettings(
        scenes=1, clips_per_scene=1, frames=12, queries_per_clip=3, width=160, height=120,
        renderings_per_scan=0,
    )  # fmt: skip
    world = generate_world(tmp_path / "world", 3, settings).root
    weights = tmp_path / "det.pt"
    cut = "{steps: 2, batch_size: 2, crop: 64, warmup_steps: 1, appearance_weight: %s}"
    command = (
        ["fit", "--config", str(REPO / "configs" / "train_synthetic_gpu.yaml")]
        + ["--trainer.accelerator", "cpu", "--trainer.max_steps", "2"]
        + ["--trainer.val_check_interval", "2", "--trainer.limit_val_batches", "1"]
        + ["--trainer.num_sanity_val_steps", "0", "--trainer.enable_progress_bar", "false"]
        + ["--trainer.default_root_dir", str(tmp_path)]
        + ["--trainer.logger.init_args.save_dir", str(tmp_path / "logs")]
        + ["--model.detector.weights", str(weights), "--data.batch_size", "4"]
        + ["--data.train", f"[{world}]", "--data.val", f"[{world}]"]
        + ["--detector_training.train", f"[{world}]", "--detector_training.val", f"[{world}]"]
    )
    rounds = ["--detector_training.rounds", f"[{cut % 0}, {cut % 0.5}]"]
    train_main()(command + rounds)
    assert not weights.with_name("det.pt.part").exists()
    recorded, _ = read_checkpoint(weights)
    assert [r["steps"] for r in recorded["training_rounds"]] == [2, 2]
    assert recorded["config"]["backbone"] == "timm:resnet18d"
    last = next((tmp_path / "logs").rglob("last.ckpt"))
    model = load_retrieval_model(last)
    assert model.detector.config.weights == str(weights) and model.head.config.embed_dim == 512

    written = weights.stat().st_mtime_ns
    train_main()(command + rounds + ["--trainer.fast_dev_run", "1"])  # reused, not trained again
    assert weights.stat().st_mtime_ns == written
    capsys.readouterr()
    with pytest.raises(SystemExit):
        train_main()(command + ["--detector_training.rounds", f"[{cut % 0}]"])
    error = capsys.readouterr().err.splitlines()[-1]
    assert error.startswith(
        f"train.py: error: {weights}: training_rounds: expected a detector the rounds"
    )
