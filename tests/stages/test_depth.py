"""make_depth_source: every source by name, from one context of settings."""

from __future__ import annotations

import numpy as np
import pytest

from egoloc.errors import InputError
from egoloc.geometry.depth import NoisyDepth, SfMPointsDepth, TrueDepth
from egoloc.models.depth_net import NetworkDepth
from egoloc.stages.depth import make_depth_source


class MapModel:
    """A stand-in network whose prediction is a fixed map."""

    def __init__(self, depth: np.ndarray):
        self.depth = depth

    def predict(self, image, input_size=None):
        return self.depth


def test_make_depth_source_names():
    depth = np.full((40, 60), 5.0, np.float32)
    depth[10:20, 20:40] = 2.0
    ids = np.where(depth == 2.0, 7, 0)
    sfm = make_depth_source("sfm", clip_poses=object(), depth_fn=None, min_points=5)
    assert isinstance(sfm, SfMPointsDepth) and sfm.min_points == 5
    oracle = make_depth_source("true", depth_fn=lambda f: depth, ids_fn=lambda f: ids, object_id=7)
    assert oracle.object_depth(0, [10, 5, 50, 25]).depth == 2.0
    noisy = make_depth_source("noisy:true", depth_fn=lambda f: depth, scale_sigma=0.2, seed=5)
    assert isinstance(noisy, NoisyDepth) and noisy.name == "noisy:true"
    assert isinstance(noisy.source, TrueDepth) and noisy.seed == 5
    rnd = make_depth_source("random", low=1.0, high=2.0)
    assert 1.0 <= rnd.object_depth(0, [0, 0, 1, 1]).depth < 2.0
    net = make_depth_source("network", model=MapModel(depth), shrink=0.25)
    assert isinstance(net, NetworkDepth) and net.shrink == 0.25
    with pytest.raises(InputError, match="one of network, sfm"):
        make_depth_source("lidar")
    with pytest.raises(InputError, match="clip_poses"):
        make_depth_source("sfm")
    with pytest.raises(InputError, match="scale_sigma > 0"):
        make_depth_source("noisy:true", depth_fn=lambda f: depth)


def test_the_network_source_is_given_its_network_and_never_loads_one():
    with pytest.raises(InputError, match="'model'"):
        make_depth_source("network", weights="any.pth", arch="dpt_small")
