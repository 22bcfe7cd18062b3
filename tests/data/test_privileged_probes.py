"""benchmarks' privileged diagnostics on demo files: the oracle's proprio, coverage's frames, per target."""

import importlib.util
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from incom.data.maniskill_h5 import ManiSkillH5Dataset

BENCH = Path(__file__).parents[2] / "benchmarks"


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("key", ["obj_pose_wrt_base", "goal_pos_wrt_base"])
def test_oracle_proprio_ends_with_the_privileged_key_of_the_same_step(demo_h5, monkeypatch, key):
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "KEY", key)
    plain = ManiSkillH5Dataset([demo_h5], n_points=16)
    ds = oracle.OracleDataset([demo_h5], n_points=16)
    assert ds.proprio_dim == plain.proprio_dim + oracle.KEYS[key]
    i = len(ds) - 1
    e, t = ds.index.locate(i)
    with h5py.File(demo_h5) as f:
        want = f[ds.episodes[e].key][f"obs/extra/{key}"][t]
    out = ds[i]["proprio"]
    assert torch.equal(out[:plain.proprio_dim], plain[i]["proprio"])
    np.testing.assert_array_equal(out[plain.proprio_dim:].numpy(), want)


@pytest.mark.parametrize("argv, message", [(["--key", "obj_goal", "train"], "--key must be one of"),
                                           (["--key"], "--key needs a value")])
def test_oracle_rejects_an_unknown_or_missing_key(monkeypatch, argv, message):
    oracle = load("oracle")
    monkeypatch.setattr("sys.argv", ["oracle.py", *argv])
    with pytest.raises(SystemExit, match=message):
        oracle.main()


def grasp_file(make_h5, name: str, held_steps: slice) -> Path:
    path = make_h5(name, lengths=(12,))
    held = np.zeros(13, bool)
    held[held_steps] = True
    with h5py.File(path, "r+") as f:
        del f["traj_0/obs/extra/is_grasped"]
        f["traj_0/obs/extra/is_grasped"] = held[:, None]  # the env's (T + 1, 1)
    return path


@pytest.mark.parametrize("target, held, frames", [
    ("object", slice(4, None), [0, 1, 2, 3]),  # pick: the frames before the grasp
    ("goal", slice(0, 9), list(range(9))),  # place: held from the start, the frames before the release
    ("goal", slice(0, 0), []),  # never held: no frame before a release
])
def test_coverage_frames_stop_at_the_grasp_for_the_object_and_at_the_release_for_the_goal(
        make_h5, target, held, frames):
    coverage = load("coverage")
    ds = ManiSkillH5Dataset([grasp_file(make_h5, f"{target}{held.start}.h5", held)], n_points=16)
    index, centre = coverage.frames_before_grasp(ds, 1, target)
    assert [ds.index.locate(i)[1] for i in index] == frames
    with h5py.File(ds.files[0]) as f:
        np.testing.assert_array_equal(centre[0], f[f"traj_0/obs/extra/{coverage.KEYS[target]}"][:, :3])
