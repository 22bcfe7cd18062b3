"""A policy reading no camera field (the `mlp` floor) gets its samples without them; nothing else changes."""

import pytest
import torch

from incom.config import PolicyConfig
from incom.data import make_dataset
from incom.policies.mlp import MLPConfig
from incom.testing.lerobot import write_synthetic_dataset

CAMERA_FIELDS = {"images", "depth", "intrinsics", "cam_to_base", "point_cloud", "point_rgb", "point_mask"}


@pytest.fixture(params=["h5", "lerobot"])
def demos(request, make_h5, tmp_path):
    if request.param == "h5":
        return make_h5(lengths=(5, 9))
    write_synthetic_dataset(tmp_path / "lr", lengths=[5, 7], depth="array")
    return tmp_path / "lr"


def test_a_proprio_only_policy_gets_the_same_samples_without_the_camera_fields(demos):
    cams = {} if str(demos).endswith(".h5") else {"cameras": ("cam_high", "cam_left_wrist")}
    full = make_dataset(demos, PolicyConfig(history=2, horizon=3, **cams))
    blind = make_dataset(demos, MLPConfig(history=2, horizon=3, **cams))
    assert not MLPConfig().batch_spec().needs_cameras and PolicyConfig().batch_spec().needs_cameras
    assert len(blind) == len(full)
    for i in (0, len(full) - 1):
        a, b = full[i], blind[i]
        assert CAMERA_FIELDS & set(a) and not CAMERA_FIELDS & set(b)
        assert set(b) == set(a) - CAMERA_FIELDS
        for key in b:
            assert torch.equal(a[key], b[key]), key
