"""Data sources that yield batches in the shared schema (see ``incom.batch``)."""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from pathlib import Path

from torch.utils.data import ConcatDataset, Dataset

from incom.data.maniskill_h5 import ManiSkillH5Dataset, find_h5_files
from incom.data.obs import PRIVILEGED_EXTRA_KEYS, convert_obs
from incom.data.stats import load_stats, save_stats
from incom.data.windows import split_item


class EpochConcatDataset(ConcatDataset):
    """``ConcatDataset`` that also takes ``(index, epoch)`` items and hands the epoch to the part."""

    def __getitem__(self, item):
        index, epoch = split_item(item)
        if epoch is None:
            return super().__getitem__(index)
        if not 0 <= index < len(self):
            raise IndexError(f"sample index {index} out of range for {len(self)} samples")
        part = bisect.bisect_right(self.cumulative_sizes, index)
        return self.datasets[part][(index - (self.cumulative_sizes[part - 1] if part else 0), epoch)]


def _is_lerobot(path: Path) -> bool:
    return path.is_dir() and (path / "meta" / "info.json").is_file()


def dataset_kwargs(config, *, plans: bool = False, **kwargs) -> dict:
    """The reader arguments ``make_dataset`` derives from ``config`` (``kwargs`` on top), for readers of
    other layouts built the same way."""
    spec = config.batch_spec()
    # A policy that reads no camera field gets none: decoding and fusing them is most of a sample's cost.
    cameras = spec.cameras if spec.needs_cameras else ()
    return {"history": spec.history, "horizon": spec.horizon, "cameras": cameras,
            "n_points": spec.cloud_points, "sampling": spec.sampling, "seed": getattr(config, "seed", 0),
            **({"sample_plan": spec.sample_plan} if plans else {}),
            **({"targets": spec.targets} if spec.targets else {}), **kwargs}


def make_dataset(paths: Sequence[str | Path] | str | Path, config, *, plans: bool = False,
                 **kwargs) -> Dataset:
    """A dataset for ``config`` (a PolicyConfig): LeRobot v3 folders (``meta/info.json``) or ManiSkill .h5s.

    Several LeRobot folders become a ``ConcatDataset`` of one reader each (the reader takes one root).
    History, horizon, cameras (none when the spec requires no camera field), the point count and point
    sampling come from ``config.batch_spec()``
    (``cloud_points``: the policy's ``n_points``, else 1024), the seed from ``config.seed``; extra keyword
    arguments go to the dataset constructor; a spec's privileged ``targets`` come as ``targets`` (h5 demos
    only: LeRobot folders record none, a ValueError). ``plans``: each sample also carries the index plan the
    policy asks for (``spec.sample_plan``; made once per sample, kept in the sample cache), so a DataLoader
    must batch them with ``spec.sample_plan.collate``; off by default, since ``default_collate`` cannot.
    """
    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    if not paths:
        raise ValueError("make_dataset needs at least one path")
    kwargs = dataset_kwargs(config, plans=plans, **kwargs)
    lerobot = [p for p in paths if _is_lerobot(p)]
    if lerobot and len(lerobot) != len(paths):
        raise ValueError(f"cannot mix LeRobot folders {[str(p) for p in lerobot]} with h5 demos "
                         "in one dataset")
    if lerobot and kwargs.get("targets"):
        raise ValueError(f"the policy trains on the privileged {list(kwargs['targets'])}, which LeRobot "
                         f"folders do not record ({[str(p) for p in lerobot]}); train it on simulated "
                         ".h5 demos, or without the target")
    if lerobot:
        from incom.data.lerobot_v3 import LeRobotDataset  # another format's reader: import only when used
        parts = [LeRobotDataset(p, **kwargs) for p in paths]
        return parts[0] if len(parts) == 1 else EpochConcatDataset(parts)
    return ManiSkillH5Dataset(find_h5_files(paths), **kwargs)


__all__ = [
    "PRIVILEGED_EXTRA_KEYS",
    "ManiSkillH5Dataset",
    "convert_obs",
    "dataset_kwargs",
    "find_h5_files",
    "load_stats",
    "make_dataset",
    "save_stats",
]
