"""One point path: datasets and the server fuse by the policy's PointSampling (evaluation: tests/eval)."""

import numpy as np
import torch

from incom.data import make_dataset
from incom.geometry import PointSampling, camera_rig, fuse_views
from incom.history import ActionHistory
from incom.observation import FUSE_SEED, observation_to_batch
from incom.policies import make_policy

SETTINGS = {"points.min_z": 0.05, "points.sampler": "voxel", "points.grid": 0.03,
            "points.crop": [0.0, 2.5, -1.5, 1.5, 0.05, 1.5]}


def test_the_points_config_reaches_the_batch_spec_and_the_datasets(tmp_path, monkeypatch):
    policy = make_policy("incom", "tiny", **SETTINGS)
    want = PointSampling(4.0, 0.05, (0.0, 2.5, -1.5, 1.5, 0.05, 1.5), "voxel", 0.03)
    assert policy.config.batch_spec().sampling == want
    seen = {}
    monkeypatch.setattr("incom.data.ManiSkillH5Dataset", lambda files, **kw: seen.update(kw))
    monkeypatch.setattr("incom.data.find_h5_files", lambda paths: paths)
    make_dataset(tmp_path, policy.config)
    assert seen["sampling"] == want


def test_the_server_path_fuses_by_the_spec(monkeypatch):
    spec = make_policy("incom", "tiny", **SETTINGS).config.batch_spec()
    K, T = camera_rig(1, 2, 32, 32)
    depth = 0.5 + torch.rand(2, 32, 32, generator=torch.Generator().manual_seed(0))
    obs = {"depth": depth.numpy(), "intrinsics": K[0].numpy(), "cam_to_base": T[0].numpy(),
           "images": np.zeros((2, 3, 32, 32), np.uint8), "proprio": np.zeros(37, np.float32)}
    batch = observation_to_batch(obs, ActionHistory(spec.history, spec.action_dim), spec)
    ref = fuse_views(depth, K[0], T[0], spec.cloud_points, rgb=torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
                     sampling=spec.sampling, generator=torch.Generator().manual_seed(FUSE_SEED))
    assert torch.equal(batch["point_cloud"][0], ref["point_cloud"])
    kept = batch["point_cloud"][0][batch["point_mask"][0]]
    assert kept.shape[0] > 0 and (kept[:, 2] > 0.05).all() and (kept[:, 0] >= 0).all()  # the crop took effect
    assert torch.unique(torch.floor(kept / 0.03).long(), dim=0).shape[0] == kept.shape[0]  # one per voxel
