"""``egoloc poses``: bad input gives one line naming the file (exit code 2); on the real scan
renderings of the fixture (slow), every image is posed within millimetres or flagged."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from egoloc.cli import main
from egoloc.errors import InputError
from egoloc.geometry.clip_poses import pose_clip
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.poses import add_arguments, config
from egoloc.report.ply import read_ply


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("egoloc poses: error: ")
    return err[0]


def _image(path: Path, width: int = 64, height: int = 48) -> None:
    cv2.imwrite(str(path), np.full((height, width, 3), 90, np.uint8))


def test_bad_folders(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    images, out = tmp_path / "images", tmp_path / "out"
    images.mkdir()
    argv = ["poses", "--images", str(images), "--out", str(out)]
    assert f"{images}: expected at least two images" in _fails(argv, capsys)
    _image(images / "a.jpg")
    assert "got 'one (a.jpg)'" in _fails(argv, capsys)
    (images / "b.jpg").write_bytes(b"\xff\xd8 cut short")
    assert f"{images / 'b.jpg'}: expected a readable image file" in _fails(argv, capsys)
    _image(images / "b.jpg", 48, 64)
    assert f"{images / 'b.jpg'}: expected 64x48 pixels like a.jpg" in _fails(argv, capsys)
    assert not out.exists()


def test_bad_geo(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    images = tmp_path / "images"
    images.mkdir()
    for k in range(3):
        _image(images / f"geo_{k}.jpg")
    geo = tmp_path / "geo.txt"
    argv = ["poses", "--images", str(images), "--out", str(tmp_path / "out"), "--geo", str(geo)]
    geo.write_text("geo_0.jpg 0 0 0\ngeo_7.jpg 1 0 0\ngeo_2.jpg 0 1 0\n")
    assert f"{geo}: geo_7.jpg: expected the name of an image in {images}" in _fails(argv, capsys)
    geo.write_text("geo_0.jpg 0 0 0\n\ngeo_1.jpg 1 0 0\n")
    assert f"{geo}: expected at least 3 'name X Y Z' lines" in _fails(argv, capsys)
    geo.write_text("geo_0.jpg 0 0\n")
    assert f"{geo}: line 1: expected 'name X Y Z'" in _fails(argv, capsys)


def test_a_camera_each_unless_a_video() -> None:
    """``--cameras``: per image for photos, shared for ``--sequential``, as asked otherwise."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--images", "in", "--out", "out"]
    assert config(parser.parse_args(base)).camera_per_image
    assert not config(parser.parse_args([*base, "--sequential"])).camera_per_image
    assert not config(parser.parse_args([*base, "--cameras", "shared"])).camera_per_image
    both = [*base, "--sequential", "--cameras", "per-image"]
    assert config(parser.parse_args(both)).camera_per_image


def test_a_clip_refuses_a_camera_each(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="camera_per_image: expected false for a clip"):
        pose_clip([(0, tmp_path / "a.jpg")], None, tmp_path, SfMConfig(camera_per_image=True))


@pytest.mark.slow
def test_fixture_scan_posed_or_flagged(tmp_path: Path, egoloc_release_dir: Path) -> None:
    """The fixture's 28 renderings of a Matterport scan: every image posed or flagged, the
    median centre error under 5 mm, no unflagged pose over 5 cm."""
    scan = egoloc_release_dir / "geo_register" / "unict_3dscan_004"
    out = tmp_path / "out"
    argv = ["poses", "--images", str(scan), "--out", str(out), "--geo", str(scan / "geo.txt"),
            "--max-image-size", "1000"]  # fmt: skip
    assert main(argv) == 0
    table = json.loads((out / "images.json").read_text())
    rows = table["per_image"]
    assert len(rows) == table["images"] == 28
    assert all(r["posed"] for r in rows)
    kept = [r["centre_error_m"] for r in rows if r["verified"]]
    assert len(kept) >= 20
    assert np.median(kept) < 0.005
    assert max(kept) < 0.05
    assert table["registrations"][0]["residual_m"] < 0.005
    poses = ClipPoses.load(out)
    assert poses.registered and poses.units == "metres"
    assert sorted(poses.frame_cameras) == list(range(28))  # a camera each, by default
    # the intrinsics of one camera, pooled: one focal length, the median of the images' own
    assert len({r["focal_px"] for r in rows}) == 1 and rows[0]["focal_px"] > 0
    assert sorted(poses.unverified) == [i for i, r in enumerate(rows) if not r["verified"]]
    points, colors = read_ply(out / "scene.ply")
    assert len(points) > len(poses.points3d)  # the points and the cameras' markers
    assert "geo_0.jpg" in (out / "images.txt").read_text()
