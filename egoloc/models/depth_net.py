"""Monocular metric depth network: a DINOv2 ViT encoder with a DPT head (Depth Anything V2).

The architecture is the one of Depth Anything V2's metric models (Yang et al., 2024): a DINOv2
ViT with patch size 14 (timm's ``vit_*_patch14_dinov2``, built with ``pretrained=False``), the
tokens of four of its blocks (after the final LayerNorm, class token dropped) reassembled into
feature maps at strides 4, 8, 16 and 32 of the padded patch grid, fused coarse-to-fine by four
residual fusion blocks, and a convolutional head that ends in a sigmoid scaled by
``max_depth``. The output is **metric z-depth in metres** (distance along the optical axis), the
same quantity the synthetic world's depth maps store.

Checkpoints (never downloaded here; put the file under :func:`default_weights_path`, i.e.
``~/.cache/egoloc/depth/<file>`` or ``$EGOLOC_CACHE/depth/<file>``, or pass its path):

=============  ===========================================  ============================
arch           checkpoint file                              encoder / indoor max depth
=============  ===========================================  ============================
``dpt_small``  ``depth_anything_v2_metric_hypersim_vits.pth``  ViT-S/14, 20 m
``dpt_base``   ``depth_anything_v2_metric_hypersim_vitb.pth``  ViT-B/14, 20 m
``dpt_large``  ``depth_anything_v2_metric_hypersim_vitl.pth``  ViT-L/14, 20 m
=============  ===========================================  ============================

The outdoor (Virtual KITTI) checkpoints have the same layout and load with ``max_depth=80``.

Key mapping: the module names below are chosen so the public checkpoint's keys load one to one
(``pretrained.*`` = the DINOv2 encoder, whose names equal timm's ViT names;
``depth_head.projects.i``, ``depth_head.resize_layers.i``, ``depth_head.scratch.layerN_rn``,
``depth_head.scratch.refinenetN.{resConfUnit1,resConfUnit2,out_conv}``,
``depth_head.scratch.output_conv1``, ``depth_head.scratch.output_conv2.{0,2}``); the only key
of the checkpoint not used here is ``pretrained.mask_token`` (a training-time token), which is
dropped. The position embeddings are resampled to the input's patch grid the way DINOv2 does
(bicubic, scale factor ``(n + 0.1) / 37``, no antialiasing). This mapping follows the published
architecture; it has not been checked against the real checkpoint files, which cannot be
downloaded on the machines the project is built on: a mismatch shows up as an
:class:`~egoloc.errors.InputError` listing the missing and unexpected keys.

As a depth source of the pipeline (:class:`egoloc.geometry.depth.DepthSource`),
:class:`NetworkDepth` takes the median of the network's map over the central part of a box.

The paper's own network (DPT-Hybrid, Ranftl et al. 2021) predicts relative inverse depth and
has a different key layout; it is not supported.

Inference (:meth:`DepthNet.predict`): an RGB ``uint8`` frame ``(H, W, 3)`` is scaled to
``[0, 1]``, resized (bicubic) so both sides are multiples of 14, normalised with the ImageNet
mean and standard deviation, and the depth map is resized back to ``(H, W)`` (bilinear).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import timm
import torch
import torch.nn.functional as F
from numpy.typing import ArrayLike
from torch import nn

from egoloc.errors import InputError
from egoloc.geometry.depth import DepthEstimate, box_pixel_mask, check_depth_map, median_depth

logger = logging.getLogger("egoloc.models.depth_net")

PATCH_SIZE = 14
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_POS_EMBED_OFFSET = 0.1  # DINOv2's offset when resampling position embeddings
_HF = "https://huggingface.co/depth-anything"


@dataclass(frozen=True)
class DepthArch:
    """One network size.

    Args:
        encoder: timm model name of the DINOv2 encoder.
        layers: 0-based indices of the encoder blocks whose tokens feed the head.
        features: channels inside the fusion blocks.
        out_channels: channels of the four reassembled feature maps.
        max_depth: the depth (metres) the sigmoid output is scaled to.
        checkpoint: the public checkpoint file this architecture loads.
        url: where that file can be downloaded.
    """

    encoder: str
    layers: tuple[int, int, int, int]
    features: int
    out_channels: tuple[int, int, int, int]
    max_depth: float
    checkpoint: str
    url: str


def _hypersim(
    size: str,
    layers: tuple[int, int, int, int],
    features: int,
    out_channels: tuple[int, int, int, int],
) -> DepthArch:
    """The indoor (Hypersim, 20 m) metric model of one encoder ``size`` (``"Small"``, ...)."""
    checkpoint = f"depth_anything_v2_metric_hypersim_vit{size[0].lower()}.pth"
    return DepthArch(
        f"vit_{size.lower()}_patch14_dinov2",
        layers,
        features,
        out_channels,
        20.0,
        checkpoint,
        f"{_HF}/Depth-Anything-V2-Metric-Hypersim-{size}/resolve/main/{checkpoint}",
    )


ARCHS: dict[str, DepthArch] = {
    "dpt_small": _hypersim("Small", (2, 5, 8, 11), 64, (48, 96, 192, 384)),
    "dpt_base": _hypersim("Base", (2, 5, 8, 11), 128, (96, 192, 384, 768)),
    "dpt_large": _hypersim("Large", (4, 11, 17, 23), 256, (256, 512, 1024, 1024)),
}


def _arch(arch: str) -> DepthArch:
    """The architecture named ``arch``; :class:`InputError` for an unknown name."""
    if arch not in ARCHS:
        raise InputError("depth network", "arch", f"one of {sorted(ARCHS)}", arch)
    return ARCHS[arch]


# Checkpoint keys that exist in the public files but have no use at inference.
_UNUSED_KEYS = ("pretrained.mask_token",)


class _ResidualConvUnit(nn.Module):
    """``x + conv2(relu(conv1(relu(x))))`` with 3x3 convolutions."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class _FusionBlock(nn.Module):
    """Adds a refined skip map to the coarser path, refines, upsamples, projects (1x1)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.resConfUnit1 = _ResidualConvUnit(channels)
        self.resConfUnit2 = _ResidualConvUnit(channels)
        self.out_conv = nn.Conv2d(channels, channels, 1)

    def forward(
        self,
        path: torch.Tensor,
        skip: torch.Tensor | None = None,
        size: tuple[int, int] | None = None,
    ) -> torch.Tensor:
        """``path``, ``skip``: (B, C, h, w); output (B, C, *size) or (B, C, 2h, 2w)."""
        if skip is not None:
            path = path + self.resConfUnit1(skip)
        path = self.resConfUnit2(path)
        if size is None:
            path = F.interpolate(path, scale_factor=2.0, mode="bilinear", align_corners=True)
        else:
            path = F.interpolate(path, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(path)


class _Scratch(nn.Module):
    """The head's fusion part, named as in Depth Anything V2's checkpoints (``scratch.*``):
    a 3x3 projection of each reassembled map to ``features`` channels, four fusion blocks and
    the two output convolutions."""

    def __init__(self, features: int, out_channels: tuple[int, ...]) -> None:
        super().__init__()
        c = out_channels
        self.layer1_rn = nn.Conv2d(c[0], features, 3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(c[1], features, 3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(c[2], features, 3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(c[3], features, 3, padding=1, bias=False)
        self.refinenet1 = _FusionBlock(features)
        self.refinenet2 = _FusionBlock(features)
        self.refinenet3 = _FusionBlock(features)
        self.refinenet4 = _FusionBlock(features)
        self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 1, 1),
            nn.Sigmoid(),
        )


class _DPTHead(nn.Module):
    """Reassemble four token maps at strides 4/8/16/32 of the patch grid, fuse, regress depth."""

    def __init__(self, embed_dim: int, features: int, out_channels: tuple[int, ...]) -> None:
        super().__init__()
        c = out_channels
        self.projects = nn.ModuleList(nn.Conv2d(embed_dim, ch, 1) for ch in c)
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(c[0], c[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(c[1], c[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(c[3], c[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        self.scratch = _Scratch(features, c)

    def forward(self, tokens: list[torch.Tensor], grid: tuple[int, int]) -> torch.Tensor:
        """``tokens``: four (B, N, D) patch-token maps of an (gh, gw) grid, N = gh * gw.

        Returns:
            (B, 1, 14 gh, 14 gw) values in (0, 1).
        """
        gh, gw = grid
        maps = []
        for i, t in enumerate(tokens):
            x = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], gh, gw)
            maps.append(self.resize_layers[i](self.projects[i](x)))
        s = self.scratch
        rn = (s.layer1_rn, s.layer2_rn, s.layer3_rn, s.layer4_rn)
        l1, l2, l3, l4 = (layer(m) for layer, m in zip(rn, maps, strict=True))
        path = s.refinenet4(l4, size=l3.shape[2:])
        path = s.refinenet3(path, l3, size=l2.shape[2:])
        path = s.refinenet2(path, l2, size=l1.shape[2:])
        path = s.refinenet1(path, l1)
        out = s.output_conv1(path)
        out = F.interpolate(
            out, size=(gh * PATCH_SIZE, gw * PATCH_SIZE), mode="bilinear", align_corners=True
        )
        return s.output_conv2(out)


class DepthNet(nn.Module):
    """DINOv2 encoder + DPT head predicting metric z-depth (metres).

    Args:
        arch: a key of :data:`ARCHS`.
        max_depth: overrides the architecture's output range (e.g. 80 for the outdoor models).
    """

    def __init__(self, arch: str = "dpt_small", max_depth: float | None = None) -> None:
        super().__init__()
        spec = _arch(arch)
        self.arch = arch
        self.layers = spec.layers
        self.max_depth = float(spec.max_depth if max_depth is None else max_depth)
        # timm builds the ViT by name and types it as a plain nn.Module: its parts
        # (patch_embed, pos_embed, blocks, norm) are not known to the type checker.
        encoder: Any = timm.create_model(
            spec.encoder, pretrained=False, num_classes=0, img_size=518
        )
        self.pretrained = encoder
        self.depth_head = _DPTHead(encoder.embed_dim, spec.features, spec.out_channels)

    def _pos_embed(self, grid: tuple[int, int]) -> torch.Tensor:
        """The (1, 1 + gh * gw, D) position embeddings resampled to a (gh, gw) patch grid."""
        pos = self.pretrained.pos_embed
        n = pos.shape[1] - 1
        side = int(round(math.sqrt(n)))
        if grid == (side, side):
            return pos
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:].float()
        patch_pos = patch_pos.reshape(1, side, side, -1).permute(0, 3, 1, 2)
        scale = tuple((g + _POS_EMBED_OFFSET) / side for g in grid)
        patch_pos = F.interpolate(patch_pos, scale_factor=scale, mode="bicubic", antialias=False)
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid[0] * grid[1], -1)
        return torch.cat([cls_pos, patch_pos.to(pos.dtype)], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Depth of normalised images.

        Args:
            x: (B, 3, H, W) ImageNet-normalised RGB, H and W multiples of 14.

        Returns:
            (B, H, W) z-depth in metres, in (0, max_depth).
        """
        if x.ndim != 4 or x.shape[1] != 3 or x.shape[2] % PATCH_SIZE or x.shape[3] % PATCH_SIZE:
            raise ValueError(f"expected (B, 3, H, W) with H, W multiples of 14, got {x.shape}")
        grid = (x.shape[2] // PATCH_SIZE, x.shape[3] // PATCH_SIZE)
        vit = self.pretrained
        tokens = vit.patch_embed.proj(x).flatten(2).transpose(1, 2)
        tokens = torch.cat([vit.cls_token.expand(x.shape[0], -1, -1), tokens], dim=1)
        tokens = tokens + self._pos_embed(grid)
        taken = []
        for i, block in enumerate(vit.blocks[: max(self.layers) + 1]):
            tokens = block(tokens)
            if i in self.layers:
                taken.append(vit.norm(tokens)[:, 1:])
        return self.depth_head(taken, grid)[:, 0] * self.max_depth

    @torch.inference_mode()
    def predict(self, image: np.ndarray, input_size: int | None = None) -> np.ndarray:
        """Depth map of one frame.

        Args:
            image: (H, W, 3) RGB uint8.
            input_size: network input's shorter side (Depth Anything's protocol uses 518; the
                longer side keeps the aspect ratio); ``None`` keeps the frame's own size, each
                side rounded to the nearest multiple of 14 (fast on a CPU).

        Returns:
            (H, W) float32 z-depth in metres.
        """
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
        h, w = image.shape[:2]
        in_h, in_w = network_input_size(h, w, input_size)
        resized = cv2.resize(
            image.astype(np.float32) / 255.0, (in_w, in_h), interpolation=cv2.INTER_CUBIC
        )
        x = (resized - np.asarray(IMAGENET_MEAN, np.float32)) / np.asarray(IMAGENET_STD, np.float32)
        device = next(self.parameters()).device
        batch = torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None].to(device)
        self.eval()
        depth = self(batch)[:, None]
        depth = F.interpolate(depth, size=(h, w), mode="bilinear", align_corners=True)
        return depth[0, 0].float().cpu().numpy()


class NetworkDepth:
    """Median of a monocular depth network's map over the central part of the box.

    Args:
        model: anything with ``predict(image (H, W, 3) uint8, input_size) -> (H, W)`` float
            depth, e.g. :class:`DepthNet`.
        shrink: central part of the box used (see :func:`egoloc.geometry.depth.shrink_box`).
        input_size: the network's input size (see :meth:`DepthNet.predict`); ``None`` = the
            frame's own size rounded to the patch size.
    """

    name = "network"

    def __init__(self, model: Any, shrink: float = 0.5, input_size: int | None = None):
        self.model = model
        self.shrink = float(shrink)
        self.input_size = input_size

    def depth_map(self, frame_number: int, image: np.ndarray | None = None) -> np.ndarray:
        """(H, W) float32 metric depth of the frame (``image`` is required)."""
        if image is None:
            raise ValueError(f"the network depth source needs the image of frame {frame_number}")
        depth = self.model.predict(image, input_size=self.input_size)
        return check_depth_map(depth, image, "depth network output")

    def object_depth(
        self, frame_number: int, box_xyxy: ArrayLike, image: np.ndarray | None = None
    ) -> DepthEstimate | None:
        """See :class:`egoloc.geometry.depth.DepthSource` (``image`` is required)."""
        depth = self.depth_map(frame_number, image)
        mask = box_pixel_mask(box_xyxy, depth.shape, self.shrink)
        return median_depth(depth[mask], 1, self.name)


def network_input_size(height: int, width: int, input_size: int | None) -> tuple[int, int]:
    """The (height, width) a frame is resized to before the network, multiples of 14.

    With ``input_size``, the frame is scaled so its shorter side is ``input_size`` and each side
    is rounded to the nearest multiple of 14, never below ``input_size`` (Depth Anything's
    "lower bound" resize); without it, each side of the frame itself is rounded (at least 14).
    """
    if input_size is None:
        return (
            max(PATCH_SIZE, round(height / PATCH_SIZE) * PATCH_SIZE),
            max(PATCH_SIZE, round(width / PATCH_SIZE) * PATCH_SIZE),
        )
    scale = input_size / min(height, width)
    out = []
    for s in (height * scale, width * scale):
        m = round(s / PATCH_SIZE) * PATCH_SIZE
        if m < input_size:
            m = math.ceil(s / PATCH_SIZE) * PATCH_SIZE
        out.append(int(m))
    return out[0], out[1]


def default_weights_path(arch: str = "dpt_small") -> Path:
    """Where the checkpoint of ``arch`` is looked for: ``$EGOLOC_CACHE/depth/<file>``, with
    ``EGOLOC_CACHE`` defaulting to ``~/.cache/egoloc``."""
    root = Path(os.environ.get("EGOLOC_CACHE", Path.home() / ".cache" / "egoloc"))
    return root / "depth" / _arch(arch).checkpoint


def load_depth_model(
    path: str | os.PathLike[str] | None,
    arch: str = "dpt_small",
    device: str | torch.device = "cpu",
    max_depth: float | None = None,
) -> DepthNet:
    """Build the network and load its weights, in eval mode on ``device``.

    Args:
        path: the checkpoint (a state dict in Depth Anything V2's key layout, possibly nested
            under ``"state_dict"``); ``None`` gives random weights, for tests only (a warning
            is logged).
        arch: a key of :data:`ARCHS`.
        device: where the model runs.
        max_depth: overrides the architecture's output range (80 for the outdoor checkpoints).

    Raises:
        InputError: the file is missing (the message names it, the expected location
            :func:`default_weights_path` and the download address), unreadable, or its keys or
            shapes do not match ``arch``.
    """
    spec = _arch(arch)
    if path is not None:
        path = Path(path).expanduser()
        if not path.is_file():
            raise InputError(
                path,
                None,
                f"the {arch} depth checkpoint {spec.checkpoint} (no network here: download it "
                f"from {spec.url} and put it at {default_weights_path(arch)} or pass its path)",
            )
    model = DepthNet(arch, max_depth=max_depth)
    if path is None:
        logger.warning("depth network %s has RANDOM weights (tests only): depths are noise", arch)
    else:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # any unpickling failure means the file is not a checkpoint
            raise InputError(
                path, None, "a PyTorch state dict saved with torch.save", str(e)
            ) from None
        if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
            state = state["state_dict"]
        if not isinstance(state, dict):
            raise InputError(path, None, "a state dict (name -> tensor)", type(state).__name__)
        _load_state(model, state, path, arch)
    return model.to(device).eval()


def _load_state(model: DepthNet, state: dict, path: Path, arch: str) -> None:
    """Load a checkpoint's tensors strictly, as :class:`InputError` on any mismatch."""
    state = {k: v for k, v in state.items() if k not in _UNUSED_KEYS}
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(
        k for k in set(own) & set(state) if getattr(state[k], "shape", None) != own[k].shape
    )
    if missing or unexpected or wrong:
        logger.error(
            "%s: missing keys %s; unexpected keys %s; keys of another shape %s",
            path,
            missing,
            unexpected,
            wrong,
        )
        first = (missing + unexpected + wrong)[0]
        raise InputError(
            path,
            f"state dict key {first}",
            f"the {arch} layout of {ARCHS[arch].checkpoint}",
            f"{len(missing)} missing, {len(unexpected)} unexpected, {len(wrong)} mis-shaped keys",
        )
    model.load_state_dict(state, strict=True)
