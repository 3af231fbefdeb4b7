"""Shared test fixtures.

The real Ego4D annotation files live in ``../shared/fixtures/ego4d`` beside the checkout
(override with ``EGOLOC_FIXTURES``); tests that need them are skipped with a reason when the
folder is absent.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = Path(os.environ.get("EGOLOC_FIXTURES", REPO.parent / "shared" / "fixtures" / "ego4d"))


@pytest.fixture(scope="session")
def ego4d_dir() -> Path:
    """The folder of real Ego4D validation annotation files (read-only)."""
    if not (FIXTURES / "vq3d_val.json").is_file():
        pytest.skip(f"Ego4D fixtures not found at {FIXTURES}")
    return FIXTURES


@pytest.fixture(scope="session")
def write_random_model() -> Callable[..., Path]:
    """``(path, detector, head, crop, seed=0) -> path``: writes a retrieval checkpoint (the
    exported form ``load_retrieval_model`` reads) of a Siamese head with the ``head`` settings,
    initialised at random after ``torch.manual_seed(seed)``; ``detector`` and ``crop`` are
    stored as settings (the detector is built from them when the model is loaded)."""

    def write(
        path: Path,
        detector: dict[str, Any],
        head: dict[str, Any],
        crop: dict[str, Any],
        seed: int = 0,
    ) -> Path:
        import torch

        from egoloc.models.siamese import HeadConfig, SiameseHead

        torch.manual_seed(seed)
        model = SiameseHead(HeadConfig(**head))
        hyper_parameters = {"detector": detector, "head": head, "crop": crop}
        state_dict = {f"head.{k}": v for k, v in model.state_dict().items()}
        torch.save({"hyper_parameters": hyper_parameters, "state_dict": state_dict}, path)
        return path

    return write


@pytest.fixture(scope="session")
def exact_poses() -> Callable[..., Any]:
    """``(T_world_cam, points, camera, observe=True, inliers=150) -> ClipPoses``: frames
    ``0..N-1`` posed exactly (``T_world_cam`` ``(N, 4, 4)``, all by the mapper in model 0), the
    sparse ``points`` ``(P, 3)`` and, when ``observe``, each point observed where it projects
    into the image of every frame that sees it."""
    import numpy as np

    from egoloc.geometry.localize import to_camera_frame
    from egoloc.geometry.sfm.record import ClipPoses

    def make(
        T_world_cam: Any, points: Any, camera: Any, observe: bool = True, inliers: int = 150
    ) -> ClipPoses:
        n = len(T_world_cam)
        poses = ClipPoses.unposed(range(n), camera)
        poses.T_world_cam[:] = T_world_cam
        poses.source[:] = "mapper"
        poses.num_inliers[:] = inliers
        poses.model_id[:] = 0
        poses.points3d, poses.point_model_id = points, np.zeros(len(points), np.int64)
        if observe:
            pixels, ids, offsets = [], [], [0]
            for T in T_world_cam:
                px = camera.project(to_camera_frame(points, T))
                seen = np.flatnonzero(camera.in_image(px))
                pixels.append(px[seen])
                ids.append(seen)
                offsets.append(offsets[-1] + seen.size)
            poses.obs_offsets = np.array(offsets)
            poses.obs_pixels = np.concatenate(pixels)
            poses.obs_point_ids = np.concatenate(ids)
        return poses

    return make
