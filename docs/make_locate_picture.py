"""Make the README's report picture: ``egoloc locate`` on a walk of the synthetic world, then a
screenshot of its ``index.html`` with a headless Chromium.

    python docs/make_locate_picture.py [--work work/locate_picture] [--chromium chromium]

Writes ``docs/img/locate_report.png``. The walk is encoded as an MP4 and the photo is the
visual crop of the query with the longest response track, as in the end-to-end test.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from egoloc.data.ego4d.vq2d import load_vq2d
from egoloc.data.synthetic.export import generate_world
from egoloc.data.synthetic.settings import WorldSettings
from egoloc.data.video import write_video
from egoloc.locate.run import locate

REPO = Path(__file__).resolve().parents[1]
SETTINGS = WorldSettings(
    scenes=1, clips_per_scene=1, frames=80, queries_per_clip=3, difficulty="easy",
    width=320, height=240, renderings_per_scan=0,
)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=REPO / "work" / "locate_picture")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--chromium", default="chromium", help="a Chromium or Chrome executable")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "img" / "locate_report.png")
    args = p.parse_args(argv)
    browser = shutil.which(args.chromium)
    if browser is None:
        p.error(f"{args.chromium!r} not found: pass --chromium with a Chromium or Chrome")
    manifest = generate_world(args.work / "world", args.seed, SETTINGS)
    query = max(
        load_vq2d(manifest.vq2d).by_key.values(),
        key=lambda q: (len(q.response_track), q.key.qset_id),
    )
    clip = query.key.clip_uid
    frames = [manifest.frames.read(clip, f) for f in manifest.frames.frame_numbers(clip)]
    video = write_video(frames, args.work / "walk.mp4", fps=5)
    x1, y1, x2, y2 = np.round(query.visual_crop.xyxy).astype(int)
    photo = args.work / "photo.png"
    crop = frames[query.visual_crop.frame_number][y1:y2, x1:x2]
    cv2.imwrite(str(photo), cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
    out = args.work / "report"
    answer = locate(video, photo, out, at_frame=query.query_frame)
    print("\n".join(answer.lines()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        [
            browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
            f"--screenshot={args.out.resolve()}", "--window-size=1100,1700",
            (out / "index.html").resolve().as_uri(),
        ],
        check=True,
        capture_output=True,
    )  # fmt: skip
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
