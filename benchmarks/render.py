"""Benchmark of the synthetic world: rendering speed and how well pycolmap recovers a clip.

Makes its own data from the seed (one scene, one clip), then:

* ``render_fps``: frames per second of the ray caster alone (casting, shading, texture
  sampling) at the clip size, over the clip's trajectory, wall clock; ``render_cpu_fps`` the
  same per second of this process's CPU time (what one idle core gives; on a shared machine
  the wall-clock figure depends on the load, reported as ``load_average``);
* ``generate_fps``: frames per second of :func:`generate_world` end to end (scene, textures,
  renderings, sensor effects, JPEG, depth and id maps, annotation files);
* ``registered_fraction``: share of the clip's frames the incremental mapper posed in its
  largest model (known intrinsics, no localisation of left-out frames);
* ``median_center_error_rel`` and ``within_2pct``: camera-centre error after a Sim3 fit,
  over the room's longest side (:func:`egoloc.data.synthetic.truth.centre_errors`).

Usage::

    python benchmarks/render.py --seed 0 --json out.json [--frames 300] [--difficulty medium]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from egoloc.cli import setup_logging
from egoloc.data.synthetic.cameras import clip_camera
from egoloc.data.synthetic.export import generate_world, world_scene
from egoloc.data.synthetic.render import Renderer
from egoloc.data.synthetic.settings import DIFFICULTIES, WorldSettings
from egoloc.data.synthetic.truth import centre_errors, load_clip_truth, load_world
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.reconstruction import reconstruct
from egoloc.utils.io import write_json


def render_speed(seed: int, settings: WorldSettings, poses: np.ndarray) -> tuple[float, float]:
    """Frames per wall-clock second and per CPU second of :meth:`Renderer.render` along
    ``poses (F, 4, 4)``."""
    scene = world_scene(seed, 0, settings)
    renderer = Renderer(scene, clip_camera(settings))
    renderer.render(poses[0])  # warm-up
    wall, cpu = time.perf_counter(), time.process_time()
    for T in poses:
        renderer.render(T)
    return len(poses) / (time.perf_counter() - wall), len(poses) / (time.process_time() - cpu)


def run(seed: int, frames: int, difficulty: str, work: Path, threads: int) -> dict:
    """Generate, time and reconstruct; returns the figures."""
    settings = WorldSettings(
        clips_per_scene=1,
        frames=frames,
        difficulty=difficulty,
        queries_per_clip=6,
        renderings_per_scan=36,
    )
    start = time.perf_counter()
    world = generate_world(work / "world", seed, settings, overwrite=True)
    generate_s = time.perf_counter() - start
    clip_uid = next(iter(load_world(world)["clips"]))
    truth = load_clip_truth(world, clip_uid)
    load = os.getloadavg()[0]
    fps, cpu_fps = render_speed(seed, settings, truth.T_world_cam)

    start = time.perf_counter()
    items = [(i, world.frames.path(clip_uid, i)) for i in range(truth.n_frames)]
    poses = reconstruct(
        items, work / "sfm", SfMConfig(localize=False, num_threads=threads), camera=truth.camera
    )
    sfm_s = time.perf_counter() - start
    main_model = np.where((poses.model_id == 0)[:, None, None], poses.T_world_cam, np.nan)
    errors, _ = centre_errors(main_model, truth.T_world_cam, truth.room_size)
    return {
        "seed": seed,
        "difficulty": difficulty,
        "frames": frames,
        "size": [settings.width, settings.height],
        "room_size": truth.room_size.tolist(),
        "render_fps": fps,
        "render_cpu_fps": cpu_fps,
        "load_average": load,
        "cpu_cores": os.cpu_count(),
        "generate_fps": (frames + settings.renderings_per_scan) / generate_s,
        "generate_s": generate_s,
        "sfm_s": sfm_s,
        "sfm_models": int(poses.model_id.max() + 1),
        "registered_fraction": float(np.mean(np.isfinite(errors))),
        "median_center_error_rel": float(np.nanmedian(errors)),
        "within_2pct": float(np.mean(errors < 0.02)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, required=True, help="output JSON")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--difficulty", choices=sorted(DIFFICULTIES), default="medium")
    parser.add_argument("--threads", type=int, default=2, help="SfM threads")
    parser.add_argument(
        "--work", type=Path, default=None, help="keep data here (default: temporary)"
    )
    args = parser.parse_args()
    setup_logging()
    if args.work is None:
        with tempfile.TemporaryDirectory() as tmp:
            result = run(args.seed, args.frames, args.difficulty, Path(tmp), args.threads)
    else:
        result = run(args.seed, args.frames, args.difficulty, args.work, args.threads)
    write_json(args.json, result)
    width = max(len(k) for k in result)
    for key, value in result.items():
        shown = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"{key:<{width}}  {shown}")


if __name__ == "__main__":
    main()
