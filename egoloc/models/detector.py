"""The frozen proposal detector: a torchvision Faster R-CNN (ResNet + FPN + RPN) that gives, for
each image, its top-K region proposals and their RoIAlign features on the FPN's p3 level.

Conventions (owned here):

- Images enter as RGB ``float32`` tensors ``(3, H, W)`` with values in ``[0, 1]``, at the size of
  the original frame; the detector resizes them internally (``min_size`` / ``max_size``, as
  torchvision does) and every box it returns is mapped back to original-frame pixels.
- Boxes are ``x1, y1, x2, y2`` float pixels of the original frame, sorted by decreasing
  objectness (the RPN's sigmoid score, in ``[0, 1]``).
- Features are RoIAlign crops (``roi_size`` x ``roi_size``, ``aligned=True``) of the FPN level
  p3, the output of ResNet ``layer2`` after the FPN (stride 8 of the resized image; torchvision
  key ``'1'`` when every layer is returned).
- Backbones: a torchvision ResNet (``resnet50``: the paper's, the COCO checkpoint's) or, for CPU
  work, any timm model that has ``features_only`` (``timm:NAME``, e.g. ``timm:resnet10t``).
  ``returned_layers`` number the feature levels as ResNet layers do whatever the backbone:
  level k has stride ``2 ** (k + 1)`` (so p3, stride 8, is level 2).
- A visual crop ``(3, s, s)`` goes through the same normalisation and backbone, and its feature
  is RoIAlign over the whole crop on p3.

Weights (``DetectorConfig.weights``): ``"coco"`` is torchvision's COCO checkpoint
``fasterrcnn_resnet50_fpn_coco-258fb6c6.pth`` read from ``torch.hub.get_dir()/checkpoints``
(nothing is downloaded; a missing file raises an :class:`~egoloc.errors.InputError` naming the
path and the URL); ``"asset:NAME"`` is a file shipped in ``egoloc/assets``; any other string is a
checkpoint path, either a plain state dict (torchvision's layout: ``backbone.*``, ``rpn.*``;
other keys such as ``roi_heads.*`` are ignored) or a project detector checkpoint written by
:func:`save_detector_checkpoint`; ``None`` means random initialisation (tests only).

Two fingerprints name the weights: :attr:`FrozenDetector.fingerprint`, the file's digest
(what the proposals, and so every score cache, depend on), and
:attr:`FrozenDetector.features_fingerprint`, a digest of the backbone and FPN alone (what the
p3 features, and so a head trained on them, depend on): a detector whose RPN alone was trained
again keeps the second one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import logging
import os
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torchvision.models import resnet
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.rpn import (
    RegionProposalNetwork,
    RPNHead,
    concat_box_prediction_layers,
)
from torchvision.models.detection.transform import GeneralizedRCNNTransform
from torchvision.ops import FrozenBatchNorm2d, roi_align
from torchvision.ops.feature_pyramid_network import FeaturePyramidNetwork, LastLevelMaxPool

from egoloc.errors import InputError
from egoloc.utils.io import atomic_path, check_zip

log = logging.getLogger("egoloc.models.detector")

COCO_CHECKPOINT = "fasterrcnn_resnet50_fpn_coco-258fb6c6.pth"
COCO_URL = f"https://download.pytorch.org/models/{COCO_CHECKPOINT}"
ASSETS_DIR = Path(__file__).resolve().parents[1] / "assets"
CHECKPOINT_FORMAT = "egoloc-detector"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
P3_STRIDE = 8
RESNETS = ("resnet18", "resnet34", "resnet50", "resnet101", "resnet152")
# the fields that fix the network's shape: a checkpoint must agree with them
ARCHITECTURE_FIELDS = (
    "backbone",
    "fpn_channels",
    "returned_layers",
    "anchor_sizes",
    "aspect_ratios",
)


@dataclass
class DetectorConfig:
    """Settings of the frozen detector.

    Args:
        backbone: torchvision ResNet name (``resnet18`` ... ``resnet152``) or ``timm:NAME``.
        weights: ``"coco"``, ``"asset:NAME"``, a checkpoint path, or ``None`` (random).
        num_proposals: K, proposals kept per image after NMS (the paper: 1000).
        roi_size: S, the RoIAlign output size (the paper: 14).
        min_size: shorter side of the internal resize (torchvision default 800).
        max_size: cap on the longer side of the internal resize (torchvision default 1333).
        fpn_channels: channels C of every FPN level (COCO checkpoint: 256).
        returned_layers: ResNet layers feeding the FPN; must include 2 (p3). Dropping layer 4
            removes its weights (most of a ResNet-18's parameters).
        anchor_sizes: one anchor size (pixels of the resized image) per FPN level, i.e.
            ``len(returned_layers) + 1`` values (the extra level is the max-pooled top).
        anchor_scales: multipliers of each level's size (torchvision: one, ``(1.0,)``); more
            scales cover sizes between the levels.
        aspect_ratios: anchor aspect ratios, the same at every level.
        pre_nms_top_n: proposals kept per level before NMS.
        nms_threshold: RPN NMS IoU threshold.
        min_box_size: proposals smaller than this (resized pixels) are dropped.
    """

    backbone: str = "resnet50"
    weights: str | None = "coco"
    num_proposals: int = 1000
    roi_size: int = 14
    min_size: int = 800
    max_size: int = 1333
    fpn_channels: int = 256
    returned_layers: tuple[int, ...] = (1, 2, 3, 4)
    anchor_sizes: tuple[int, ...] = (32, 64, 128, 256, 512)
    anchor_scales: tuple[float, ...] = (1.0,)
    aspect_ratios: tuple[float, ...] = (0.5, 1.0, 2.0)
    pre_nms_top_n: int = 1000
    nms_threshold: float = 0.7
    min_box_size: float = 1e-3

    def __post_init__(self) -> None:
        self.returned_layers = tuple(int(v) for v in self.returned_layers)
        self.anchor_sizes = tuple(int(v) for v in self.anchor_sizes)
        self.anchor_scales = tuple(float(v) for v in self.anchor_scales)
        self.aspect_ratios = tuple(float(v) for v in self.aspect_ratios)
        src = "detector config"
        if self.backbone not in RESNETS and not self.backbone.startswith("timm:"):
            raise InputError(
                src, "backbone", f"one of {', '.join(RESNETS)} or timm:NAME", self.backbone
            )
        if 2 not in self.returned_layers or sorted(set(self.returned_layers)) != list(
            self.returned_layers
        ):
            raise InputError(
                src,
                "returned_layers",
                "increasing layer numbers in 1..4 including 2 (p3)",
                self.returned_layers,
            )
        if not set(self.returned_layers) <= {1, 2, 3, 4}:
            raise InputError(src, "returned_layers", "layer numbers in 1..4", self.returned_layers)
        if len(self.anchor_sizes) != len(self.returned_layers) + 1:
            raise InputError(
                src,
                "anchor_sizes",
                f"{len(self.returned_layers) + 1} sizes (one per FPN level)",
                self.anchor_sizes,
            )
        for name in ("num_proposals", "roi_size", "min_size", "max_size", "fpn_channels"):
            if int(getattr(self, name)) < 1:
                raise InputError(src, name, "a positive integer", getattr(self, name))

    @property
    def p3_key(self) -> str:
        """The FPN output key of p3 (ResNet layer 2, stride 8)."""
        return str(self.returned_layers.index(2))

    def architecture(self) -> dict[str, Any]:
        """The fields that fix the network's shape (what a checkpoint must agree with)."""
        return {name: getattr(self, name) for name in ARCHITECTURE_FIELDS}


@dataclass
class DetectorOutput:
    """Proposals of a batch of images (one list entry per image).

    Attributes:
        boxes: ``(K_i, 4)`` x1, y1, x2, y2 in original-frame pixels, by decreasing objectness.
        objectness: ``(K_i,)`` RPN scores in ``[0, 1]``.
        features: ``(K_i, C, S, S)`` RoIAlign features of the boxes on p3.
        extra_features: ``(M_i, C, S, S)`` features of the extra boxes asked for, or ``None``.
    """

    boxes: list[Tensor]
    objectness: list[Tensor]
    features: list[Tensor]
    extra_features: list[Tensor] | None = field(default=None)


class TimmFPN(nn.Module):
    """A timm ``features_only`` model under torchvision's FPN (same output keys and layout)."""

    def __init__(self, name: str, levels: tuple[int, ...], out_channels: int) -> None:
        super().__init__()
        import timm  # only the timm backbones need it

        # timm's features_only wrappers are typed as a plain nn.Module (their ``feature_info``
        # is unknown to the type checker)
        probe: Any
        try:
            probe = timm.create_model(name, pretrained=False, features_only=True)
        except RuntimeError as e:  # unknown model name
            raise InputError("detector config", "backbone", "a timm model name", name) from e
        reductions = probe.feature_info.reduction()
        wanted = [2 ** (k + 1) for k in levels]
        if not set(wanted) <= set(reductions):
            raise InputError(
                "detector config",
                "returned_layers",
                f"levels whose strides {wanted} {name} has (it has {reductions})",
                levels,
            )
        indices = tuple(reductions.index(r) for r in wanted)
        body: Any = timm.create_model(
            name, pretrained=False, features_only=True, out_indices=indices
        )
        self.body = body
        self.fpn = FeaturePyramidNetwork(
            body.feature_info.channels(), out_channels, extra_blocks=LastLevelMaxPool()
        )
        self.out_channels = out_channels

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        return self.fpn(OrderedDict((str(i), f) for i, f in enumerate(self.body(x))))


def build_backbone(
    config: DetectorConfig, norm_layer: Callable[..., nn.Module] = FrozenBatchNorm2d
) -> nn.Module:
    """ResNet (or timm) + FPN (+ max-pooled top level), as torchvision's ``backbone.*`` keys.

    timm backbones keep their own BatchNorm: in eval mode (the frozen detector is always in eval
    mode) it is the same as a frozen one.
    """
    if config.backbone.startswith("timm:"):
        return TimmFPN(config.backbone[len("timm:") :], config.returned_layers, config.fpn_channels)
    body = getattr(resnet, config.backbone)(weights=None, norm_layer=norm_layer)
    stage2 = body.inplanes // 8  # channels of layer 1 (64 for ResNet-18/34, 256 for ResNet-50+)
    return BackboneWithFPN(
        body,
        return_layers={f"layer{k}": str(i) for i, k in enumerate(config.returned_layers)},
        in_channels_list=[stage2 * 2 ** (k - 1) for k in config.returned_layers],
        out_channels=config.fpn_channels,
        extra_blocks=LastLevelMaxPool(),
    )


def build_rpn(config: DetectorConfig) -> RegionProposalNetwork:
    """torchvision's RPN with the config's anchors; K proposals after NMS in both modes."""
    anchors = AnchorGenerator(
        sizes=tuple(tuple(s * m for m in config.anchor_scales) for s in config.anchor_sizes),
        aspect_ratios=(config.aspect_ratios,) * len(config.anchor_sizes),
    )
    head = RPNHead(config.fpn_channels, anchors.num_anchors_per_location()[0])
    top = {"training": config.pre_nms_top_n, "testing": config.pre_nms_top_n}
    post = {"training": config.num_proposals, "testing": config.num_proposals}
    rpn = RegionProposalNetwork(
        anchors,
        head,
        fg_iou_thresh=0.7,
        bg_iou_thresh=0.3,
        batch_size_per_image=256,
        positive_fraction=0.5,
        pre_nms_top_n=top,
        post_nms_top_n=post,
        nms_thresh=config.nms_threshold,
    )
    rpn.min_size = config.min_box_size
    return rpn


class ProposalNet(nn.Module):
    """The proposal half of Faster R-CNN: resize/normalise, ResNet FPN backbone, RPN.

    The same module is trained (with ``nn.BatchNorm2d``) by :mod:`egoloc.models.detector_train`
    and used frozen (with ``FrozenBatchNorm2d``) by :class:`FrozenDetector`; its state dict keys
    are torchvision's (``backbone.*``, ``rpn.*``).
    """

    def __init__(
        self, config: DetectorConfig, norm_layer: Callable[..., nn.Module] = FrozenBatchNorm2d
    ) -> None:
        super().__init__()
        self.config = config
        self.transform = GeneralizedRCNNTransform(
            config.min_size, config.max_size, list(IMAGENET_MEAN), list(IMAGENET_STD)
        )
        self.backbone = build_backbone(config, norm_layer)
        self.rpn = build_rpn(config)

    def rpn_losses(
        self, images: list[Tensor], targets: list[dict[str, Tensor]]
    ) -> dict[str, Tensor]:
        """RPN training losses (``loss_objectness``, ``loss_rpn_box_reg``).

        Args:
            images: ``(3, H, W)`` float in ``[0, 1]``.
            targets: ``{"boxes": (G_i, 4)}`` in original pixels.
        """
        image_list, targets = self.transform(images, targets)
        features = self.backbone(image_list.tensors)
        _, losses = self.rpn(image_list, features, targets)
        return losses

    def roi_features(self, p3: Tensor, boxes: list[Tensor]) -> Tensor:
        """``(sum M_i, C, S, S)`` RoIAlign features on p3 of boxes ``(M_i, 4)`` given in the
        pixels of the image p3 was computed from."""
        return roi_align(
            p3,
            boxes,
            output_size=self.config.roi_size,
            spatial_scale=1.0 / P3_STRIDE,
            sampling_ratio=2,
            aligned=True,
        )

    def crop_features(self, crops: Tensor) -> Tensor:
        """``(Q, C, S, S)`` features of whole crops ``(Q, 3, s, s)`` (float in [0, 1]): the
        same normalisation and backbone as frames, RoIAlign over the whole crop on p3."""
        q, _, h, w = crops.shape
        mean = crops.new_tensor(IMAGENET_MEAN)[:, None, None]
        std = crops.new_tensor(IMAGENET_STD)[:, None, None]
        x = (crops - mean) / std
        pad = self.transform.size_divisible
        x = nn.functional.pad(x, (0, (-w) % pad, 0, (-h) % pad))
        p3 = self.backbone(x)[self.config.p3_key]
        return self.roi_features(p3, [crops.new_tensor([[0.0, 0.0, w, h]])] * q)

    def propose(
        self, images: list[Tensor]
    ) -> tuple[ImageList, dict[str, Tensor], list[Tensor], list[Tensor]]:
        """Proposals with their objectness (torchvision's RPN forward drops the scores).

        Returns:
            the resized image batch, the FPN features, boxes ``(K_i, 4)`` in resized pixels and
            objectness ``(K_i,)`` in ``[0, 1]``, sorted by decreasing objectness.
        """
        image_list, _ = self.transform(images)
        features = self.backbone(image_list.tensors)
        levels = list(features.values())
        rpn = self.rpn
        objectness, deltas = rpn.head(levels)
        anchors = rpn.anchor_generator(image_list, levels)
        per_level = [o[0].numel() for o in objectness]
        objectness, deltas = concat_box_prediction_layers(objectness, deltas)
        proposals = rpn.box_coder.decode(deltas.detach(), anchors).view(len(anchors), -1, 4)
        boxes, scores = rpn.filter_proposals(
            proposals, objectness, image_list.image_sizes, per_level
        )
        return image_list, features, boxes, scores


def resolve_weights(weights: str | os.PathLike[str] | None) -> Path | None:
    """The file behind a ``weights`` setting (``None`` for random initialisation).

    Raises:
        InputError: the file does not exist; for ``"coco"`` the message gives the expected
            path and the URL to download it from.
    """
    if weights is None:
        return None
    text = os.fspath(weights)
    if text == "coco":
        path = Path(torch.hub.get_dir()) / "checkpoints" / COCO_CHECKPOINT
        if not path.is_file():
            raise InputError(
                path,
                None,
                f"torchvision's COCO Faster R-CNN checkpoint (nothing is downloaded: fetch "
                f"{COCO_URL} and put it at {path}, or give a checkpoint path as weights)",
            )
        return path
    path = ASSETS_DIR / text[len("asset:") :] if text.startswith("asset:") else Path(text)
    if not path.is_file():
        raise InputError(path, None, "an existing detector checkpoint file (weights)")
    return path


def read_checkpoint(path: Path) -> tuple[dict[str, Any], str]:
    """Load a ``torch.save`` file safely (``weights_only``) and return it with its sha256; a
    zip-format file (every ``torch.save`` since PyTorch 1.6) must match its CRC-32 checksums,
    since ``torch.load`` reads damaged tensor bytes without a word."""
    blob = path.read_bytes()
    if zipfile.is_zipfile(io.BytesIO(blob)):
        check_zip(path, blob)
    try:
        data = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a corrupt or foreign file
        raise InputError(path, None, "a PyTorch checkpoint (torch.save)", str(e)) from None
    if not isinstance(data, dict):
        raise InputError(path, None, "a dict (state dict or checkpoint)", type(data).__name__)
    return data, hashlib.sha256(blob).hexdigest()


def load_detector_weights(net: ProposalNet, weights: str | None) -> str:
    """Load ``weights`` into ``net`` (backbone and RPN); return a fingerprint of the weights.

    Raises:
        InputError: a missing or unreadable file, or weights of another architecture.
    """
    path = resolve_weights(weights)
    if path is None:
        return "random"
    data, digest = read_checkpoint(path)
    if data.get("format") == CHECKPOINT_FORMAT:
        fields: dict[str, Any] = {**data["config"], "weights": None}
        saved = DetectorConfig(**fields).architecture()
        for name, value in net.config.architecture().items():
            if saved[name] != value:
                raise InputError(
                    path, f"config.{name}", f"{value!r} (the detector config)", saved[name]
                )
        state = data["state_dict"]
    else:
        state = data.get("model", data)
    state = {
        k: v.float() if v.is_floating_point() else v
        for k, v in state.items()
        if k.startswith(("backbone.", "rpn."))
    }
    expected = (
        f"weights of a {net.config.backbone} FPN ({net.config.fpn_channels} channels, "
        f"layers {net.config.returned_layers}) with its RPN"
    )
    try:
        missing, unexpected = net.load_state_dict(state, strict=False)
    except RuntimeError as e:  # a tensor of another shape
        raise InputError(path, "state_dict", expected, str(e).splitlines()[-1]) from None
    if missing or unexpected:
        raise InputError(
            path, "state_dict", expected, f"missing {missing[:3]}, unexpected {unexpected[:3]}"
        )
    log.info("detector weights: %s", path)
    return digest


def save_detector_checkpoint(
    path: str | os.PathLike[str], net: ProposalNet, half: bool = True, **extra: Any
) -> Path:
    """Write ``net``'s backbone and RPN (fp16 by default, on the CPU whatever ``net``'s device)
    with its config, atomically."""
    state = {
        k: (v.half() if half and v.is_floating_point() else v).cpu().clone()
        for k, v in net.state_dict().items()
        if k.startswith(("backbone.", "rpn.")) and not k.endswith("num_batches_tracked")
    }
    config = dataclasses.asdict(net.config)
    config["weights"] = None
    out = Path(path)
    with atomic_path(out) as tmp:
        torch.save(
            {"format": CHECKPOINT_FORMAT, "config": config, "state_dict": state, **extra}, tmp
        )
    return out


def state_digest(state: Mapping[str, Tensor]) -> str:
    """sha256 of named tensors, in name order, over their names and raw bytes."""
    digest = hashlib.sha256()
    for name, tensor in sorted(state.items()):
        digest.update(name.encode())
        digest.update(
            tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
        )
    return digest.hexdigest()


def features_fingerprint(net: ProposalNet) -> str:
    """A digest of the backbone's and FPN's weights as loaded (float32), not the RPN's."""
    return state_digest({k: v.float() for k, v in net.backbone.state_dict().items()})


def _check_images(images: list[Tensor]) -> None:
    for i, image in enumerate(images):
        if image.ndim != 3 or image.shape[0] != 3 or not image.is_floating_point():
            raise ValueError(
                f"images[{i}]: expected a float tensor (3, H, W), got {tuple(image.shape)} "
                f"{image.dtype}"
            )


class FrozenDetector(nn.Module):
    """The detector, frozen: always in eval mode, never any gradient.

    Args:
        config: architecture, weights, K and RoI size.
    """

    def __init__(self, config: DetectorConfig) -> None:
        super().__init__()
        self.config = config
        self.net = ProposalNet(config)
        self.fingerprint = load_detector_weights(self.net, config.weights)
        self.features_fingerprint = (
            "random" if self.fingerprint == "random" else features_fingerprint(self.net)
        )
        self.net.requires_grad_(False)
        self.train(False)

    def train(self, mode: bool = True) -> FrozenDetector:
        """Stay in eval mode whatever is asked (the detector is frozen)."""
        return super().train(False)

    @property
    def out_channels(self) -> int:
        """C, the channels of every feature."""
        return self.config.fpn_channels

    @torch.no_grad()
    def forward(
        self, images: list[Tensor], extra_boxes: list[Tensor] | None = None
    ) -> DetectorOutput:
        """Top-K proposals of each image and their p3 features.

        Args:
            images: ``(3, H_i, W_i)`` float RGB in ``[0, 1]``, original frames.
            extra_boxes: optional ``(M_i, 4)`` boxes (original pixels) per image whose features
                are wanted too (e.g. the ground-truth box in training).

        Returns:
            :class:`DetectorOutput`; boxes in original-frame pixels.
        """
        _check_images(images)
        image_list, features, boxes, scores = self.net.propose(images)
        # (sy, sx) per image: resized size / original size
        scales = [
            (r[0] / im.shape[-2], r[1] / im.shape[-1])
            for r, im in zip(image_list.image_sizes, images, strict=True)
        ]

        def to_original(b: Tensor, s: tuple[float, float]) -> Tensor:
            return b / b.new_tensor([s[1], s[0], s[1], s[0]])

        def to_resized(b: Tensor, s: tuple[float, float]) -> Tensor:
            return b * b.new_tensor([s[1], s[0], s[1], s[0]])

        p3 = features[self.config.p3_key]
        feats = list(self.net.roi_features(p3, boxes).split([len(b) for b in boxes]))
        extra = None
        if extra_boxes is not None:
            resized = [
                to_resized(b.to(p3).reshape(-1, 4), s)
                for b, s in zip(extra_boxes, scales, strict=True)
            ]
            extra = list(self.net.roi_features(p3, resized).split([len(b) for b in resized]))
        return DetectorOutput(
            boxes=[to_original(b, s) for b, s in zip(boxes, scales, strict=True)],
            objectness=list(scores),
            features=feats,
            extra_features=extra,
        )

    @torch.no_grad()
    def crop_features(self, crops: Tensor) -> Tensor:
        """Features of visual crops: the whole crop, RoIAligned on p3 of the same backbone.

        Args:
            crops: ``(Q, 3, s, s)`` float RGB in ``[0, 1]``.

        Returns:
            ``(Q, C, S, S)``.
        """
        if crops.ndim != 4 or crops.shape[1] != 3:
            raise ValueError(f"crops: expected (Q, 3, s, s), got {tuple(crops.shape)}")
        return self.net.crop_features(crops)
