"""benchmarks/rollout_demos.py: an evaluated episode's actions replayed into a demo file of the same scene."""

import json

import h5py
import numpy as np
import pytest
from benchmark_script import expert_actions, load

rollout_demos = load("rollout_demos")

TASK = "pick"  # the conftest's env


@pytest.mark.sim
def test_a_replayed_episode_is_written_as_a_demo_of_the_same_states(env, tmp_path):
    from incom.envs import make_raw
    actions = expert_actions(env, 3)[:10]
    render = make_raw(TASK, render=True)
    try:
        record = {"env_seed": 3, "actions": actions}
        path = rollout_demos.write_episode(render, tmp_path, "HabLitePick-v0", record, "test")
    finally:
        render.close()
    assert path.name == "HabLitePick-v0_seed000003.h5" and path.with_suffix(".json").exists()
    assert not list(tmp_path.glob(".tmp_*"))
    env.reset(seed=3)
    for a in actions:
        obs = env.step(np.asarray(a, np.float32))[0]
    with h5py.File(path) as f:
        np.testing.assert_allclose(f["traj_0/actions"][:], actions, atol=1e-6)
        assert f["traj_0/obs/sensor_data/fetch_head/depth"].shape[0] == len(actions) + 1
        np.testing.assert_allclose(f["traj_0/obs/extra/obj_pose_wrt_base"][-1],
                                   np.asarray(obs["extra"]["obj_pose_wrt_base"]).reshape(-1), atol=1e-5)


def test_episodes_are_chosen_by_outcome_and_none_chosen_is_an_error(tmp_path):
    path = tmp_path / "e.json"
    eps = [{"env_seed": 1, "actions": [[0.0]], "failure": None}, {"env_seed": 2, "actions": [[0.0]],
                                                                   "failure": "never_near"}]
    path.write_text(json.dumps({"task": "pick", "episodes": eps}))
    assert [e["env_seed"] for e in rollout_demos.chosen(path, "failures")[1]] == [2]
    assert [e["env_seed"] for e in rollout_demos.chosen(path, "all")[1]] == [1, 2]
    path.write_text(json.dumps({"task": "pick", "episodes": eps[1:]}))
    with pytest.raises(ValueError, match="no episode with recorded actions among the successes"):
        rollout_demos.chosen(path, "successes")
