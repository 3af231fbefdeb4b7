"""Faults and bad input, measured: mutated inputs, damaged caches and killed runs.

    python benchmarks/faults.py --seed S --json OUT [--mutations 500 --damages 50 --kills 50]
                                [--work DIR]

1. **Mutations.** Copies of the real Ego4D fixtures (``../shared/fixtures/ego4d``, as a
   dataset with a manifest) and of a tiny synthetic world get one random mutation each (a
   field removed, a wrong type, NaN or infinity, a huge number, a negative number, a reversed
   box, a frame number beyond the clip, a duplicated uid, a truncated or empty file, another
   encoding) and are read by what each command reads, in this process: ``egoloc evaluate``
   (its ``main``, exit code and stderr), ``infer.py``'s loading (``Manifest.load`` and
   ``Dataset.from_manifest``, as its ``main`` calls them), ``train.py``'s data loading
   (``VQ2DDataModule.setup("fit")``), ``egoloc prepare-ego4d``'s annotation and side files
   (its ``prepare``) and ``egoloc locate``'s inputs (the intrinsics file, the query photo,
   ``--query-box``, ``--at``). An outcome is a *clear error* (one line naming a
   file of the input), *accepted* (``mutations_skipped``: the reader skipped and counted the
   damaged record, or the field is one it does not read) or a *traceback* (any other
   exception, or an error that names no file: a bug).
2. **Cache damages.** The caches of a finished ``infer.py`` run (``poses.json``/``poses.npz``,
   the SfM step log and COLMAP database, ``vq2d_scores.npz``, the shard file), entries of a
   disk feature cache and an exported model are truncated, emptied or get flipped bytes; each
   is then read the way its stage reads it. *Detected*: the reader refuses it naming the
   file, or reports a cache miss (the stage recomputes); a damage that leaves the content
   read back identical (a flipped bit in a zip timestamp) counts as detected too. Anything
   else is a failure: read as valid, or a traceback.
3. **Kills.** ``infer.py`` (world making, poses, scoring, localisation, report),
   ``infer.py --merge true`` and ``egoloc locate`` run in a subprocess and get SIGKILL at a
   moment drawn evenly over an uninterrupted run's duration, then run again to the end. A
   resumed run is identical when its ``predictions.json`` / ``answer.json`` numbers equal the
   uninterrupted run's to the last bit (the pipeline is deterministic: SfM seeded and on one
   thread, the random model's weights saved); a moment after which the run had already ended
   is counted in ``kills_missed``, not as a kill, and drawn again within that run's duration;
   ``kills_read_partial`` counts the runs after which a final (non-temporary) file could not
   be read strictly, or whose rerun logged an unreadable file or crashed.
   ``train.py fit`` (the tiny model on the tiny world, a checkpoint every 2 steps) is killed
   the same way and resumed with ``--ckpt_path last.ckpt`` (from scratch when it was killed
   before its first checkpoint); it is identical when it ends at the same step. Its weights
   are not compared: a resumed epoch draws its batches anew, so they differ within noise.

The table is printed and the JSON written with the keys ``kills``,
``kills_resumed_identical``, ``kills_read_partial``, ``cache_damages``,
``cache_damages_detected``, ``mutations``, ``mutations_clear_error``, ``mutations_skipped``,
``tracebacks`` and ``failures`` (the first few of each kind, each with a command that
reproduces it), plus ``by_target`` counts and the time taken.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import json
import logging
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FIXTURES = Path(os.environ.get("EGOLOC_FIXTURES", REPO.parent / "shared" / "fixtures" / "ego4d"))
PYTHON = sys.executable
FIRST_FAILURES = 5  # failures kept per kind

# the smallest world whose clip pycolmap reconstructs and registers: every stage runs
WORLD: dict[str, Any] = dict(
    scenes=1, clips_per_scene=1, frames=40, queries_per_clip=2, difficulty="easy", width=320,
    height=240, renderings_per_scan=24,
)  # fmt: skip
# a tiny randomly initialised retrieval model: what is measured does not depend on its answers
TINY_DETECTOR: dict[str, Any] = dict(
    backbone="resnet18", weights=None, num_proposals=16, roi_size=4, min_size=120,
    max_size=160, fpn_channels=16, returned_layers=[1, 2], anchor_sizes=[8, 16, 32],
)  # fmt: skip
TINY_HEAD: dict[str, Any] = dict(
    in_channels=16, channels=16, num_blocks=1, hidden=16, embed_dim=8, groups=4
)
TINY_CROP = {"context": 4, "size": 32}

log = logging.getLogger("egoloc.benchmarks.faults")


class Tally:
    """Outcome counts per part and target, and the first failures of each kind."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self.by_target: dict[str, Counter[str]] = {}
        self.failures: list[dict[str, Any]] = []
        self._kinds: Counter[str] = Counter()

    def add(self, target: str, outcome: str, failure: dict[str, Any] | None = None) -> None:
        self.counts[outcome] += 1
        self.by_target.setdefault(target, Counter())[outcome] += 1
        if failure is not None:
            kind = f"{target}:{outcome}"
            self._kinds[kind] += 1
            if self._kinds[kind] <= FIRST_FAILURES:
                self.failures.append({"target": target, "outcome": outcome, **failure})


# ------------------------------------------------------------------------------ the worlds


def tiny_detector(folder: Path) -> dict[str, Any]:
    """The tiny detector's settings, its seeded random weights saved in ``folder`` (a
    detector without weights would be drawn anew by every process: no rerun could match)."""
    import torch

    from egoloc.models.detector import DetectorConfig, ProposalNet, save_detector_checkpoint

    path = folder / "detector.pt"
    if not path.is_file():
        torch.manual_seed(0)
        save_detector_checkpoint(path, ProposalNet(DetectorConfig(**TINY_DETECTOR)))
    return {**TINY_DETECTOR, "weights": str(path)}


def write_tiny_model(path: Path) -> Path:
    """A retrieval checkpoint of the tiny detector and a seeded randomly initialised head."""
    import torch

    from egoloc.models.siamese import HeadConfig, SiameseHead

    path.parent.mkdir(parents=True, exist_ok=True)
    detector = tiny_detector(path.parent)
    torch.manual_seed(0)
    head = SiameseHead(HeadConfig(**TINY_HEAD))
    hp = {"detector": detector, "head": TINY_HEAD, "crop": TINY_CROP}
    state = {f"head.{k}": v for k, v in head.state_dict().items()}
    torch.save({"hyper_parameters": hp, "state_dict": state}, path)
    return path


def make_world(folder: Path, seed: int) -> Path:
    """The tiny synthetic world (made once)."""
    from egoloc.data.synthetic.export import generate_world
    from egoloc.data.synthetic.settings import WorldSettings

    generate_world(folder, seed, WorldSettings(**WORLD))
    return folder


def make_fixture_dataset(folder: Path) -> Path:
    """The real Ego4D fixtures as a dataset folder with a manifest, and a submission of
    predictions for ``egoloc evaluate`` (each query answered with its own box centre)."""
    from egoloc.data.ego4d.predictions import Prediction, fill_vq3d_template
    from egoloc.data.ego4d.vq3d import load_vq3d
    from egoloc.utils.io import write_json

    folder.mkdir(parents=True, exist_ok=True)
    names = {
        "vq2d": "vq_val_vq3d.json",
        "vq3d": "vq3d_val.json",
        "mapping": "mapping_vq2d_to_vq3d_queries_annotations_val.json",
        "template": "vq3d_test_unannotated_template.json",
        "intrinsics": "scan_to_intrinsics_egoloc.json",
    }
    for name in [*names.values(), "geo_unict_3dscan_001.txt"]:
        shutil.copyfile(FIXTURES / name, folder / name)
    (folder / "renderings").mkdir(exist_ok=True)
    write_json(
        folder / "manifest.json",
        {
            "format": "egoloc-dataset",
            "version": 1,
            "name": "ego4d-fixtures",
            "split": "val",
            **names,
            "frames": {"root": "clips", "pattern": "{clip_uid}/{frame_number:06d}.jpg"},
            "renderings": {
                "unict_3dscan_001": {"list": "geo_unict_3dscan_001.txt", "images": "renderings"}
            },
        },
    )
    gt = load_vq3d(folder / names["vq3d"])
    eye = np.eye(4)
    predictions = {
        q.key: Prediction(world=q.box1.center_scan, query=np.array([0.0, 0.0, 1.0]), query_pose=eye)
        for q in gt.queries
        if q.is_annotated and q.box1 is not None
    }
    fill_vq3d_template(gt, predictions, folder / "predictions.json")
    return folder


# ------------------------------------------------------------------------------ mutations


def _walk(tree: Any, rng: random.Random) -> list[Any]:
    """A random path from the root: at each level stop with probability 1/4 (at a leaf
    always), else step into a random child."""
    path: list[Any] = []
    node = tree
    while isinstance(node, (dict, list)) and node and (not path or rng.random() > 0.25):
        key = rng.choice(list(node) if isinstance(node, dict) else range(len(node)))
        path.append(key)
        node = node[key]
    return path


def _get(tree: Any, path: list[Any]) -> Any:
    for key in path:
        tree = tree[key]
    return tree


def _index(tree: Any) -> dict[str, list[list[Any]]]:
    """Paths of the nodes some mutations need: numbers, boxes, frame numbers, lists of uid
    records."""
    found: dict[str, list[list[Any]]] = {"number": [], "box": [], "frame": [], "uid_list": []}
    stack: list[tuple[Any, list[Any]]] = [(tree, [])]
    while stack:
        node, path = stack.pop()
        if isinstance(node, dict):
            if {"x", "y", "width", "height"} <= node.keys():
                found["box"].append(path)
            for k, v in node.items():
                if "frame" in k and isinstance(v, int) and not isinstance(v, bool):
                    found["frame"].append([*path, k])
                stack.append((v, [*path, k]))
        elif isinstance(node, (int, float)) and not isinstance(node, bool):
            found["number"].append(path)
        elif isinstance(node, list):
            if node and isinstance(node[0], dict) and any(k.endswith("uid") for k in node[0]):
                found["uid_list"].append(path)
            stack.extend((v, [*path, i]) for i, v in enumerate(node))
    return found


JSON_MUTATIONS = (
    "remove", "wrong_type", "nan", "infinity", "huge", "negative", "reversed_box",
    "frame_beyond_clip", "duplicate_uid", "truncate", "empty", "encoding",
)  # fmt: skip
TEXT_MUTATIONS = ("remove", "nan", "infinity", "huge", "truncate", "empty", "encoding")


def _bytes_mutation(kind: str, data: bytes, rng: random.Random) -> bytes:
    if kind == "truncate":
        return data[: rng.randrange(max(len(data), 1))]
    if kind == "empty":
        return b""
    # encoding: UTF-16, or bytes that are not UTF-8 at a random place
    if rng.random() < 0.5:
        return data.decode("utf-8").encode("utf-16")
    at = rng.randrange(max(len(data), 1))
    return data[:at] + b"\xff\xfe\xc3" + data[at:]


def mutate_json(text: str, index: dict[str, list[list[Any]]], rng: random.Random) -> tuple:
    """One random mutation of a JSON document: ``(kind, where, new bytes)``."""
    kind = rng.choice(JSON_MUTATIONS)
    if kind in ("truncate", "empty", "encoding"):
        return kind, "file", _bytes_mutation(kind, text.encode(), rng)
    tree = json.loads(text)
    needs = {"reversed_box": "box", "frame_beyond_clip": "frame", "duplicate_uid": "uid_list"}
    if kind in needs and not index[needs[kind]]:
        kind = "wrong_type"
    numeric = kind in ("nan", "infinity", "huge", "negative") and rng.random() < 0.7
    if numeric and index["number"]:  # most of these hit a number, the others any node
        path = list(rng.choice(index["number"]))
    elif kind in needs:
        path = list(rng.choice(index[needs[kind]]))
    else:
        path = _walk(tree, rng)
        if not path:  # the root itself
            return "wrong_type", "root", b"[]"
    parent, key = _get(tree, path[:-1]), path[-1]
    value = parent[key]
    if kind == "remove":
        del parent[key]
    elif kind == "wrong_type":
        options = ["text", 7, 2.5, [1, 2], {"a": 1}, None, True]
        parent[key] = rng.choice([o for o in options if type(o) is not type(value)])
    elif kind == "nan":
        parent[key] = math.nan
    elif kind == "infinity":
        parent[key] = rng.choice([math.inf, -math.inf])
    elif kind == "huge":
        parent[key] = rng.choice([1e308, -1e308, 10**30])
    elif kind == "negative":
        parent[key] = -abs(value) - 1 if isinstance(value, (int, float)) else -1
    elif kind == "reversed_box":
        side = rng.choice(["width", "height"])
        value[side] = -abs(float(value[side])) - 1.0
    elif kind == "frame_beyond_clip":
        parent[key] = value + 10**6
    elif kind == "duplicate_uid":
        value.append(json.loads(json.dumps(rng.choice(value))))
    where = "/".join(map(str, path))
    return kind, where, json.dumps(tree).encode()


def mutate_text(text: str, rng: random.Random) -> tuple:
    """One random mutation of a whitespace-separated text file (the renderings list)."""
    kind = rng.choice(TEXT_MUTATIONS)
    if kind in ("truncate", "empty", "encoding"):
        return kind, "file", _bytes_mutation(kind, text.encode(), rng)
    lines = text.splitlines()
    i = rng.randrange(len(lines))
    tokens = lines[i].split()
    j = rng.randrange(len(tokens))
    if kind == "remove":
        del tokens[j]
    else:
        tokens[j] = {"nan": "nan", "infinity": rng.choice(["inf", "-inf"]), "huge": "1e308"}[kind]
    lines[i] = " ".join(tokens)
    return kind, f"line {i + 1} token {j + 1}", ("\n".join(lines) + "\n").encode()


def classify(call: Callable[[], Any], names: list[str]) -> tuple[str, str]:
    """``(outcome, detail)`` of reading a mutated input: ``clear_error`` (an egoloc error of
    one line naming one of ``names``), ``skipped`` (accepted) or ``traceback``."""
    from egoloc.errors import EgolocError

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            call()
    except EgolocError as e:
        message = str(e)
        if "\n" not in message and any(n in message for n in names):
            return "clear_error", message
        return "traceback", f"an error naming no file or of several lines: {message!r}"
    except _CommandError as e:
        return "clear_error", str(e)
    except Exception:  # noqa: BLE001 (any other exception is what this counts)
        return "traceback", traceback.format_exc(limit=-3)
    return "skipped", ""


def _quiet() -> None:
    """Silence egoloc's logs: the readers' warnings about bad input are expected here."""
    logging.getLogger("egoloc").setLevel(logging.CRITICAL)


class _CommandError(Exception):
    """A command that ended with its one-line error (exit code 2)."""


def _evaluate(annotations: Path, predictions: Path, out: Path) -> None:
    from egoloc.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(
            [
                "evaluate",
                "--annotations",
                str(annotations),
                "--predictions",
                str(predictions),
                "--json",
                str(out),
            ]
        )
    _quiet()  # the command set its own logging up
    lines = [line for line in err.getvalue().splitlines() if "error:" in line]
    if code == 2 and len(lines) == 1 and ".json" in lines[0]:
        raise _CommandError(lines[0])
    if code != 0:
        raise RuntimeError(f"exit code {code}: {err.getvalue()[-500:]}")
    json.loads(out.read_text())  # the metrics file must be valid JSON


def _infer_inputs(root: Path) -> None:
    from egoloc.data.manifest import Manifest
    from egoloc.pipeline import Dataset

    Dataset.from_manifest(Manifest.load(root)).clips()


def _train_inputs(root: Path) -> None:
    from egoloc.models.datamodule import VQ2DDataModule

    VQ2DDataModule(train=[str(root)], val=[str(root)]).setup("fit")


def _prepare_inputs(root: Path) -> None:
    """``egoloc prepare-ego4d --split val`` with the fixtures as its annotation and side files
    (``--vq2d``, ``--vq3d``, ``--mapping``, ``--intrinsics``); the download has no videos, so
    each clip is reported as failed, after every file has been read."""
    from egoloc.prepare.command import PrepareOptions, prepare

    options = PrepareOptions(
        ego4d=root, split="val", out=root / "prepared", progress=False,
        vq2d=root / "vq_val_vq3d.json", vq3d=root / "vq3d_val.json",
        mapping=root / "mapping_vq2d_to_vq3d_queries_annotations_val.json",
        intrinsics=root / "scan_to_intrinsics_egoloc.json", renderings=root / "renderings",
    )  # fmt: skip
    prepare(options)


def _locate_inputs(folder: Path) -> None:
    """``egoloc locate``'s readers of ``--at``, ``--query-box`` (the two lines of
    ``args.txt``), ``--query`` (``photo.png``) and ``--intrinsics`` (``intrinsics.json``)."""
    from egoloc.locate.inputs import load_intrinsics, load_query_photo, parse_box, parse_time

    # bytes that are not UTF-8 reach a command line as Python decodes argv: escaped
    lines = (folder / "args.txt").read_text(errors="surrogateescape").splitlines() + ["", ""]
    at, box = lines[0], lines[1]
    parse_time(at)
    load_query_photo(folder / "photo.png", parse_box(box))
    load_intrinsics(folder / "intrinsics.json", 320, 240)


def mutation_targets(fixtures: Path, world: Path, locate_dir: Path) -> list[dict[str, Any]]:
    """What is mutated and the reader of each: ``{"name", "folder", "file", "read"}``; the
    reader takes the mutated copy of ``folder``."""
    f = fixtures
    # every file infer.py reads (the template is read only without annotations)
    unread = ("predictions.json", "vq3d_test_unannotated_template.json")
    fixture_files = [p.name for p in sorted(f.glob("*.*")) if p.name not in unread]
    world_files = ["manifest.json", "vq2d.json", "vq3d.json", "mapping.json"]
    world_files += [
        str(p.relative_to(world)) for p in sorted(world.glob("scans/*/renderings.txt"))[:1]
    ]
    targets = [
        {"name": "evaluate", "folder": f, "file": "vq3d_val.json",
         "read": lambda d: _evaluate(d / "vq3d_val.json", d / "predictions.json", d / "m.json")},
        {"name": "evaluate", "folder": f, "file": "predictions.json",
         "read": lambda d: _evaluate(d / "vq3d_val.json", d / "predictions.json", d / "m.json")},
    ]  # fmt: skip
    targets += [{"name": "infer", "folder": f, "file": n, "read": _infer_inputs}
                for n in fixture_files]  # fmt: skip
    targets += [{"name": "infer", "folder": world, "file": n, "read": _infer_inputs}
                for n in world_files]  # fmt: skip
    targets += [{"name": "train", "folder": world, "file": n, "read": _train_inputs}
                for n in ("manifest.json", "vq2d.json")]  # fmt: skip
    targets += [{"name": "prepare", "folder": f, "file": n, "read": _prepare_inputs}
                for n in fixture_files if n.endswith(".json") and n != "manifest.json"]  # fmt: skip
    # the options --at and --query-box are named by their flags
    targets += [{"name": "locate", "folder": locate_dir, "file": n, "read": _locate_inputs,
                 "names": ["--at", "--query-box"] if n == "args.txt" else []}
                for n in ("intrinsics.json", "args.txt", "photo.png")]  # fmt: skip
    return targets


def _copy_dataset(src: Path, dst: Path, mutated: str) -> None:
    """A copy of ``src`` whose JSON/text files are copies and whose large folders (frames,
    renderings, ground truth) are links, so a mutation costs milliseconds."""
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if p.is_dir():
            if (src / mutated).is_relative_to(p):
                _copy_dataset(p, dst / p.name, str((src / mutated).relative_to(p)))
            else:
                (dst / p.name).symlink_to(p.resolve(), target_is_directory=True)
        else:
            shutil.copyfile(p, dst / p.name)


def run_mutations(
    count: int, rng: random.Random, fixtures: Path, world: Path, work: Path, tally: Tally
) -> None:
    """``count`` mutations spread evenly over the targets (see the module docstring)."""
    from tqdm.auto import tqdm

    locate_dir = _locate_inputs_folder(work / "locate-inputs", world)
    targets = mutation_targets(fixtures, world, locate_dir)
    texts = {
        (str(t["folder"]), t["file"]): (t["folder"] / t["file"]).read_text(errors="replace")
        for t in targets
    }
    indexes = {k: _index(json.loads(v)) for k, v in texts.items() if k[1].endswith(".json")}
    scratch = work / "mutated"
    for i in tqdm(range(count), desc="mutations", unit="input"):
        target = targets[i % len(targets)]
        key = (str(target["folder"]), target["file"])
        if target["file"].endswith(".json"):
            kind, where, data = mutate_json(texts[key], indexes[key], rng)
        elif target["file"].endswith(".png"):
            kind, where = "damaged image", "file"
            data = bytearray((target["folder"] / target["file"]).read_bytes())
            damage_bytes(data, rng)
        else:
            kind, where, data = mutate_text(texts[key], rng)
        _copy_dataset(target["folder"], scratch, target["file"])
        (scratch / target["file"]).write_bytes(data)
        names = [Path(target["file"]).name, str(scratch), *target.get("names", [])]
        outcome, detail = classify(functools.partial(target["read"], scratch), names)
        failure = None
        if outcome == "traceback":
            keep = work / "failures" / f"mutation-{i:04d}"
            shutil.copytree(scratch, keep, symlinks=True)
            failure = {
                "mutation": kind,
                "file": target["file"],
                "where": where,
                "detail": detail[-1500:],
                "reproduce": f"{target['name']} reading {keep} (see benchmarks/faults.py "
                f"mutation_targets)",
            }
        tally.add(f"mutation:{target['name']}:{target['file']}", outcome, failure)


def _locate_inputs_folder(folder: Path, world: Path) -> Path:
    """A query photo and an intrinsics file for ``egoloc locate``'s readers."""
    import cv2

    from egoloc.data.manifest import Manifest
    from egoloc.geometry.camera import Camera
    from egoloc.utils.io import write_json

    folder.mkdir(parents=True, exist_ok=True)
    manifest = Manifest.load(world)
    clip = sorted(p.name for p in manifest.frames.root.iterdir())[0]
    frame = manifest.frames.read(clip, manifest.frames.frame_numbers(clip)[0])
    cv2.imwrite(str(folder / "photo.png"), cv2.cvtColor(frame[:100, :100], cv2.COLOR_RGB2BGR))
    (folder / "args.txt").write_text("3.5\n8,8,60,60\n")  # --at, --query-box
    write_json(folder / "intrinsics.json", Camera.pinhole(300, 300, 160, 120, 320, 240).to_dict())
    return folder


# ------------------------------------------------------------------------------ cache damages


def damage(path: Path, rng: random.Random) -> str:
    """Truncate, empty, or flip 1-4 random bits of ``path`` in place; what was done."""
    data = bytearray(path.read_bytes())
    kind = damage_bytes(data, rng)
    path.write_bytes(bytes(data))
    return kind


def damage_bytes(data: bytearray, rng: random.Random) -> str:
    """Truncate, empty, or flip 1-4 random bits of ``data`` in place; what was done."""
    kind = rng.choice(["truncate", "empty", "flip", "flip"])
    if kind == "truncate" and len(data) > 1:
        del data[rng.randrange(1, len(data)) :]
    elif kind == "empty":
        data.clear()
    else:
        kind = "flip"
        for _ in range(rng.randint(1, 4)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    return kind


def _same(a: Any, b: Any) -> bool:
    """Whether two read-back caches hold the same content (arrays compared bit for bit)."""
    import dataclasses

    import torch

    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(
            _same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, True)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    try:
        return bool(a == b)
    except Exception:  # noqa: BLE001 (objects without a plain equality are not the same)
        return False


def cache_targets(run_out: Path, work: Path) -> list[dict[str, Any]]:
    """The cache files and how their stage reads them: ``{"name", "folder", "file",
    "read"}``; ``read(folder)`` returns the content, or ``None`` for a cache miss."""
    from egoloc.geometry.sfm.record import ClipPoses
    from egoloc.retrieval.scoring import _load_cache
    from egoloc.stages.shards import merge_shards

    clip = next(p for p in sorted((run_out / "work").iterdir()) if p.is_dir())
    sfm = clip / "sfm"
    scores = clip / "vq2d_scores.npz"
    with np.load(scores) as z:  # the arrays score_clip asks for: their names and shapes
        key = str(z["key"])
        arrays = {n: np.zeros_like(z[n]) for n in z.files if n not in ("key", "done")}

    def poses(d: Path) -> Any:
        return ClipPoses.load(d)

    def steps(d: Path) -> Any:
        from egoloc.geometry.sfm.steps import StepLog
        from egoloc.utils.io import read_json

        key = read_json(sfm / "sfm" / "state.json", checksum=True)["key"]  # the undamaged one
        state = StepLog(d, key).state
        return None if state == {"key": key, "done": {}} else state  # afresh: recomputed

    def database(d: Path) -> Any:
        from egoloc.geometry.sfm.database import database_digest, database_intact

        path = d / "database.db"
        return database_digest(path) if database_intact(path) else None

    def merged(d: Path) -> Any:
        predictions, clips, missing = merge_shards(d, 1)
        return None if missing else (predictions, clips)

    targets = [
        {"name": "poses", "folder": sfm, "file": "poses.json", "read": poses},
        {"name": "poses", "folder": sfm, "file": "poses.npz", "read": poses},
        {"name": "sfm-steps", "folder": sfm / "sfm", "file": "state.json", "read": steps,
         "only": ["state.json"]},
        {"name": "sfm-database", "folder": sfm / "sfm", "file": "database.db", "read": database,
         "only": ["database.db", "database.db.seal"]},
        {"name": "scores", "folder": clip, "file": "vq2d_scores.npz",
         "read": lambda d: _load_cache(d / "vq2d_scores.npz", key, arrays),
         "only": ["vq2d_scores.npz"]},
        {"name": "shard", "folder": run_out, "file": "shards/shard-000-of-001.json",
         "read": merged, "only": ["shards"]},
    ]  # fmt: skip
    targets += _feature_cache_targets(work / "feature-cache")
    targets += _model_targets(work / "models")
    return targets


def _feature_cache_targets(folder: Path) -> list[dict[str, Any]]:
    """A disk feature cache with two entries, read back by ``FeatureCache.get``."""
    import torch

    from egoloc.data.feature_cache import FeatureCache

    fingerprints = {"frame": "f0", "crop": "c0"}
    cache = FeatureCache(fingerprints, folder, "float16")
    torch.manual_seed(0)
    cache.put("frame/clip__12", {"feat": torch.randn(16, 16, 4, 4), "boxes": torch.rand(16, 4)})
    cache.put("crop/q0__3", {"feat": torch.randn(1, 16, 4, 4)})
    return [
        {"name": "feature-cache", "folder": folder, "file": str(cache._file(n).relative_to(folder)),
         "read": lambda d, n=n: FeatureCache(fingerprints, d, "float16").get(n)}
        for n in ("frame/clip__12", "crop/q0__3")
    ]  # fmt: skip


def _model_targets(folder: Path) -> list[dict[str, Any]]:
    """A retrieval model written the way a run writes one (``egoloc export-model``'s
    format, by ``torch.save``), read back by ``load_retrieval_model``."""
    from egoloc.models.module import load_retrieval_model

    folder.mkdir(parents=True, exist_ok=True)
    write_tiny_model(folder / "model.pt")

    def read(d: Path) -> Any:
        return load_retrieval_model(d / "model.pt").state_dict()

    return [{"name": "model", "folder": folder, "file": "model.pt", "read": read}]


def run_damages(count: int, rng: random.Random, run_out: Path, work: Path, tally: Tally) -> None:
    """``count`` damages spread evenly over the cache files (see the module docstring)."""
    from tqdm.auto import tqdm

    from egoloc.errors import InputError

    targets = cache_targets(run_out, work)
    originals = [t["read"](_scratch_copy(t, work / "damaged")) for t in targets]
    for i in tqdm(range(count), desc="damages", unit="file"):
        target, original = targets[i % len(targets)], originals[i % len(targets)]
        scratch = _scratch_copy(target, work / "damaged")
        kind = damage(scratch / target["file"], rng)
        try:
            read = target["read"](scratch)
        except InputError as e:
            outcome = "detected" if target["file"].split("/")[-1] in str(e) else "unnamed"
            detail = str(e)
        except Exception:  # noqa: BLE001 (any other exception is a failure)
            outcome, detail = "traceback", traceback.format_exc(limit=-3)
        else:
            outcome = "detected" if read is None or _same(read, original) else "read_as_valid"
            detail = "a cache miss" if read is None else "read back"
        failure = None
        if outcome != "detected":
            keep = work / "failures" / f"damage-{i:04d}"
            shutil.copytree(scratch, keep, symlinks=True)
            failure = {"damage": kind, "file": target["file"], "detail": detail[-1500:],
                       "reproduce": f"read {keep / target['file']} as the {target['name']} "
                       f"stage does (benchmarks/faults.py cache_targets)"}  # fmt: skip
        tally.add(f"damage:{target['name']}:{Path(target['file']).name}", outcome, failure)


def _scratch_copy(target: dict[str, Any], scratch: Path) -> Path:
    """A fresh copy of the target's folder (only the named entries when ``only`` is set)."""
    if scratch.exists():
        shutil.rmtree(scratch)
    src: Path = target["folder"]
    names = target.get("only")
    if names is None:
        shutil.copytree(src, scratch, symlinks=True)
    else:
        scratch.mkdir(parents=True)
        for n in names:
            (shutil.copytree if (src / n).is_dir() else shutil.copyfile)(src / n, scratch / n)
    return scratch


# ------------------------------------------------------------------------------ kills


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHONHASHSEED="0", PYTHONPATH=str(REPO))
    env.pop("EGOLOC_FIXTURES", None)
    return env


def run_command(argv: list[str], log_path: Path, kill_after: float | None = None) -> dict:
    """Run ``argv`` (in the repository); with ``kill_after``, SIGKILL it then.

    Returns:
        ``{"code", "seconds", "killed", "log"}``.
    """
    t = time.perf_counter()
    with open(log_path, "w") as f:
        proc = subprocess.Popen(argv, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, env=_env())
        try:
            code = proc.wait(timeout=kill_after)
            killed = False
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            code, killed = proc.wait(), True
    return {
        "code": code,
        "seconds": time.perf_counter() - t,
        "killed": killed,
        "log": log_path.read_text(errors="replace"),
    }


_STEP = re.compile(r"step \d+/\d+: (\w+)")


def _stage_at_kill(text: str) -> str:
    """The stage a killed run's log was in: its last ``step k/n: name`` line, else what its
    last lines show (world making, training, the merge's output), else ``start``."""
    stage = "start"
    for line in text.splitlines():
        step = _STEP.search(line)
        if step:
            stage = step.group(1)
        elif "synth" in line or "making the" in line:
            stage = "world"
        elif "caching" in line or "Epoch" in line or "Trainer" in line:
            stage = "training"
        elif "wrote" in line:
            stage = "writing"
    return stage


def _answer_numbers(path: Path, out: Path) -> Any:
    """What a rerun must reproduce: the submission's or the answer's content without the
    timings (which differ between runs by nature), its output folder written as ``{out}``."""
    if path.suffix == ".ckpt":  # training: the resumed run must end at the same step
        import torch

        return torch.load(path, map_location="cpu", weights_only=True)["global_step"]
    data = json.loads(path.read_text().replace(str(out), "{out}"))
    if isinstance(data, dict):
        data = {k: v for k, v in data.items() if k not in ("timings", "seconds", "out")}
    return data


def _max_difference(a: Any, b: Any) -> float | None:
    """The largest absolute difference between the numbers of two JSON values of the same
    shape (``None`` when their shapes differ)."""
    if isinstance(a, dict) and isinstance(b, dict) and a.keys() == b.keys():
        values = [_max_difference(a[k], b[k]) for k in a]
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        values = [_max_difference(x, y) for x, y in zip(a, b, strict=True)]
    elif isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return abs(float(a) - float(b))
    else:
        return 0.0 if a == b else None
    known = [v for v in values if v is not None]
    return None if len(known) < len(values) else max(known, default=0.0)


def _strict_check(folder: Path) -> list[str]:
    """The final (non-temporary) files under ``folder`` that cannot be read strictly."""
    bad = []
    for p in folder.rglob("*"):
        if not p.is_file() or p.name.startswith(".") or "world" in p.parts[len(folder.parts) :]:
            continue
        try:
            if p.suffix == ".json":
                json.loads(p.read_text())
            elif p.suffix in (".ckpt", ".pt"):
                import torch

                torch.load(p, map_location="cpu", weights_only=True)
            elif p.suffix == ".npz":
                with np.load(p, allow_pickle=False) as z:
                    for k in z.files:
                        z[k]
        except Exception:  # noqa: BLE001 (unreadable is what is counted)
            bad.append(str(p))
    return bad


def kill_jobs(work: Path, world: Path, model: Path, seed: int) -> list[dict[str, Any]]:
    """The commands killed: each ``{"name", "commands", "answer"}`` in a fresh folder."""
    import cv2

    from egoloc.data.ego4d.vq2d import load_vq2d
    from egoloc.data.manifest import Manifest
    from egoloc.data.video import write_video

    manifest = Manifest.load(world)
    queries = load_vq2d(manifest.vq2d).by_key.values()
    if not queries:
        raise SystemExit(f"the world of this seed has no valid query ({world}): take another")
    query = max(queries, key=lambda q: len(q.response_track))
    clip = query.key.clip_uid
    frames = [manifest.frames.read(clip, f) for f in manifest.frames.frame_numbers(clip)]
    inputs = work / "locate-video"
    inputs.mkdir(parents=True, exist_ok=True)
    video = write_video(frames, inputs / "walk.mp4", fps=5)
    x1, y1, x2, y2 = np.round(query.visual_crop.xyxy).astype(int)
    crop = frames[query.visual_crop.frame_number][y1:y2, x1:x2]
    cv2.imwrite(str(inputs / "photo.png"), cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
    synth = [PYTHON, "-m", "egoloc.cli", "synth", "--out", "{out}/world", "--seed", str(seed),
             "--scenes", "1", "--clips-per-scene", "1", "--frames", "40",
             "--queries-per-clip", "2", "--difficulty", "easy", "--size", "320x240",
             "--renderings", "24"]  # fmt: skip
    infer = [PYTHON, "infer.py", "--data", "{out}/world", "--out", "{out}", "--model", str(model),
             *SFM_ONE_THREAD]  # fmt: skip
    config = _train_config(inputs / "train.yaml", world)
    train = [PYTHON, "train.py", "fit", "--config", str(config),
             "--trainer.default_root_dir", "{out}"]  # fmt: skip
    locate = [PYTHON, "-m", "egoloc.cli", "locate", "--video", str(video), "--query",
              str(inputs / "photo.png"), "--out", "{out}", "--model", str(model),
              "--at_frame", str(query.query_frame), *SFM_ONE_THREAD]  # fmt: skip
    return [
        {"name": "infer", "commands": [synth, infer], "answer": "predictions.json"},
        {"name": "merge", "commands": [[*infer, "--merge", "true"]], "answer": "predictions.json",
         "start_from": "infer"},
        {"name": "locate", "commands": [locate], "answer": "answer.json"},
        {"name": "train", "commands": [train], "answer": LAST_CKPT, "resume": "--ckpt_path"},
    ]  # fmt: skip


LAST_CKPT = "checkpoints/last.ckpt"
# pycolmap's multi-threaded mapper and bundle adjustment are not bit-reproducible (the order in
# which threads finish changes the sums); with one thread and its seed SfM is
SFM_ONE_THREAD = ["--pipeline.sfm.num_threads", "1"]
TRAIN_STEPS = 12
MISSED_REDRAWS = 3  # a moment after the run's end is drawn again, up to this many times


def _train_config(path: Path, world: Path) -> Path:
    """``train.py fit``'s settings: the tiny model on the tiny world, a checkpoint every 2
    steps (``OUT/checkpoints/last.ckpt`` under ``--trainer.default_root_dir OUT``)."""
    import yaml

    config = {
        "seed_everything": 0,
        "trainer": {
            "accelerator": "cpu", "devices": 1, "max_steps": TRAIN_STEPS, "logger": False,
            "val_check_interval": 4, "check_val_every_n_epoch": None, "limit_val_batches": 2,
            "num_sanity_val_steps": 0, "enable_progress_bar": False,
            "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                           "init_args": {"save_last": True, "every_n_train_steps": 2}}],
        },
        "model": {
            "detector": tiny_detector(path.parent), "head": TINY_HEAD, "crop": TINY_CROP,
            "loss": {"proposals_per_sample": 8, "num_negatives": 6},
            "optim": {"lr": 0.01, "warmup_steps": 2, "milestones": [8]},
        },
        "data": {"train": [str(world)], "val": [str(world)], "batch_size": 2,
                 "crop_variants": 2},
    }  # fmt: skip
    path.write_text(yaml.safe_dump(config))
    return path


def run_kills(count: int, rng: random.Random, work: Path, world: Path, model: Path, seed: int,
              tally: Tally) -> Path | None:  # fmt: skip
    """``count`` kills spread over the jobs and, within each, evenly over an uninterrupted
    run's duration. Returns the reference ``infer.py`` output folder (for the damages)."""
    from tqdm.auto import tqdm

    jobs = kill_jobs(work, world, model, seed)
    references: dict[str, tuple[Any, list[float]]] = {}
    reference_out = None

    def fresh(out: Path, job: dict[str, Any]) -> None:
        """An empty folder, or for a job that starts from another's finished run, a copy of
        that run without its answer."""
        if out.exists():
            shutil.rmtree(out)
        if "start_from" in job:
            shutil.copytree(work / "kills" / f"{job['start_from']}-reference", out)
            (out / job["answer"]).unlink()
        else:
            out.mkdir(parents=True)

    for job in jobs:
        out = work / "kills" / f"{job['name']}-reference"
        fresh(out, job)
        seconds = []
        for i, argv in enumerate(job["commands"]):
            r = run_command([a.format(out=out) for a in argv], out.parent / f"{out.name}-{i}.log")
            if r["code"] not in (0, 4):  # locate's 4: not found (a random model)
                raise RuntimeError(f"{job['name']} reference failed:\n{r['log'][-3000:]}")
            seconds.append(r["seconds"])
        references[job["name"]] = (_answer_numbers(out / job["answer"], out), seconds)
        if job["name"] == "infer":
            reference_out = out
    per_job = [jobs[i % len(jobs)] for i in range(count)]
    for n, job in enumerate(tqdm(per_job, desc="kills", unit="kill")):
        answer, seconds = references[job["name"]]
        slot = n // len(jobs)
        slots = max(1, math.ceil(count / len(jobs)))
        # the moment: evenly over the commands' uninterrupted duration, jittered
        # (0.9 of it: a run a little faster than its reference is still killed)
        at = (slot + rng.random()) / slots * 0.9 * sum(seconds)
        out = work / "kills" / f"{job['name']}-{n:03d}"
        logs = out.parent / f"{out.name}"
        stage = "none"
        for _ in range(MISSED_REDRAWS + 1):
            fresh(out, job)
            elapsed = 0.0
            for i, argv in enumerate(job["commands"]):
                left = at - elapsed
                argv = [a.format(out=out) for a in argv]
                r = run_command(argv, Path(f"{logs}-kill{i}.log"), left)
                elapsed += r["seconds"]
                if r["killed"]:
                    name = Path(argv[1]).name if argv[1] != "-m" else argv[3]
                    stage = f"{name}:" + _stage_at_kill(r["log"])
                    break
            if stage != "none":
                break
            # it ended before the moment came (this run was faster than its reference): not a
            # kill; the moment is drawn again within this run's duration
            tally.by_target.setdefault(f"kill:{job['name']}", Counter())["missed"] += 1
            tally.counts["kills_missed"] += 1
            at = rng.random() * 0.9 * elapsed
        if stage == "none":
            shutil.rmtree(out, ignore_errors=True)
            continue
        partial = _strict_check(out)
        rerun_logs = ""
        for i, argv in enumerate(job["commands"]):
            if "resume" in job and (out / job["answer"]).is_file():  # train.py's resume flag
                argv = [*argv, job["resume"], str(out / job["answer"])]
            r = run_command([a.format(out=out) for a in argv], Path(f"{logs}-rerun{i}.log"))
            rerun_logs += r["log"]
            if r["code"] not in (0, 4):
                break
        read_partial = bool(partial) or "Traceback" in rerun_logs or "unreadable" in rerun_logs
        try:
            resumed = _answer_numbers(out / job["answer"], out)
        except (OSError, ValueError, RuntimeError):
            resumed = None
        identical = resumed == answer
        outcome = "identical" if identical and not read_partial else "differs"
        failure = None
        if outcome != "identical":
            failure = {"killed_at": f"{at:.1f} s ({stage})", "partial_files": partial,
                       "max_difference": _max_difference(resumed, answer),
                       "read_partial": read_partial, "log_tail": rerun_logs[-1500:],
                       "reproduce": " && ".join(" ".join(a) for a in job["commands"])
                       .replace("{out}", str(out))}  # fmt: skip
        tally.add(f"kill:{job['name']}", outcome, failure)
        tally.counts["kills_read_partial"] += int(read_partial)
        tally.by_target[f"kill:{job['name']}"][f"stage {stage}"] += 1
        if failure is None:  # a failure's folder is kept to look at
            shutil.rmtree(out, ignore_errors=True)
    return reference_out


# ------------------------------------------------------------------------------ main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--mutations", type=int, default=500)
    parser.add_argument("--damages", type=int, default=50)
    parser.add_argument("--kills", type=int, default=50)
    parser.add_argument("--work", type=Path, default=Path("outputs/faults"), help="scratch folder")
    args = parser.parse_args(argv)
    _quiet()
    t0 = time.perf_counter()
    rng = random.Random(args.seed)
    work = args.work.resolve()
    if (work / "failures").exists():
        shutil.rmtree(work / "failures")
    world = make_world(work / f"world-{args.seed}", args.seed)
    model = write_tiny_model(work / "model.pt")
    fixtures = make_fixture_dataset(work / "ego4d")
    tally = Tally()
    run_mutations(args.mutations, rng, fixtures, world, work, tally)
    t_mut = time.perf_counter()
    run_out = None
    if args.kills > 0:
        run_out = run_kills(args.kills, rng, work, world, model, args.seed, tally)
    t_kill = time.perf_counter()
    if args.damages > 0:
        if run_out is None:  # no kills asked: one uninterrupted run for its caches
            run_out = work / "kills" / "infer-reference"
            infer = [PYTHON, "infer.py", "--data", str(world), "--out", str(run_out),
                     "--model", str(model), "--report", "false", *SFM_ONE_THREAD]  # fmt: skip
            if not (run_out / "predictions.json").is_file():
                run_command(infer, work / "infer-reference.log")
        run_damages(args.damages, rng, run_out, work, tally)
    c = tally.counts

    def part(prefix: str) -> int:
        """The outcomes of one part (``mutation:``, ``damage:``), missed kills aside."""
        return sum(sum(v.values()) for k, v in tally.by_target.items() if k.startswith(prefix))

    result = {
        "seed": args.seed,
        "kills": c["identical"] + c["differs"],
        "kills_resumed_identical": c["identical"],
        "kills_read_partial": c["kills_read_partial"],
        "kills_missed": c["kills_missed"],
        "cache_damages": part("damage:"),
        "cache_damages_detected": c["detected"],
        "mutations": part("mutation:"),
        "mutations_clear_error": c["clear_error"],
        "mutations_skipped": c["skipped"],
        "tracebacks": sum(v.get("traceback", 0) for v in tally.by_target.values()),
        "seconds": {
            "mutations": round(t_mut - t0, 1),
            "kills": round(t_kill - t_mut, 1),
            "damages": round(time.perf_counter() - t_kill, 1),
            "total": round(time.perf_counter() - t0, 1),
        },
        "by_target": {k: dict(v) for k, v in sorted(tally.by_target.items())},
        "failures": tally.failures,
    }
    width = max(len(k) for k in result["by_target"])
    print(f"{'target':<{width}}  outcomes")
    for target, outcomes in result["by_target"].items():
        print(f"{target:<{width}}  " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())))
    print()
    for key in ("kills", "kills_resumed_identical", "kills_read_partial", "cache_damages",
                "cache_damages_detected", "mutations", "mutations_clear_error",
                "mutations_skipped", "tracebacks"):  # fmt: skip
        print(f"{key:<24} {result[key]}")
    print(f"{'seconds':<24} {result['seconds']['total']}")
    if args.json is not None:
        from egoloc.utils.io import write_json

        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
