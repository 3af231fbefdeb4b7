"""The networks of a run, loaded in one place and passed to the stages.

* the retrieval model (frozen detector + Siamese head) of a checkpoint, by default the one the
  package ships (:func:`egoloc.models.module.load_retrieval_model`);
* the monocular depth network (:func:`egoloc.models.depth_net.load_depth_model`), only when a
  stage needs it (:func:`needs_depth_network`): from an explicit checkpoint, else the
  ``weights`` of the localisation's ``depth_settings``, else the usual cache
  (:func:`egoloc.models.depth_net.default_weights_path`), with an error naming the missing file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # importing them would pull in Lightning and timm
    from egoloc.models.depth_net import DepthNet
    from egoloc.models.module import RetrievalModel
    from egoloc.vq3d import LocalizationConfig


@dataclass(frozen=True)
class Models:
    """The loaded networks.

    Attributes:
        retrieval: the retrieval model.
        depth: the depth network, or ``None`` when no stage of the run needs one.
    """

    retrieval: RetrievalModel
    depth: DepthNet | None = None

    @cached_property
    def retrieval_id(self) -> str:
        """The retrieval model's fingerprint (the key of the score caches), computed once."""
        from egoloc.retrieval.scoring import model_identity

        return model_identity(self.retrieval)


def needs_depth_network(config: LocalizationConfig) -> bool:
    """Whether the localisation settings use the depth network."""
    return config.method == "backproject" and "network" in config.depth


def load_depth_network(
    weights: str | os.PathLike[str] | None = None,
    settings: Mapping[str, Any] | None = None,
    device: str = "cpu",
) -> DepthNet:
    """The depth network, in eval mode on ``device``.

    Args:
        weights: its checkpoint (default: ``settings["weights"]``, else the usual cache's file
            of the architecture).
        settings: the localisation's ``depth_settings``: ``arch`` (``"dpt_small"``),
            ``weights``, ``max_depth`` and ``device`` (instead of ``device``) are read.
        device: where it runs.

    Raises:
        InputError: a missing or unreadable checkpoint (see
            :func:`egoloc.models.depth_net.load_depth_model`).
    """
    from egoloc.models.depth_net import default_weights_path, load_depth_model

    settings = settings or {}
    arch = settings.get("arch", "dpt_small")
    return load_depth_model(
        weights or settings.get("weights") or default_weights_path(arch),
        arch=arch,
        device=settings.get("device", device),
        max_depth=settings.get("max_depth"),
    )


def load_models(
    checkpoint: str | os.PathLike[str] | None = None,
    *,
    depth: bool = False,
    depth_weights: str | os.PathLike[str] | None = None,
    depth_settings: Mapping[str, Any] | None = None,
    device: str = "cpu",
) -> Models:
    """Load the networks of a run.

    Args:
        checkpoint: the retrieval checkpoint (default: the shipped synthetic model).
        depth: load the depth network too (see :func:`load_depth_network` for
            ``depth_weights`` and ``depth_settings``).
        device: where they run.

    Raises:
        InputError: a missing or unreadable checkpoint.
    """
    from egoloc.models.module import DEFAULT_CHECKPOINT, load_retrieval_model

    retrieval = load_retrieval_model(checkpoint or DEFAULT_CHECKPOINT, device=device)
    network = load_depth_network(depth_weights, depth_settings, device) if depth else None
    return Models(retrieval, network)
