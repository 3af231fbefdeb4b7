"""The networks of a run: when the depth network is needed, and where its weights come from."""

from __future__ import annotations

import pytest
import torch

from egoloc.errors import InputError
from egoloc.models.depth_net import ARCHS, load_depth_model
from egoloc.stages.models import load_depth_network, needs_depth_network
from egoloc.vq3d import LocalizationConfig


def test_only_back_projection_with_the_network_needs_it():
    assert needs_depth_network(LocalizationConfig(depth="network"))
    assert needs_depth_network(LocalizationConfig(depth="noisy:network"))
    assert not needs_depth_network(LocalizationConfig(depth="sfm"))
    assert not needs_depth_network(LocalizationConfig(method="triangulate", depth="network"))


def test_without_weights_the_usual_cache_is_named(tmp_path, monkeypatch):
    monkeypatch.setenv("EGOLOC_CACHE", str(tmp_path))
    with pytest.raises(InputError) as err:
        load_depth_network()
    assert "depth_anything_v2_metric_hypersim_vits.pth" in str(err.value)
    assert str(tmp_path / "depth") in str(err.value)
    with pytest.raises(InputError) as err:
        load_depth_network(settings={"arch": "dpt_base"})
    assert ARCHS["dpt_base"].checkpoint in str(err.value)


def test_explicit_weights_before_the_settings_weights(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "depth.pth"
    torch.save(load_depth_model(None).state_dict(), path)
    missing = str(tmp_path / "none.pth")
    assert load_depth_network(path, {"weights": missing}).max_depth == 20.0
    assert load_depth_network(settings={"weights": path, "max_depth": 80}).max_depth == 80.0
    with pytest.raises(InputError, match="none.pth"):
        load_depth_network(settings={"weights": missing})
