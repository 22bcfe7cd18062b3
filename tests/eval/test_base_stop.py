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


@pytest.mark.sim
def test_the_closed_loop_keypoint_error_is_against_the_object_at_each_replan(env):
    actions = expert_actions(env, 3)
    steps = list(range(0, len(actions), 4))
    read = lambda obs: np.asarray(obs["extra"][base_stop.KEY]).reshape(-1)[:3]
    true = [read(env.reset(seed=3)[0])] + [read(env.step(np.asarray(a, np.float32))[0]) for a in actions]
    kps = [true[0]] + [true[t] + [0.0, 0.05, 0.0] for t in steps[1:]]  # right at the reset, then 5 cm off
    trace = base_stop.keypoint_trace(env, {"env_seed": 3, "actions": actions, "replan_steps": steps,
                                           "keypoints": [k.tolist() for k in kps]})
    np.testing.assert_allclose(trace[1:, 0], 0.05, atol=1e-5)
    assert trace[0, 0] < 1e-5 and trace[0, 1] > 0.8 and trace[0, 2] == 0 and trace[-1, 2] == 1
    assert trace.shape == (len(steps), 5) and (trace[:, 3] > 0.2).all()  # the distractor: 25+ cm aside
    assert trace[-1, 4] < 0.08 < trace[0, 4]  # the gripper: at the cube once it holds it
    with pytest.raises(ValueError, match="2 keypoints for"):
        base_stop.keypoint_trace(env, {"env_seed": 3, "actions": actions, "replan_steps": steps,
                                       "keypoints": [k.tolist() for k in kps[:2]]})


def test_the_keypoint_table_splits_by_distance_before_the_grasp_and_while_held(capsys):
    near_held = np.array([[0.02, 0.7, 0, 0.5, 0.5], [0.04, 0.7, 0, 0.5, 0.5], [0.10, 0.6, 1, 0.5, 0.0]])
    far = np.array([[0.08, 1.2, 0, 0.5, 0.5], [0.20, 2.0, 0, 0.5, 0.5]])
    base_stop.print_keypoint_table([(None, near_held), ("never_near", far)])
    out = capsys.readouterr().out
    assert "| successes (1) | 3.0 (2) | – | – | 10.0 (1) | 0.0% |" in out
    assert "| failures (1) | – | 8.0 (1) | 20.0 (1) | – | 0.0% |" in out
    off = np.array([[0.3, 1.2, 0, 0.05, 0.5], [0.1, 1.2, 0, 0.5, 0.5], [0.4, 0.8, 0, 0.5, 0.02],
                    [0.5, 0.8, 0, 0.5, 0.5]])
    base_stop.print_keypoint_table([("never_near", off)])
    out = capsys.readouterr().out
    assert "| failures (1) | 45.0 (2) | 20.0 (2) | – | – | 75.0% |" in out
    assert "of the 3 far-off re-plans, 33% lie within 10 cm of the distractor, 33% of the gripper" in out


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


def test_several_evaluations_are_summarised_together_and_must_be_of_one_task(tmp_path, monkeypatch, capsys):
    import incom.envs
    ep = {"env_seed": 1, "actions": [[0.0]], "failure": None, "outcome": {"closest_tcp_obj_dist": 0.01}}
    paths = [tmp_path / "a.json", tmp_path / "b.json"]
    for path in paths:
        path.write_text(json.dumps({"task": "pick", "episodes": [ep]}))

    class Closed:
        def close(self):
            pass
    monkeypatch.setattr(incom.envs, "make_raw", lambda task, render: Closed())
    monkeypatch.setattr(base_stop, "replay", lambda env, e: (0.01, np.array([0.62, 0.0, 0.65])))
    assert base_stop.main(["--eval", *map(str, paths)]) == 0
    assert capsys.readouterr().out.count("| 1 | success |") == 2
    paths[1].write_text(json.dumps({"task": "close", "episodes": [ep]}))
    with pytest.raises(SystemExit, match="different tasks"):
        base_stop.main(["--eval", *map(str, paths)])
