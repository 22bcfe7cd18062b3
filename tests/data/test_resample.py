"""Point subsets redrawn per epoch: seeded by (index, epoch), so a resumed run draws the same ones."""

import torch
from torch.utils.data import DataLoader

from incom.data import EpochConcatDataset, ManiSkillH5Dataset
from incom.data.lerobot_v3 import LeRobotDataset
from incom.testing.lerobot import write_synthetic_dataset
from incom.train import ResumableBatchSampler

POINTS = ("point_cloud", "point_rgb", "point_mask")


def test_subset_differs_between_epochs_and_repeats_for_the_same_index_and_epoch(demo_h5):
    ds = ManiSkillH5Dataset([demo_h5], n_points=64, seed=1)
    fresh = ManiSkillH5Dataset([demo_h5], n_points=64, seed=1, sample_cache_mb=0)
    plain, e0, e1 = ds[7], ds[(7, 0)], ds[(7, 1)]
    assert not torch.equal(e0["point_cloud"], e1["point_cloud"])
    for key in POINTS:  # the same (index, epoch) from a cached sample and from a fresh read
        assert torch.equal(e1[key], fresh[(7, 1)][key]) and torch.equal(e1[key], ds[(7, 1)][key])
    for key in plain.keys() - set(POINTS):  # only the points change
        assert torch.equal(plain[key], e1[key]), key
    assert torch.equal(plain["point_cloud"], ds[7]["point_cloud"])  # a plain index: as before, one subset


def _point_batches(ds, start: int, steps: int) -> list[torch.Tensor]:
    sampler = ResumableBatchSampler(len(ds), 4, seed=3, start_step=start, epochs=True)
    it = iter(DataLoader(ds, batch_sampler=sampler, num_workers=0))
    return [next(it)["point_cloud"] for _ in range(steps)]


def test_resume_redraws_the_same_subsets(demo_h5):
    ds = ManiSkillH5Dataset([demo_h5], n_points=64, seed=1)
    per_epoch = len(ds) // 4
    straight = _point_batches(ds, 0, 2 * per_epoch + 2)
    resumed = _point_batches(ManiSkillH5Dataset([demo_h5], n_points=64, seed=1), per_epoch + 1, per_epoch + 1)
    for a, b in zip(straight[per_epoch + 1:], resumed):
        assert torch.equal(a, b)
    sampler = ResumableBatchSampler(len(ds), 4, seed=3, epochs=True)
    assert {e for k in range(2 * per_epoch) for _, e in sampler.batch_at(k)} == {0, 1}


def test_lerobot_folders_and_their_concatenation_redraw_per_epoch_too(tmp_path):
    parts = []
    for k in range(2):
        write_synthetic_dataset(tmp_path / f"d{k}", lengths=[4, 5], depth="array", seed=k)
        parts.append(LeRobotDataset(tmp_path / f"d{k}", n_points=32, seed=1))
    both = EpochConcatDataset(parts)
    a, b = parts[1][(2, 0)]["point_cloud"], parts[1][(2, 1)]["point_cloud"]
    assert not torch.equal(a, b)
    assert torch.equal(both[(len(parts[0]) + 2, 1)]["point_cloud"], b)
    assert torch.equal(both[len(parts[0]) + 2]["point_cloud"], parts[1][2]["point_cloud"])
