"""Training the class-agnostic detector of the synthetic world (``egoloc train-detector``).

COCO weights cannot be fetched here, so the synthetic configuration trains its own proposal
network, backbone and RPN from scratch, on the per-frame object boxes of synthetic worlds
(:func:`egoloc.data.synthetic.truth.load_clip_truth`), and then uses it frozen exactly as the
paper uses the COCO detector. The architecture is the ``model.detector`` section of a training
config (``configs/train_synthetic_cpu.yaml``), so the head's training and the detector agree.

The proposals are class-agnostic; as COCO's classification training makes the paper's features
tell things apart, an appearance loss makes these p3 features tell object instances apart: a
training-only linear layer classifies which object of the training worlds a ground-truth RoI,
or an augmented visual crop of it (the model's crop settings), shows. Only the backbone and the
RPN are saved.

Training: random square crops of the frames at their native scale (the internal resize is
skipped: at inference a 480x360 frame is not resized either), horizontal flips and brightness
jitter; a box enters the targets when its object is visible enough (``min_visible``) and both
sides of its crop-clipped box are at least ``min_side`` pixels and it keeps half its area.
BatchNorm is trained (the frozen detector folds it into ``FrozenBatchNorm2d``). With
``rpn_only`` a round from a checkpoint trains the RPN alone: the backbone and FPN stay as they
are (BatchNorm statistics too), so the p3 features, and a Siamese head trained on them
(:func:`egoloc.models.detector.features_fingerprint`), stay valid while the proposals change
(e.g. a detector adapted to new scenes under a head already trained). AdamW with a
linear warm-up and a cosine decay. The result is written in float16 with
:func:`~egoloc.models.detector.save_detector_checkpoint`, with the proposal recall measured on
the validation worlds.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import Tensor, nn
from torchvision.models.detection._utils import Matcher
from torchvision.models.detection.image_list import ImageList
from torchvision.ops import box_iou
from tqdm import tqdm

from egoloc.data.images import CropAugment, augment_crop, image_to_tensor
from egoloc.data.manifest import Manifest
from egoloc.errors import InputError
from egoloc.models.detector import (
    CHECKPOINT_FORMAT,
    DetectorConfig,
    ProposalNet,
    read_checkpoint,
    save_detector_checkpoint,
)
from egoloc.models.module import CropConfig

log = logging.getLogger("egoloc.models.detector_train")


@dataclass
class DetectorTraining:
    """Settings of :func:`train_detector`.

    Args:
        steps: optimisation steps.
        batch_size: crops per step.
        crop: side of the square training crops (pixels of the frame).
        lr: AdamW learning rate.
        weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up.
        min_visible: least visible fraction of an object to be a target.
        min_side: least side (pixels) of a target box.
        brightness: relative brightness jitter.
        appearance_weight: weight of the appearance loss: the p3 RoI features of the objects,
            in the frame and as augmented visual crops, classify which object instance they
            show (a training-only linear layer). It plays the part of COCO's classification
            training: without it p3 features hardly tell one object from another and the
            Siamese head cannot generalise to new scenes. 0 trains the RPN alone.
        fg_iou: anchor IoU at or above which an anchor is an RPN positive (torchvision: 0.7;
            lower gives small objects more positive anchors).
        bg_iou: anchor IoU below which an anchor is an RPN negative.
        every: use every ``every``-th frame of each clip (memory: frames are held decoded).
        save_every: write the checkpoint every this many steps (a killed run loses little;
            ``--init`` continues from it).
        seed: seed of the initialisation and the sampling.
        rpn_only: train the RPN alone on the frozen backbone and FPN of the ``init`` checkpoint
            (needs one, and ``appearance_weight`` 0: that loss trains the features).
    """

    steps: int = 3000
    batch_size: int = 4
    crop: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    min_visible: float = 0.1
    min_side: float = 3.0
    brightness: float = 0.2
    appearance_weight: float = 1.0
    fg_iou: float = 0.7
    bg_iou: float = 0.3
    every: int = 1
    save_every: int = 100
    seed: int = 0
    rpn_only: bool = False


@dataclass
class FrameTargets:
    """A frame, its object boxes ``(G, 4)`` (x1, y1, x2, y2 pixels) and the objects' instance
    indices ``(G,)`` (one per object of every scene of the training worlds)."""

    image: np.ndarray
    boxes: np.ndarray
    ids: np.ndarray


def load_frames(
    datasets: Sequence[str | Path], min_visible: float, min_side: float, every: int = 1
) -> list[FrameTargets]:
    """Every ``every``-th frame of every clip of synthetic worlds, with its visible objects."""
    from egoloc.data.synthetic.truth import load_clip_truth  # the synthetic world is optional

    out = []
    instances: dict[tuple[str, str, int], int] = {}
    for root in datasets:
        manifest = Manifest.load(root)
        if manifest.ground_truth is None:
            raise InputError(manifest.root, "ground_truth", "a synthetic world with ground truth")
        clips = sorted(p.name for p in manifest.ground_truth.iterdir() if p.is_dir())
        for clip in tqdm(clips, desc=f"reading {Path(root).name}"):
            truth = load_clip_truth(manifest, clip)
            for f in range(0, truth.n_frames, every):
                seen = [
                    (k, b)
                    for k, (b, vis) in truth.boxes(f).items()
                    if vis >= min_visible and min(b[2] - b[0], b[3] - b[1]) >= min_side
                ]
                ids = [
                    instances.setdefault((str(root), truth.scan_uid, k), len(instances))
                    for k, _ in seen
                ]
                out.append(
                    FrameTargets(
                        manifest.frames.read(clip, f),
                        np.array([b for _, b in seen], dtype=np.float32).reshape(-1, 4),
                        np.array(ids, dtype=np.int64),
                    )
                )
    if not out:
        raise InputError(", ".join(map(str, datasets)), None, "synthetic worlds with frames")
    return out


def _sample(
    frame: FrameTargets, cfg: DetectorTraining, rng: np.random.Generator
) -> tuple[Tensor, Tensor, Tensor]:
    """A random crop ``(3, c, c)`` of a frame (flipped, brightened), its boxes ``(G, 4)`` and
    their instance indices ``(G,)``."""
    h, w = frame.image.shape[:2]
    c = min(cfg.crop, h, w)
    x0, y0 = int(rng.integers(0, w - c + 1)), int(rng.integers(0, h - c + 1))
    image = frame.image[y0 : y0 + c, x0 : x0 + c]
    boxes = frame.boxes - np.array([x0, y0, x0, y0], dtype=np.float32)
    clipped = boxes.clip(0, c)
    area = lambda b: (b[:, 2] - b[:, 0]).clip(0) * (b[:, 3] - b[:, 1]).clip(0)  # noqa: E731
    sides = np.minimum(clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1])
    keep = (sides >= cfg.min_side) & (area(clipped) >= 0.5 * area(boxes))
    boxes = clipped[keep]
    if rng.random() < 0.5:
        image = image[:, ::-1]
        boxes = np.stack([c - boxes[:, 2], boxes[:, 1], c - boxes[:, 0], boxes[:, 3]], axis=1)
    tensor = image_to_tensor(np.ascontiguousarray(image))
    tensor = (tensor * (1 + cfg.brightness * rng.uniform(-1, 1))).clamp_(0, 1)
    box_tensor = torch.from_numpy(boxes.reshape(-1, 4).astype(np.float32))
    return tensor, box_tensor, torch.from_numpy(frame.ids[keep])


def _crop_views(
    frames: list[FrameTargets], crop: CropConfig, count: int, rng: np.random.Generator
) -> tuple[Tensor, Tensor]:
    """``count`` augmented visual crops ``(n, 3, s, s)`` of objects of ``frames`` (boxes of at
    least 6 px) and their instance indices ``(n,)``."""
    pool = [(f, g) for f in frames for g in range(len(f.ids)) if min(_sides(f.boxes[g])) >= 6]
    if not pool:
        return torch.zeros(0, 3, crop.size, crop.size), torch.zeros(0, dtype=torch.int64)
    picks = rng.choice(len(pool), size=min(count, len(pool)), replace=False)
    crops = [
        augment_crop(
            pool[i][0].image,
            pool[i][0].boxes[pool[i][1]],
            crop.context,
            crop.size,
            CropAugment(),
            rng,
        )
        for i in picks
    ]
    ids = torch.tensor([int(pool[i][0].ids[pool[i][1]]) for i in picks])
    return torch.stack(crops), ids


def _sides(box: np.ndarray) -> tuple[float, float]:
    return float(box[2] - box[0]), float(box[3] - box[1])


def proposal_recall(
    net: ProposalNet, frames: list[FrameTargets], iou_threshold: float = 0.5, batch_size: int = 4
) -> float:
    """Fraction of target boxes covered (IoU >= threshold) by one of the K proposals (the
    frames run on the device of ``net``)."""
    was_training = net.training
    net.eval()
    device = next(net.parameters()).device
    hit = total = 0
    with torch.no_grad():
        for start in range(0, len(frames), batch_size):
            chunk = frames[start : start + batch_size]
            _, _, boxes, _ = net.propose([image_to_tensor(f.image).to(device) for f in chunk])
            for f, b in zip(chunk, boxes, strict=True):
                if len(f.boxes) == 0:
                    continue
                total += len(f.boxes)
                if len(b):
                    iou = box_iou(torch.from_numpy(f.boxes), b.cpu())
                    hit += int((iou.max(1).values >= iou_threshold).sum())
    net.train(was_training)
    return hit / max(total, 1)


def _load_compatible(net: ProposalNet, path: Path) -> None:
    """Start from a detector checkpoint, keeping the tensors whose shapes match (a checkpoint
    with other anchors still gives its backbone and FPN; the RPN's output layers restart)."""
    data, _ = read_checkpoint(path)
    if data.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, "format", f'a detector checkpoint ("{CHECKPOINT_FORMAT}")')
    own = net.state_dict()
    state = {
        k: v.float() for k, v in data["state_dict"].items() if k in own and v.shape == own[k].shape
    }
    skipped = sorted(set(own) - set(state) - {k for k in own if k.endswith("num_batches_tracked")})
    net.load_state_dict(state, strict=False)
    if skipped:
        log.info("initialised from %s except %s", path, ", ".join(skipped))


def train_detector(
    config: DetectorConfig,
    train: list[FrameTargets],
    cfg: DetectorTraining,
    val: list[FrameTargets] | None = None,
    init: str | Path | None = None,
    save: Callable[[ProposalNet, dict[str, float]], object] | None = None,
    crop: CropConfig | None = None,
    device: str | torch.device = "cpu",
) -> tuple[ProposalNet, dict[str, float]]:
    """Train backbone + RPN on ``device``, from scratch or from the detector checkpoint
    ``init`` (a further round of training with a fresh schedule); return the network (on
    ``device``) and its figures. ``save(net, figures)`` is called every ``cfg.save_every``
    steps; ``crop`` is the visual crop preprocessing of the appearance loss (the head's
    settings)."""
    if cfg.rpn_only and init is None:
        raise InputError("detector training", "init", "a checkpoint whose RPN to train", None)
    if cfg.rpn_only and cfg.appearance_weight > 0:
        raise InputError(
            "detector training", "appearance_weight", "0 with rpn_only", cfg.appearance_weight
        )
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = ProposalNet(config, norm_layer=nn.BatchNorm2d)
    if init is not None:
        _load_compatible(net, Path(init))
    net.rpn.proposal_matcher = Matcher(cfg.fg_iou, cfg.bg_iou, allow_low_quality_matches=True)
    net.train()
    if cfg.rpn_only:
        net.backbone.requires_grad_(False).eval()
    crop = crop or CropConfig()
    n_ids = 1 + max((int(f.ids.max()) for f in train if len(f.ids)), default=0)
    # training only: instances from their p3 features, in the frame and as visual crops
    classifier = nn.Linear(config.fpn_channels * config.roi_size**2, n_ids).to(device)
    net.to(device)
    trained = net.rpn if cfg.rpn_only else net
    params = [*trained.parameters(), *classifier.parameters()]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

    def factor(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return 0.5 * (1 + math.cos(math.pi * t))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    mean = torch.tensor(net.transform.image_mean, device=device)[:, None, None]
    std = torch.tensor(net.transform.image_std, device=device)[:, None, None]
    start = time.perf_counter()
    bar = tqdm(range(cfg.steps), desc="training detector")
    smooth = None
    for step in bar:
        picks = rng.integers(0, len(train), size=cfg.batch_size)
        samples = [tuple(t.to(device) for t in _sample(train[i], cfg, rng)) for i in picks]
        x = torch.stack([(s[0] - mean) / std for s in samples])
        images = ImageList(x, [tuple(x.shape[-2:])] * len(samples))
        with torch.set_grad_enabled(not cfg.rpn_only):
            features = net.backbone(x)
        _, losses = net.rpn(images, features, [{"boxes": s[1]} for s in samples])
        loss = losses["loss_objectness"] + losses["loss_rpn_box_reg"]
        appearance = loss.new_zeros(())
        if cfg.appearance_weight > 0:
            feats = [net.roi_features(features[config.p3_key], [s[1] for s in samples])]
            ids = [torch.cat([s[2] for s in samples])]
            crops, crop_ids = _crop_views([train[i] for i in picks], crop, cfg.batch_size * 2, rng)
            if len(crops):
                feats.append(net.crop_features(crops.to(device)))
                ids.append(crop_ids.to(device))
            feats_all, ids_all = torch.cat(feats), torch.cat(ids)
            if len(ids_all):
                logits = classifier(feats_all.flatten(1))
                appearance = nn.functional.cross_entropy(logits, ids_all)
                loss = loss + cfg.appearance_weight * appearance
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        value = float(loss.detach())
        smooth = value if smooth is None else 0.95 * smooth + 0.05 * value
        bar.set_postfix(loss=f"{smooth:.3f}", appearance=f"{float(appearance.detach()):.2f}")
        if save is not None and (step + 1) % cfg.save_every == 0 and step + 1 < cfg.steps:
            save(net, {"train_seconds": time.perf_counter() - start, "steps_done": step + 1})
    figures = {"train_seconds": time.perf_counter() - start, "final_loss": float(smooth or 0.0)}
    if val:
        figures["val_proposal_recall"] = proposal_recall(net, val)
    log.info("detector trained: %s", figures)
    return net, figures


def configs_from_yaml(path: str | Path) -> tuple[DetectorConfig, CropConfig]:
    """The ``model.detector`` (its ``weights`` ignored) and ``model.crop`` sections of a
    training config."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(path, None, "an existing YAML training config") from None
    except yaml.YAMLError as e:
        raise InputError(path, None, "valid YAML", str(e)) from None
    model = (data or {}).get("model", {})
    detector = DetectorConfig(**_section(path, model, "detector", DetectorConfig))
    crop = CropConfig(**_section(path, model, "crop", CropConfig))
    detector.weights = None
    return detector, crop


def _section(
    path: str | Path,
    model: dict[str, Any],
    key: str,
    cls: type[DetectorConfig] | type[CropConfig],
) -> dict[str, Any]:
    """The settings of ``model.<key>``, checked against the fields of ``cls``."""
    section = model.get(key, {})
    if not isinstance(section, dict):
        raise InputError(path, f"model.{key}", "a mapping of settings", section)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(section) - names)
    if unknown:
        raise InputError(path, f"model.{key}.{unknown[0]}", f"one of {sorted(names)}")
    return section


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``egoloc train-detector``."""
    parser.add_argument(
        "--config", required=True, help="training YAML whose model.detector is the architecture"
    )
    parser.add_argument(
        "--data", nargs="+", required=True, help="synthetic world folders (training)"
    )
    parser.add_argument(
        "--val", nargs="*", default=[], help="synthetic world folders (recall check)"
    )
    parser.add_argument("--out", required=True, help="output checkpoint (.pt, float16)")
    d = DetectorTraining()
    for f in dataclasses.fields(DetectorTraining):
        flag, default = f"--{f.name.replace('_', '-')}", getattr(d, f.name)
        if isinstance(default, bool):  # type=bool would take any word, "False" too, as True
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default)
        else:
            parser.add_argument(flag, type=type(default), default=default)
    parser.add_argument("--init", default=None, help="continue from this detector checkpoint")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")


def train_round(
    config: DetectorConfig,
    cfg: DetectorTraining,
    train: list[FrameTargets],
    val: list[FrameTargets] | None,
    out: str | Path,
    init: str | Path | None = None,
    crop: CropConfig | None = None,
    device: str | torch.device = "cpu",
) -> tuple[Path, dict[str, float]]:
    """One round of :func:`train_detector`, written to ``out`` every ``cfg.save_every`` steps
    and at its end; the checkpoint keeps the history of ``init``'s rounds before its own
    (``training_rounds``) and the total steps and seconds over all of them (``figures``).
    Returns the file and the round's figures."""
    rounds = [dataclasses.asdict(cfg)]
    seconds_before = 0.0
    if init is not None:  # keep the history: total steps and seconds over every round
        before, _ = read_checkpoint(Path(init))
        rounds = before.get("training_rounds", [before.get("training", {})]) + rounds
        seconds_before = before.get("figures", {}).get("train_seconds", 0.0)

    def save(net: ProposalNet, figures: dict[str, float]) -> Path:
        figures = {**figures, "train_seconds": figures["train_seconds"] + seconds_before}
        figures["steps"] = sum(r.get("steps", 0) for r in rounds[:-1]) + figures.get(
            "steps_done", cfg.steps
        )
        return save_detector_checkpoint(out, net, training_rounds=rounds, figures=figures)

    net, figures = train_detector(config, train, cfg, val, init, save, crop, device)
    return save(net, figures), figures


@dataclass
class DetectorRecipe:
    """A detector trained in rounds on synthetic worlds, each round from the one before (the
    first from scratch): what ``train.py fit`` trains first when ``model.detector.weights``
    names a missing file (``detector_training`` in ``configs/train_synthetic_gpu.yaml``).

    Args:
        train: synthetic world folders it trains on.
        val: synthetic world folders of its proposal-recall check (may be none).
        rounds: the rounds' settings, in order.
    """

    train: list[str] = dataclasses.field(default_factory=list)
    val: list[str] = dataclasses.field(default_factory=list)
    rounds: list[DetectorTraining] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        self.rounds = [
            r if isinstance(r, DetectorTraining) else DetectorTraining(**r) for r in self.rounds
        ]
        if not self.train:
            raise InputError("detector_training", "train", "synthetic world folders", self.train)
        if not self.rounds:
            raise InputError("detector_training", "rounds", "one round or more", self.rounds)

    def trained(self, path: Path) -> None:
        """Refuse a detector file that these rounds did not make (another detector, other
        rounds, or one cut short: its ``training_rounds`` differ).

        Raises:
            InputError: naming the file.
        """
        data, _ = read_checkpoint(path)
        have = data.get("training_rounds")
        if have != [dataclasses.asdict(r) for r in self.rounds]:
            steps = None if have is None else [r.get("steps") for r in have]
            raise InputError(
                path,
                "training_rounds",
                "a detector the rounds of detector_training made (steps "
                f"{[r.steps for r in self.rounds]}; delete the file to train it with them)",
                f"steps {steps}" if steps is not None else None,
            )


def train_rounds(
    config: DetectorConfig,
    recipe: DetectorRecipe,
    out: str | Path,
    crop: CropConfig | None = None,
    device: str | torch.device = "cpu",
) -> Path:
    """Train the detector of ``recipe`` (architecture ``config``) on ``device`` and write it to
    ``out``: the rounds are written to ``<out>.part``, renamed onto ``out`` once the last is
    done, so ``out`` is never a detector cut short (a killed run starts again from the first
    round)."""
    out = Path(out)
    partial = out.with_name(out.name + ".part")
    loaded: dict[tuple[float, float, int], list[FrameTargets]] = {}
    val = (
        load_frames(recipe.val, recipe.rounds[0].min_visible, recipe.rounds[0].min_side)
        if recipe.val
        else None
    )
    for i, cfg in enumerate(recipe.rounds):
        key = (cfg.min_visible, cfg.min_side, cfg.every)
        if key not in loaded:
            loaded[key] = load_frames(recipe.train, *key)
        log.info(
            "detector round %d of %d: %d steps on %s", i + 1, len(recipe.rounds), cfg.steps, device
        )
        _, figures = train_round(
            config, cfg, loaded[key], val, partial, partial if i else None, crop, device
        )
    os.replace(partial, out)
    log.info("detector written to %s: %s", out, figures)
    return out


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    config, crop = configs_from_yaml(args.config)
    fields = dataclasses.fields(DetectorTraining)
    cfg = DetectorTraining(**{f.name: getattr(args, f.name) for f in fields})
    train = load_frames(args.data, cfg.min_visible, cfg.min_side, cfg.every)
    val = load_frames(args.val, cfg.min_visible, cfg.min_side) if args.val else None
    log.info("training frames: %d (%d boxes)", len(train), sum(len(f.boxes) for f in train))
    out, figures = train_round(config, cfg, train, val, args.out, args.init, crop)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): {figures}")
    return 0
