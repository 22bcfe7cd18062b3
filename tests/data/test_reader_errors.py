"""Broken demo folders fail at once with a ValueError naming the file (and episode) at fault."""

import json
import re

import h5py
import numpy as np
import pytest

from incom.config import PolicyConfig
from incom.data import ManiSkillH5Dataset, make_dataset
from incom.data.lerobot_v3 import LeRobotDataset
from incom.testing.lerobot import write_synthetic_dataset


def _poison(path, dataset: str, row: int) -> None:
    with h5py.File(path, "r+") as f:
        values = f[dataset][...]
        values[row, 0] = np.nan
        f[dataset][...] = values


@pytest.mark.parametrize("dataset, row, field", [
    ("traj_1/actions", 4, "actions"), ("traj_1/obs/agent/qpos", 2, "obs/agent/qpos"),
    ("traj_0/obs/extra/tcp_pose_wrt_base", 0, "obs/extra/tcp_pose")])
def test_h5_nan_names_file_trajectory_field_and_step(make_h5, dataset, row, field):
    path = make_h5()
    _poison(path, dataset, row)
    episode = dataset.split("/")[0]
    with pytest.raises(ValueError, match=re.escape(f"{path} {episode}: {field}") + f".*NaN.*step {row}"):
        ManiSkillH5Dataset([path]).stats(progress=False)


def test_h5_nan_in_a_sample_is_named_without_stats(make_h5):
    """Training on saved stats never runs ``stats()``: the sample itself names the bad step."""
    path = make_h5(lengths=(5, 12))
    _poison(path, "traj_1/actions", 7)
    ds = ManiSkillH5Dataset([path], history=2, horizon=3, n_points=16)
    ds[5 + 3]  # episode 1's window 1..5 stops short of the NaN
    with pytest.raises(ValueError, match=re.escape(f"{path} traj_1: actions") + ".*step 7"):
        ds[5 + 6]  # window 4..8


def _lerobot(tmp_path):
    root = tmp_path / "lr"
    write_synthetic_dataset(root, lengths=[4, 4], depth=None, cameras=("cam_high",), image_size=16)
    return root


def _edit_info(root, **changes) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    info.update(changes)
    for key in [k for k, v in changes.items() if v is None]:
        del info[key]
    (root / "meta/info.json").write_text(json.dumps(info))


@pytest.mark.parametrize("changes, needle", [
    ({"video_path": None}, "no 'video_path' template"), ({"data_path": None}, "no 'data_path' template"),
    ({"video_path": "videos/{camera}.mp4"}, "unknown field 'camera'")])
def test_lerobot_info_templates_fail_at_construction_naming_info_json(tmp_path, changes, needle):
    root = _lerobot(tmp_path)
    _edit_info(root, **changes)
    with pytest.raises(ValueError, match=re.escape(f"{root}/meta/info.json: ") + ".*" + re.escape(needle)):
        LeRobotDataset(root)


def test_lerobot_corrupt_episodes_parquet_is_named(tmp_path):
    root = _lerobot(tmp_path)
    episodes = root / "meta/episodes/chunk-000/file-000.parquet"
    episodes.write_bytes(b"not parquet at all")
    with pytest.raises(ValueError, match=re.escape(f"{episodes}: cannot read parquet")):
        LeRobotDataset(root)


def test_lerobot_folder_without_meta_says_so(tmp_path):
    root = _lerobot(tmp_path)
    for f in sorted((root / "meta").rglob("*"), reverse=True):
        f.rmdir() if f.is_dir() else f.unlink()
    (root / "meta").rmdir()
    with pytest.raises(ValueError, match=re.escape(f"{root}: no meta/info.json") + ".*LeRobot v3"):
        make_dataset(root, PolicyConfig())


def test_empty_folder_mentions_both_formats(tmp_path):
    with pytest.raises(ValueError, match="no .h5 files .*meta/info.json"):
        make_dataset(tmp_path, PolicyConfig())
