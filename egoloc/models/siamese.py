"""The Siamese head: one projection shared by the visual crop and the proposals, then a
bilinear similarity.

``embed`` maps RoI features ``(N, C, S, S)`` to unit embeddings ``(N, D)``: an optional 1x1
convolution to the block width, four residual blocks (two 3x3 convolutions with GroupNorm each,
the second GroupNorm starting at zero so a block starts as the identity), global average
pooling, a two-layer MLP with ReLU (hidden size 1024 in the paper), a BatchNorm without affine
parameters that removes the component all embeddings share, and L2 normalisation.
``logits(q, p) = s * q W p^T + b``: a bilinear form (W starts as the identity, i.e. cosine
similarity) with a learnt scale ``s`` and a bias ``b``; the score is its sigmoid, in ``[0, 1]``.
Scoring Q queries against one frame's N proposals embeds the proposals once and costs one
``(Q, D) x (D, N)`` product after that.

In training mode the BatchNorm uses the statistics of the batch, so crops and proposals of a
training batch are embedded in one call (:meth:`SiameseHead.forward` and the training loss do);
in eval mode (inference) it uses its running statistics and an embedding depends on its RoI
alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from egoloc.errors import InputError


@dataclass
class HeadConfig:
    """Shape of the Siamese head.

    Args:
        in_channels: C of the detector's RoI features.
        channels: width of the residual blocks (``in_channels`` in the paper; narrower on CPU).
        num_blocks: residual blocks (the paper: 4).
        hidden: MLP hidden size (the paper: 1024).
        embed_dim: D, the embedding size.
        groups: GroupNorm groups in each block (must divide ``channels``).
    """

    in_channels: int = 256
    channels: int = 256
    num_blocks: int = 4
    hidden: int = 1024
    embed_dim: int = 1024
    groups: int = 32

    def __post_init__(self) -> None:
        for name in ("in_channels", "channels", "num_blocks", "hidden", "embed_dim", "groups"):
            if int(getattr(self, name)) < 1:
                raise InputError("head config", name, "a positive integer", getattr(self, name))
        if self.channels % self.groups:
            raise InputError(
                "head config", "groups", f"a divisor of channels={self.channels}", self.groups
            )


class ResidualBlock(nn.Module):
    """``x + GN(conv(ReLU(GN(conv(x)))))``, then ReLU; shape-preserving ``(N, C, S, S)``."""

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(groups, channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(groups, channels)
        self.relu = nn.ReLU(inplace=True)
        nn.init.zeros_(self.norm2.weight)  # each block starts as the identity

    def forward(self, x: Tensor) -> Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        return self.relu(x + self.norm2(self.conv2(y)))


class SiameseHead(nn.Module):
    """Projection shared by crops and proposals, and a bilinear similarity with bias.

    Args:
        config: the head's shape.
    """

    def __init__(self, config: HeadConfig) -> None:
        super().__init__()
        self.config = config
        c = config.channels
        self.stem = (
            nn.Identity()
            if config.in_channels == c
            else nn.Sequential(nn.Conv2d(config.in_channels, c, 1), nn.ReLU(inplace=True))
        )
        self.blocks = nn.Sequential(
            *(ResidualBlock(c, config.groups) for _ in range(config.num_blocks))
        )
        self.mlp = nn.Sequential(
            nn.Linear(c, config.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.hidden, config.embed_dim),
        )
        # removes the component every embedding shares (ReLU features are all positive), so
        # that cosine similarities spread over [-1, 1] from the start
        self.center = nn.BatchNorm1d(config.embed_dim, affine=False)
        d = config.embed_dim
        # W starts as the identity (cosine similarity); the scale is learnt in log space
        self.bilinear = nn.Parameter(torch.eye(d) + torch.randn(d, d) / (10 * math.sqrt(d)))
        self.log_scale = nn.Parameter(torch.tensor(math.log(5.0)))
        self.bias = nn.Parameter(torch.zeros(()))

    def embed(self, roi_feats: Tensor) -> Tensor:
        """Embeddings of RoI features.

        Args:
            roi_feats: ``(N, C, S, S)``.

        Returns:
            ``(N, D)``.
        """
        if roi_feats.ndim != 4 or roi_feats.shape[1] != self.config.in_channels:
            raise ValueError(
                f"roi_feats: expected (N, {self.config.in_channels}, S, S), got "
                f"{tuple(roi_feats.shape)}"
            )
        x = self.blocks(self.stem(roi_feats))
        return nn.functional.normalize(self.center(self.mlp(x.mean(dim=(2, 3)))), dim=1)

    def logits(self, query_emb: Tensor, prop_emb: Tensor) -> Tensor:
        """Bilinear similarity with bias of every query against every proposal.

        Args:
            query_emb: ``(Q, D)``.
            prop_emb: ``(N, D)``.

        Returns:
            ``(Q, N)`` logits (the score is their sigmoid).
        """
        return self.log_scale.exp() * (query_emb @ self.bilinear) @ prop_emb.T + self.bias

    def forward(self, crop_feats: Tensor, prop_feats: Tensor) -> Tensor:
        """Score each sample's proposals against its own crop.

        Args:
            crop_feats: ``(B, C, S, S)``.
            prop_feats: ``(B, K, C, S, S)``.

        Returns:
            ``(B, K)`` probabilities in ``[0, 1]``.
        """
        b, k = prop_feats.shape[:2]
        if crop_feats.shape[0] != b:
            raise ValueError(f"crop_feats has {crop_feats.shape[0]} samples, prop_feats {b}")
        emb = self.embed(torch.cat([crop_feats, prop_feats.flatten(0, 1)]))
        q = self.log_scale.exp() * emb[:b] @ self.bilinear  # (B, D)
        p = emb[b:].view(b, k, -1)  # (B, K, D)
        return torch.sigmoid(torch.einsum("bd,bkd->bk", q, p) + self.bias)
