"""Datasets carry a policy's privileged training targets (``BatchSpec.targets``) as ``target/<key>``."""

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from incom.config import replace
from incom.data import make_dataset
from incom.policies import make_policy, policy_class
from incom.testing.lerobot import write_synthetic_dataset
from incom.train import ResumableBatchSampler, collate_fn


def config(key="goal_pos_wrt_base", **kw):
    tiny = policy_class("incom").preset_config("tiny")
    return replace(tiny, **{"points.n_points": 128, "keypoint_target": key, **kw})


def test_samples_carry_the_target_of_their_step_and_the_proprio_stays_blind(demo_h5):
    ds = make_dataset([demo_h5], config(), plans=True)
    plain = make_dataset([demo_h5], replace(config(), keypoint_target=None))
    i = len(ds) - 2
    e, t = ds.index.locate(i)
    with h5py.File(demo_h5) as f:
        want = f[ds.episodes[e].key]["obs/extra/goal_pos_wrt_base"][t]
    np.testing.assert_array_equal(ds[i]["target/goal_pos_wrt_base"].numpy(), want)
    assert torch.equal(ds[i]["proprio"], plain[i]["proprio"]) and "target/goal_pos_wrt_base" not in plain[i]


def test_a_planned_batch_trains_an_incom_with_the_target(demo_h5):
    cfg = config(**{"vision.image_size": 28})
    ds = make_dataset([demo_h5], cfg, plans=True)
    sampler = ResumableBatchSampler(len(ds), 4, seed=0)
    b = next(iter(DataLoader(ds, batch_sampler=sampler, collate_fn=collate_fn(cfg))))
    assert b["target/goal_pos_wrt_base"].shape == (4, 3)
    policy = make_policy("incom", "tiny", **{"points.n_points": 128, "vision.image_size": 28,
                                             "keypoint_target": "goal_pos_wrt_base",
                                             "proprio_dim": ds.proprio_dim})
    policy.set_normalization(ds.stats(progress=False))
    loss, logs = policy(b)
    assert torch.isfinite(loss) and "loss/keypoint" in logs


def test_a_missing_target_names_the_key_and_what_the_demos_hold(demo_h5):
    with pytest.raises(ValueError, match=r"no obs/extra/door_pos for the training target 'door_pos' "
                                         r"\(obs/extra holds \['goal_pos_wrt_base'"):
        make_dataset([demo_h5], config("door_pos"))


def test_lerobot_folders_refuse_a_privileged_target(tmp_path):
    root = tmp_path / "lerobot"
    write_synthetic_dataset(root, lengths=[5], depth="array")
    with pytest.raises(ValueError, match="LeRobot folders do not record"):
        make_dataset([root], config())
