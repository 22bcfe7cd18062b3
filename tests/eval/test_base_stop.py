"""benchmarks/base_stop.py: replaying a pick episode's actions finds where its base stopped by the cube."""

import json

import h5py
import numpy as np
import pytest
from benchmark_script import expert_actions, load

base_stop = load("base_stop")

TASK = "pick"  # the conftest's env


@pytest.mark.sim
def test_the_expert_grasps_where_it_plans_to_stop_and_a_prefix_that_still_drives_is_far(env):
    actions = expert_actions(env, 3)
    best, xyz = base_stop.replay(env, {"env_seed": 3, "actions": actions})
    assert best < 0.03
    np.testing.assert_allclose(xyz[:2], [0.62, 0.0], atol=0.05)  # its standoff, to the arrival tolerance
    early, far = base_stop.replay(env, {"env_seed": 3, "actions": actions[:10]})
    assert early > 0.3 and np.hypot(*far[:2]) > 0.8  # ten steps in, the base has not reached the table
    with pytest.raises(ValueError, match="no actions"):
        base_stop.replay(env, {"env_seed": 3, "actions": []})


def _demo(path, grasped_from: int | None):
    n = 6
    obj = np.zeros((n, 7), np.float32)
    obj[:, 0] = np.linspace(1.0, 0.5, n)
    grasped = np.zeros((n, 1), bool)
    if grasped_from is not None:
        grasped[grasped_from:] = True
    with h5py.File(path, "w") as f:
        f["traj_0/obs/extra/obj_pose_wrt_base"], f["traj_0/obs/extra/is_grasped"] = obj, grasped
    return obj


def test_a_demos_place_is_the_object_at_its_first_grasp_and_a_demo_that_never_grasps_is_named(tmp_path):
    obj = _demo(tmp_path / "a.h5", 4)
    np.testing.assert_allclose(base_stop.grasp_place(tmp_path / "a.h5"), obj[4, :3])
    _demo(tmp_path / "b.h5", None)
    with pytest.raises(ValueError, match="never grasps"):
        base_stop.grasp_place(tmp_path / "b.h5")


def test_the_summary_measures_successes_and_failures_from_the_demos_mean_place(capsys, tmp_path):
    demo = np.array([[0.62, 0.0, 0.65], [0.62, 0.02, 0.65]])
    rows = [(1, None, 0.01, 0.01, np.array([0.63, 0.01, 0.65])),
            (2, "never_near", 0.12, 0.12, np.array([0.62, -0.19, 0.65]))]
    base_stop.print_table(rows, demo)
    out = capsys.readouterr().out
    assert "| 2 | never_near | 12.0 / 12.0 | 62.0, -19.0 |" in out
    assert "successes (1): the object 1.0 cm" in out and "failures (1): the object 20.0 cm" in out
    path = tmp_path / "e.json"
    path.write_text(json.dumps({"task": "pick", "episodes": [{"env_seed": 1, "actions": []}]}))
    with pytest.raises(ValueError, match="no episode with recorded actions"):
        base_stop.episodes(path)
