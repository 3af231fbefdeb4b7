"""Every depth source by name: the factory of the localisation stage.

The sources themselves live below: the pure ones (SfM points, the synthetic truth, noise,
random) in :mod:`egoloc.geometry.depth`, the monocular network's in
:mod:`egoloc.models.depth_net`; this is the one place that knows them all. The network is never
loaded here: it comes in loaded (:func:`egoloc.stages.models.load_depth_network`).
"""

from __future__ import annotations

from typing import Any

from egoloc.errors import InputError
from egoloc.geometry.depth import DepthSource, NoisyDepth, RandomDepth, SfMPointsDepth, TrueDepth

DEPTH_SOURCES = ("network", "sfm", "true", "noisy:<inner>", "random")
"""The names :func:`make_depth_source` accepts (``<inner>`` is any of the others)."""


def _required(ctx: dict[str, Any], key: str, name: str) -> Any:
    if ctx.get(key) is None:
        raise InputError("depth source", name, f"the setting '{key}'")
    return ctx[key]


def make_depth_source(name: str, **ctx: Any) -> DepthSource:
    """Build a depth source by name, picking the settings it needs from ``ctx``.

    Names and their settings (others in ``ctx`` are ignored, so one context serves all):

    * ``"sfm"``: ``clip_poses`` (required), ``min_points`` (3), ``shrink`` (1.0), ``grow``
      (``(2.0, 3.0)``), ``min_window`` (0.1).
    * ``"network"``: ``model`` (required: the loaded network,
      :func:`egoloc.stages.models.load_depth_network`), ``shrink`` (0.5), ``input_size``
      (None).
    * ``"true"``: ``depth_fn`` (required), ``ids_fn`` and ``object_id`` (optional),
      ``shrink`` (0.5).
    * ``"noisy:<inner>"``: the inner source's settings plus ``scale_sigma`` and ``shift_sigma``
      (0.0 each, at least one > 0) and ``seed`` (0).
    * ``"random"``: ``low`` (0.3), ``high`` (5.0), ``seed`` (0).

    Raises:
        InputError: an unknown name or a missing required setting.
    """
    if name.startswith("noisy:"):
        inner = make_depth_source(name.split(":", 1)[1], **ctx)
        scale_sigma = float(ctx.get("scale_sigma", 0.0))
        shift_sigma = float(ctx.get("shift_sigma", 0.0))
        if scale_sigma <= 0 and shift_sigma <= 0:
            raise InputError("depth source", name, "scale_sigma > 0 or shift_sigma > 0")
        return NoisyDepth(inner, scale_sigma, shift_sigma, int(ctx.get("seed", 0)))
    if name == "sfm":
        return SfMPointsDepth(
            _required(ctx, "clip_poses", name),
            min_points=int(ctx.get("min_points", 3)),
            shrink=float(ctx.get("shrink", 1.0)),
            grow=tuple(ctx.get("grow", (2.0, 3.0))),
            min_window=float(ctx.get("min_window", 0.1)),
        )
    if name == "network":
        from egoloc.models.depth_net import NetworkDepth  # torch and timm: only when used

        return NetworkDepth(
            _required(ctx, "model", name),
            shrink=float(ctx.get("shrink", 0.5)),
            input_size=ctx.get("input_size"),
        )
    if name == "true":
        return TrueDepth(
            _required(ctx, "depth_fn", name),
            ids_fn=ctx.get("ids_fn"),
            object_id=ctx.get("object_id"),
            shrink=float(ctx.get("shrink", 0.5)),
        )
    if name == "random":
        return RandomDepth(
            float(ctx.get("low", 0.3)), float(ctx.get("high", 5.0)), int(ctx.get("seed", 0))
        )
    raise InputError("depth source", None, f"one of {', '.join(DEPTH_SOURCES)}", name)
