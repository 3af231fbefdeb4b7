"""``egoloc synth``: generate a synthetic world as an Ego4D-format dataset.

Example::

    egoloc synth --out data/synth --seed 0 --scenes 2 --clips-per-scene 2 --frames 300 \
        --queries-per-clip 6 --difficulty medium --size 480x360
"""

from __future__ import annotations

import argparse

from egoloc.data.synthetic.export import generate_world
from egoloc.data.synthetic.settings import DIFFICULTIES, WorldSettings
from egoloc.errors import InputError


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> ``(W, H)``, positive integers."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError("--size", None, "WIDTHxHEIGHT, e.g. 480x360", text) from None
    if w <= 0 or h <= 0:
        raise InputError("--size", None, "a positive width and height", text)
    return w, h


def add_world_arguments(
    parser: argparse.ArgumentParser, defaults: WorldSettings | None = None
) -> None:
    """The world's settings as options (``egoloc synth`` and the benchmarks share them)."""
    d = defaults or WorldSettings()
    parser.add_argument("--scenes", type=int, default=d.scenes, help="rooms (one scan/video each)")
    parser.add_argument("--clips-per-scene", type=int, default=d.clips_per_scene)
    parser.add_argument("--frames", type=int, default=d.frames, help="frames per clip (5 fps)")
    parser.add_argument("--queries-per-clip", type=int, default=d.queries_per_clip)
    parser.add_argument("--difficulty", choices=sorted(DIFFICULTIES), default=d.difficulty)
    parser.add_argument("--size", default=f"{d.width}x{d.height}", help="frame size WxH")
    parser.add_argument(
        "--renderings",
        type=int,
        default=d.renderings_per_scan,
        help="reference renderings per scan",
    )


def world_settings(args: argparse.Namespace) -> WorldSettings:
    """The :class:`WorldSettings` of options added by :func:`add_world_arguments`."""
    width, height = parse_size(args.size)
    return WorldSettings(
        scenes=args.scenes,
        clips_per_scene=args.clips_per_scene,
        frames=args.frames,
        queries_per_clip=args.queries_per_clip,
        difficulty=args.difficulty,
        width=width,
        height=height,
        renderings_per_scan=args.renderings,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``egoloc synth``."""
    parser.add_argument("--out", required=True, help="dataset folder to create")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    add_world_arguments(parser)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing folder")


def run(args: argparse.Namespace) -> int:
    """Generate the world and print where it is."""
    settings = world_settings(args)
    manifest = generate_world(args.out, args.seed, settings, overwrite=args.overwrite)
    print(f"synthetic world: {manifest.root / 'manifest.json'}")
    return 0
