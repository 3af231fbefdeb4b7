"""Realism for structure from motion: pycolmap recovers the camera path of a synthetic clip."""

from __future__ import annotations

import numpy as np
import pytest

from egoloc.data.synthetic.export import generate_world
from egoloc.data.synthetic.settings import WorldSettings
from egoloc.data.synthetic.truth import centre_errors, load_clip_truth, load_world
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.reconstruction import reconstruct


@pytest.mark.slow
def test_pycolmap_recovers_a_medium_clip(tmp_path) -> None:
    settings = WorldSettings(
        clips_per_scene=1,
        frames=40,
        queries_per_clip=0,
        width=320,
        height=240,
        renderings_per_scan=0,
    )
    world = generate_world(tmp_path / "world", 11, settings)
    clip_uid = next(iter(load_world(world)["clips"]))
    truth = load_clip_truth(world, clip_uid)
    frames = [(i, world.frames.path(clip_uid, i)) for i in range(truth.n_frames)]
    poses = reconstruct(frames, tmp_path / "sfm", SfMConfig(localize=False), camera=truth.camera)
    main_model = np.where((poses.model_id == 0)[:, None, None], poses.T_world_cam, np.nan)
    errors, sim3 = centre_errors(main_model, truth.T_world_cam, truth.room_size)
    assert np.mean(errors < 0.02) >= 0.9, np.round(errors, 4)
    # and the fit is a similarity of the whole path, not of a few frames
    assert np.nanmedian(errors) < 0.01
