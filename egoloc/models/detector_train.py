"""Training the class-agnostic detector of the synthetic world (``egoloc train-detector``).

COCO weights cannot be fetched here, so the synthetic configuration trains its own proposal
network, backbone and RPN from scratch, on the per-frame object boxes of synthetic worlds
(:func:`egoloc.data.synthetic.truth.load_clip_truth`), and then uses it frozen exactly as the
paper uses the COCO detector. The architecture is the ``model.detector`` section of a training
config (``configs/train_synthetic_cpu.yaml``), so the head's training and the detector agree.

Training: random square crops of the frames at their native scale (the internal resize is
skipped: at inference a 480x360 frame is not resized either), horizontal flips and brightness
jitter; a box enters the targets when its object is visible enough (``min_visible``) and both
sides of its crop-clipped box are at least ``min_side`` pixels and it keeps half its area.
BatchNorm is trained (the frozen detector folds it into ``FrozenBatchNorm2d``). AdamW with a
linear warm-up and a cosine decay. The result is written in float16 with
:func:`~egoloc.models.detector.save_detector_checkpoint`, with the proposal recall measured on
the validation worlds.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml
from torch import Tensor, nn
from torchvision.models.detection.image_list import ImageList
from torchvision.ops import box_iou
from tqdm import tqdm

from egoloc.data.manifest import Manifest
from egoloc.data.vq2d import image_to_tensor
from egoloc.errors import InputError
from egoloc.models.detector import (
    DetectorConfig,
    ProposalNet,
    load_detector_weights,
    read_checkpoint,
    save_detector_checkpoint,
)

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
        seed: seed of the initialisation and the sampling.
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
    seed: int = 0


@dataclass
class FrameTargets:
    """A frame and its object boxes ``(G, 4)`` (x1, y1, x2, y2 pixels)."""

    image: np.ndarray
    boxes: np.ndarray


def load_frames(
    datasets: list[str | Path], min_visible: float, min_side: float, every: int = 1
) -> list[FrameTargets]:
    """Every ``every``-th frame of every clip of synthetic worlds, with its visible objects."""
    from egoloc.data.synthetic.truth import load_clip_truth  # the synthetic world is optional

    out = []
    for root in datasets:
        manifest = Manifest.load(root)
        if manifest.ground_truth is None:
            raise InputError(manifest.root, "ground_truth", "a synthetic world with ground truth")
        clips = sorted(p.name for p in manifest.ground_truth.iterdir() if p.is_dir())
        for clip in tqdm(clips, desc=f"reading {Path(root).name}"):
            truth = load_clip_truth(manifest, clip)
            for f in range(0, truth.n_frames, every):
                boxes = [
                    b
                    for b, vis in truth.boxes(f).values()
                    if vis >= min_visible and min(b[2] - b[0], b[3] - b[1]) >= min_side
                ]
                image = manifest.frames.read(clip, f)
                out.append(FrameTargets(image, np.array(boxes, dtype=np.float32).reshape(-1, 4)))
    if not out:
        raise InputError(", ".join(map(str, datasets)), None, "synthetic worlds with frames")
    return out


def _sample(
    frame: FrameTargets, cfg: DetectorTraining, rng: np.random.Generator
) -> tuple[Tensor, Tensor]:
    """A random crop ``(3, c, c)`` of a frame (flipped, brightened) and its boxes ``(G, 4)``."""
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
    return tensor, torch.from_numpy(boxes.reshape(-1, 4).astype(np.float32))


def proposal_recall(
    net: ProposalNet, frames: list[FrameTargets], iou_threshold: float = 0.5, batch_size: int = 4
) -> float:
    """Fraction of target boxes covered (IoU >= threshold) by one of the K proposals."""
    was_training = net.training
    net.eval()
    hit = total = 0
    with torch.no_grad():
        for start in range(0, len(frames), batch_size):
            chunk = frames[start : start + batch_size]
            _, _, boxes, _ = net.propose([image_to_tensor(f.image) for f in chunk])
            for f, b in zip(chunk, boxes, strict=True):
                if len(f.boxes) == 0:
                    continue
                total += len(f.boxes)
                if len(b):
                    hit += int(
                        (box_iou(torch.from_numpy(f.boxes), b).max(1).values >= iou_threshold).sum()
                    )
    net.train(was_training)
    return hit / max(total, 1)


def train_detector(
    config: DetectorConfig,
    train: list[FrameTargets],
    cfg: DetectorTraining,
    val: list[FrameTargets] | None = None,
    init: str | Path | None = None,
) -> tuple[ProposalNet, dict[str, float]]:
    """Train backbone + RPN, from scratch or from the detector checkpoint ``init`` (a further
    round of training with a fresh schedule); return the network and its figures."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = ProposalNet(config, norm_layer=nn.BatchNorm2d)
    if init is not None:
        load_detector_weights(net, str(init))
    net.train()
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def factor(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return 0.5 * (1 + math.cos(math.pi * t))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    mean = torch.tensor(net.transform.image_mean)[:, None, None]
    std = torch.tensor(net.transform.image_std)[:, None, None]
    start = time.perf_counter()
    bar = tqdm(range(cfg.steps), desc="training detector")
    smooth = None
    for _ in bar:
        picks = rng.integers(0, len(train), size=cfg.batch_size)
        samples = [_sample(train[i], cfg, rng) for i in picks]
        x = torch.stack([(s[0] - mean) / std for s in samples])
        images = ImageList(x, [tuple(x.shape[-2:])] * len(samples))
        features = net.backbone(x)
        _, losses = net.rpn(images, features, [{"boxes": s[1]} for s in samples])
        loss = losses["loss_objectness"] + losses["loss_rpn_box_reg"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        value = float(loss.detach())
        smooth = value if smooth is None else 0.95 * smooth + 0.05 * value
        bar.set_postfix(loss=f"{smooth:.3f}")
    figures = {"train_seconds": time.perf_counter() - start, "final_loss": float(smooth or 0.0)}
    if val:
        figures["val_proposal_recall"] = proposal_recall(net, val)
    log.info("detector trained: %s", figures)
    return net, figures


def detector_config_from_yaml(path: str | Path) -> DetectorConfig:
    """The ``model.detector`` section of a training config (its ``weights`` ignored)."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(path, None, "an existing YAML training config") from None
    except yaml.YAMLError as e:
        raise InputError(path, None, "valid YAML", str(e)) from None
    section = (data or {}).get("model", {}).get("detector")
    if not isinstance(section, dict):
        raise InputError(path, "model.detector", "the detector settings (a mapping)", section)
    names = {f.name for f in dataclasses.fields(DetectorConfig)}
    unknown = sorted(set(section) - names)
    if unknown:
        raise InputError(path, f"model.detector.{unknown[0]}", f"one of {sorted(names)}")
    return DetectorConfig(**{**section, "weights": None})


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
        parser.add_argument(
            f"--{f.name.replace('_', '-')}",
            type=type(getattr(d, f.name)),
            default=getattr(d, f.name),
        )
    parser.add_argument("--init", default=None, help="continue from this detector checkpoint")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    config = detector_config_from_yaml(args.config)
    cfg = DetectorTraining(
        **{f.name: getattr(args, f.name) for f in dataclasses.fields(DetectorTraining)}
    )
    train = load_frames(args.data, cfg.min_visible, cfg.min_side)
    val = load_frames(args.val, cfg.min_visible, cfg.min_side) if args.val else None
    log.info("training frames: %d (%d boxes)", len(train), sum(len(f.boxes) for f in train))
    net, figures = train_detector(config, train, cfg, val, args.init)
    rounds = [dataclasses.asdict(cfg)]
    if args.init is not None:  # keep the history: total steps and seconds over every round
        before, _ = read_checkpoint(Path(args.init))
        rounds = before.get("training_rounds", [before.get("training", {})]) + rounds
        figures["train_seconds"] += before.get("figures", {}).get("train_seconds", 0.0)
    figures["steps"] = sum(r.get("steps", 0) for r in rounds)
    out = save_detector_checkpoint(args.out, net, training_rounds=rounds, figures=figures)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): {figures}")
    return 0
