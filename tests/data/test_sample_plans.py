"""Datasets asked for plans (``make_dataset(plans=True)``, as incom train asks) make each sample's point plan
once, keep it in the sample cache, and incom train's collate merges them into the batch's own plan."""

import pytest
import torch
from torch.utils.data import DataLoader

from incom.batch import validate_batch
from incom.data import make_dataset
from incom.model.point_plan import PLAN_KEYS, batch_plan
from incom.policies import policy_class
from incom.train import ResumableBatchSampler, collate_fn


def config(**kw):
    from incom.config import replace
    return replace(policy_class("incom").preset_config("tiny"), **{"points.n_points": 128, **kw})


def test_samples_carry_a_cached_plan_and_batches_merge_them(demo_h5):
    cfg = config()
    planner = cfg.batch_spec().sample_plan
    ds = make_dataset([demo_h5], cfg, plans=True)
    first, again = ds[3], ds[3]
    assert set(batch_plan(first)) == set(PLAN_KEYS)
    assert all(first[k] is again[k] for k in PLAN_KEYS)  # from the sample cache, not made again
    assert first[PLAN_KEYS[0]].dtype == torch.int16  # a quarter of the cache int64 indices would take
    assert batch_plan(make_dataset([demo_h5], cfg)[3]) is None  # off unless asked: default_collate'able
    sampler = ResumableBatchSampler(len(ds), 4, seed=0)
    batch = next(iter(DataLoader(ds, batch_sampler=sampler, collate_fn=collate_fn(cfg))))
    direct = planner.plan(batch["point_cloud"].float(), batch["point_mask"])
    for key in PLAN_KEYS:
        assert batch[key].dtype == direct[key].dtype and torch.equal(batch[key], direct[key]), key
    assert validate_batch(batch, cfg.batch_spec(), train=True) == 4


def test_an_epoch_item_is_planned_for_its_redrawn_points(demo_h5):
    cfg = config(**{"points.resample": True})
    ds = make_dataset([demo_h5], cfg, plans=True)
    base, redrawn = ds[2], ds[(2, 1)]
    assert not torch.equal(base["point_cloud"], redrawn["point_cloud"])
    direct = cfg.batch_spec().sample_plan.plan(redrawn["point_cloud"][None], redrawn["point_mask"][None])
    for key in PLAN_KEYS:
        assert torch.equal(redrawn[key], direct[key]), key


def test_an_empty_cloud_names_its_sample(demo_h5):
    ds = make_dataset([demo_h5], config(**{"points.max_depth": 0.1}), plans=True)  # every pixel is farther
    with pytest.raises(ValueError, match=r"traj_0 step 1: point_cloud is empty"):
        ds[1]
