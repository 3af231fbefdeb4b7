"""The localisation stage of one query: its depth source built from the settings, then
:func:`egoloc.vq3d.localize_query` on its selected response frames.

Both chains (:func:`egoloc.pipeline.run_clip`, ``egoloc locate``) call :func:`localize`; what
differs is only where the frames come from (``read_image``) and, in the synthetic world, the
true depth (``truth``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from egoloc.geometry.depth import DepthSource
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.retrieval.result import QueryResponse
from egoloc.stages.depth import make_depth_source
from egoloc.vq3d import LocalizationConfig, QueryLocation, localize_query


def localize(
    response: QueryResponse,
    poses: ClipPoses,
    config: LocalizationConfig,
    read_image: Callable[[int], np.ndarray],
    depth_model: Any = None,
    truth: Callable[[], Mapping[str, Any]] | None = None,
) -> QueryLocation:
    """Localise one query from its selected response frames.

    Args:
        response: the query's score signal with its ``selected`` frames.
        poses: the clip's poses.
        config: the localisation settings (method, aggregation, depth source and its
            ``depth_settings``).
        read_image: ``read_image(frame) -> (H, W, 3) uint8`` RGB, for the network's depth.
        depth_model: the loaded depth network (:class:`egoloc.stages.models.Models`), for
            ``depth: network``.
        truth: ``truth() -> {"depth_fn", "ids_fn", "object_id"}``, the synthetic world's true
            depth of the query's object, for ``depth: true`` (called only then).

    Returns:
        The query's location (nulls with a ``reason`` where there is none).
    """
    depth: DepthSource | None = None
    reader = None
    if config.method == "backproject":
        depth, reader = query_depth(config, poses, read_image, depth_model, truth)
    return localize_query(response, poses, depth, config, reader)


def query_depth(
    config: LocalizationConfig,
    poses: ClipPoses,
    read_image: Callable[[int], np.ndarray],
    depth_model: Any = None,
    truth: Callable[[], Mapping[str, Any]] | None = None,
) -> tuple[DepthSource, Callable[[int], np.ndarray] | None]:
    """The object-depth source the settings name (``config.depth``), and the image reader it
    needs (``None`` when it needs no image). Arguments as for :func:`localize`."""
    ctx: dict[str, Any] = {"clip_poses": poses, "model": depth_model, **config.depth_settings}
    if "true" in config.depth and truth is not None:
        ctx.update(truth())
    depth = make_depth_source(config.depth, **ctx)
    return depth, read_image if "network" in config.depth else None
