import json

import h5py
import numpy as np
import pytest
import torch

import incom.envs as E
from incom.data.obs import PRIVILEGED_EXTRA_KEYS, convert_obs
from incom.envs.collect import PROGRESS, collect_demos
from incom.envs.experts import rollout
from incom.envs.perturb import StopSpread
from incom.envs.wrapper import IncomEnv

TASKS = ["pick", "place", "open", "close"]
OBS_SHAPES = {"point_cloud": ((1024, 3), np.float32), "point_rgb": ((1024, 3), np.float32),
              "point_mask": ((1024,), np.bool_), "images": ((2, 3, 128, 128), np.uint8),
              "depth": ((2, 128, 128), np.float32), "intrinsics": ((2, 3, 3), np.float32),
              "cam_to_base": ((2, 4, 4), np.float32), "proprio": ((37,), np.float32)}


def test_unknown_task_lists_known():
    with pytest.raises(ValueError, match="pick"):
        E.make("stack")
    assert E.resolve_task("HabLiteOpen-v0") == "open"


def test_missing_vulkan_message(monkeypatch):
    import sapien.render

    from incom.envs.render import require_vulkan

    def no_device():
        raise RuntimeError("failed to find a rendering device")

    monkeypatch.setattr(sapien.render, "get_device_summary", no_device)
    with pytest.raises(RuntimeError, match="no Vulkan device: install Mesa >= 25 lavapipe.*scripts/setup.sh"):
        require_vulkan.__wrapped__()


def test_mshab_spec_errors():
    with pytest.raises(ValueError, match="unknown MS-HAB subtask 'fly'"):
        E.make("mshab:tidy_house/fly")
    with pytest.raises(ValueError, match="unknown MS-HAB task"):
        E.make("mshab:kitchen/pick")
    try:
        import mshab  # noqa: F401
    except ImportError:
        with pytest.raises(RuntimeError, match="pip install"):
            E.make("mshab:tidy_house/pick")


@pytest.mark.sim
def test_mshab_uses_the_same_wrapper(lite_env, monkeypatch):
    """The mshab: path goes through IncomEnv; an HAB-lite env stands in for MS-HAB's (same obs dict keys)."""
    import incom.envs.mshab as M

    raw = lite_env("pick", render=False).env
    monkeypatch.setattr(M, "make_mshab", lambda spec, render=True, **kw: (raw, 200))
    env = E.make("mshab:tidy_house/pick", render=False)
    assert isinstance(env, IncomEnv) and env.env is raw
    obs, _ = env.reset(seed=0)
    assert obs["proprio"].shape == (37,)


@pytest.mark.sim
@pytest.mark.parametrize("task", TASKS)
def test_create_and_step(lite_env, task):
    env = lite_env(task)
    assert env.cameras == ("fetch_head", "fetch_hand") and env.max_episode_steps == 200
    assert env.proprio_dim == 37
    obs, info = env.reset(seed=1)
    assert info["success"] is False
    rng = np.random.default_rng(0)
    for _ in range(2):
        obs, reward, term, _trunc, info = env.step(rng.uniform(-1, 1, 13))
    assert isinstance(info["success"], bool) and isinstance(term, bool) and isinstance(reward, float)
    assert set(obs) == set(OBS_SHAPES)
    for k, (shape, dtype) in OBS_SHAPES.items():
        assert obs[k].shape == shape and obs[k].dtype == dtype, k
    assert obs["point_mask"].sum() > 500
    assert obs["depth"][0].max() > 0.3  # the head camera sees the scene, not its own arm at 0 depth
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(12))


@pytest.mark.sim
def test_deterministic_per_seed(lite_env):
    env = lite_env("pick")
    actions = np.random.default_rng(3).uniform(-1, 1, (4, 13))

    def run():
        obs, _ = env.reset(seed=7)
        out = [obs]
        for a in actions:
            out.append(env.step(a)[0])
        return out

    first, second = run(), run()
    other, _ = env.reset(seed=8)
    for a, b in zip(first, second):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(first[0]["images"], other["images"])  # another seed, another scene


@pytest.mark.sim
def test_no_privileged_observations(lite_env):
    env = lite_env("place")
    obs, _ = env.reset(seed=2)
    raw = env.env.unwrapped.get_obs()
    q = raw["agent"]["qpos"][0].numpy()
    tcp = raw["extra"]["tcp_pose_wrt_base"][0].numpy()
    # proprio is exactly qpos, qvel and forward kinematics; object/goal pose and grasp flag are left out
    np.testing.assert_allclose(obs["proprio"][:15], q, atol=1e-6)
    np.testing.assert_allclose(obs["proprio"][30:], tcp, atol=1e-6)
    assert ({"obj_pose_wrt_base", "goal_pos_wrt_base", "is_grasped"}
            <= set(raw["extra"]) & PRIVILEGED_EXTRA_KEYS)
    # the goal is shown only as a visible marker: red pixels in the head view
    red = (obs["images"][0, 0] > 150) & (obs["images"][0, 1] < 60) & (obs["images"][0, 2] < 60)
    assert red.sum() > 3


@pytest.mark.sim
@pytest.mark.parametrize("task", [*TASKS, "place_wide"])
def test_expert_succeeds(lite_env, task):
    success, steps = rollout(lite_env(task, render=False).env, seed=0)
    assert success and steps < 200


@pytest.mark.sim
@pytest.mark.parametrize("task", ["open", "close"])
def test_drawer_expert_reaches_while_the_base_drives(lite_env, task):
    """The reach starts far from the base goal (version 1 waited until it was within 0.3 m)."""
    from incom.envs.experts import Expert
    env = lite_env(task, render=False).env
    env.reset(seed=0)
    expert = Expert(env.unwrapped)
    for _ in range(20):
        action = expert.act()
        if np.abs(action[:7]).mean() > 0.3:  # the reach has started
            break
        env.step(action)
    assert np.abs(action[:7]).mean() > 0.3
    assert np.linalg.norm(expert.base_goal[:2] - expert.qpos()[:2]) > 0.5


def test_a_folder_of_another_expert_version_is_not_resumed(tmp_path):
    from incom.envs.collect import _load_progress
    clean = {"perturbation": None, "hold": 0, "stop_spread": None}
    progress = {"env_id": "HabLiteClose-v0", "perturbation": None, "hold": 0, "attempted": {"0": True}}
    (tmp_path / PROGRESS).write_text(json.dumps(progress))  # written before the version was: version 1
    with pytest.raises(ValueError, match=f"expert version 1, this incom's is {E.EXPERT_VERSION}"):
        _load_progress(tmp_path, "HabLiteClose-v0", clean)
    (tmp_path / PROGRESS).write_text(json.dumps(progress | {"expert": E.EXPERT_VERSION}))
    assert _load_progress(tmp_path, "HabLiteClose-v0", clean) == {0: True}


@pytest.mark.sim
def test_collect_h5_roundtrip_and_resume(lite_env, tmp_path):
    env = lite_env("place")
    stats = collect_demos("place", 1, tmp_path, seed=0, env=env.env)
    assert stats["kept"] == 1
    h5_path = tmp_path / "HabLitePlace-v0_seed000000.h5"
    meta = json.loads(h5_path.with_suffix(".json").read_text())
    assert meta["env_info"]["env_id"] == "HabLitePlace-v0" and meta["episodes"][0]["success"] is True
    with h5py.File(h5_path) as f:
        g = f["traj_0"]
        T = g["actions"].shape[0]
        assert g["actions"].shape == (T, 13) and g["actions"].dtype == np.float32
        assert g["obs/agent/qpos"].shape == (T + 1, 15) and g["success"][-1] and g["success"].shape == (T,)
        for cam in ("fetch_head", "fetch_hand"):
            assert g[f"obs/sensor_data/{cam}/rgb"].shape == (T + 1, 128, 128, 3)
            assert g[f"obs/sensor_data/{cam}/depth"].dtype == np.int16
            assert g[f"obs/sensor_param/{cam}/extrinsic_cv"].shape == (T + 1, 3, 4)
        assert g["terminated"].shape == g["truncated"].shape == (T,)
        step0 = {k: _read(g["obs"][k], 0) for k in g["obs"]}
    # the stored first frame converts to exactly what the env wrapper returned for that seed
    live, _ = env.reset(seed=0)
    stored = convert_obs(step0, n_points=1024, generator=torch.Generator().manual_seed(0))
    for k in ("images", "depth", "cam_to_base", "proprio", "point_cloud"):
        np.testing.assert_allclose(stored[k], live[k], atol=1e-5, err_msg=k)
    # resuming a finished collection attempts nothing new and keeps the file
    (tmp_path / ".tmp_HabLitePlace-v0_seed000001.h5").write_bytes(b"partial")
    again = collect_demos("place", 1, tmp_path, seed=0, env=env.env)
    assert again["attempted"] == 1 and sorted(p.name for p in tmp_path.glob("*.h5")) == [h5_path.name]
    assert json.loads((tmp_path / PROGRESS).read_text())["attempted"] == {"0": True}


@pytest.mark.sim
def test_perturbed_collection_labels_with_the_expert_and_keeps_what_ran(lite_env, tmp_path):
    env = lite_env("place")
    collect_demos("place", 1, tmp_path, seed=0, env=env.env, perturb=0.3, keep_all=True)
    with h5py.File(tmp_path / "HabLitePlace-v0_seed000000.h5") as f:
        g = f["traj_0"]
        labels, ran = g["actions"][:], g["executed_actions"][:]
        assert json.loads(g.attrs["incom_perturbation"]) == {"kind": "base_bursts", "scale": 0.3,
                                                             "rate": 0.05, "length": 5}
    diff = ran - labels
    assert labels.shape == ran.shape and np.all(diff[:, :11] == 0)  # only the base is perturbed
    assert np.any(diff[:, 11:] != 0) and np.all(np.abs(ran) <= 1)
    with pytest.raises(ValueError, match="perturbation"):  # no mix of clean and perturbed demos in one folder
        collect_demos("place", 2, tmp_path, seed=0, env=env.env)


@pytest.mark.sim
def test_stop_spread_moves_where_the_expert_stops_and_is_part_of_the_folder(lite_env, tmp_path):
    env = lite_env("place")
    collect_demos("place", 1, tmp_path, seed=2, env=env.env, stop_spread=0.12, keep_all=True)
    with h5py.File(tmp_path / "HabLitePlace-v0_seed000002.h5") as f:
        g = f["traj_0"]
        meta, goal = json.loads(g.attrs["incom_stop_offset"]), g["obs/extra/goal_pos_wrt_base"][-1, :2]
    along, lateral = StopSpread(0.12, 0.06).offset(2)
    assert meta["offset_along_lateral"] == pytest.approx([along, lateral], abs=1e-4)
    assert np.hypot(along, lateral) > 0.08  # seed 2's offset is large enough to tell from the nominal stop
    # the base faces +x: the goal sits `along` nearer and `lateral` to the other side, to arrival tolerance
    np.testing.assert_allclose(goal, [0.62 - along, -lateral], atol=0.05)
    with pytest.raises(ValueError, match="stop spread"):  # no mix of spreads in one folder
        collect_demos("place", 2, tmp_path, seed=2, env=env.env)


@pytest.mark.sim
def test_hold_records_steps_past_the_first_success_and_is_part_of_the_folder(lite_env, tmp_path):
    env = lite_env("place")
    collect_demos("place", 1, tmp_path, seed=0, env=env.env, hold=5)
    with h5py.File(tmp_path / "HabLitePlace-v0_seed000000.h5") as f:
        success, actions = f["traj_0/success"][:], f["traj_0/actions"][:]
    first = int(np.argmax(success))
    assert success[first] and not success[:first].any() and len(success) == first + 6
    assert np.abs(actions[first + 1:, :7]).mean() < 0.05  # the expert holds the arm (nearly) still at rest
    assert json.loads((tmp_path / PROGRESS).read_text())["hold"] == 5
    assert json.loads((tmp_path / PROGRESS).read_text())["expert"] == E.EXPERT_VERSION
    with pytest.raises(ValueError, match="--hold"):  # no mix of demos with and without the finish
        collect_demos("place", 2, tmp_path, seed=0, env=env.env)


def _read(node, t):
    return {k: _read(node[k], t) for k in node} if isinstance(node, h5py.Group) else node[t]


@pytest.mark.sim
def test_blind_steps_reach_the_same_state_as_observed_ones(lite_env):
    """Skipping the cameras between re-plans changes nothing physical: same qpos, success, elapsed steps."""
    env = lite_env("close")
    actions = np.random.default_rng(5).uniform(-1, 1, (6, 13))

    def run(blind):
        env.reset(seed=3)
        for i, a in enumerate(actions):
            obs, reward, _, trunc, info = env.step(a, observe=not (blind and i < 5))
            if blind and i < 5:
                assert obs is None and reward == 0.0 and not trunc
        return obs, info, int(env.unwrapped.elapsed_steps[0])

    seen, blind = run(False), run(True)
    np.testing.assert_array_equal(seen[0]["proprio"][:15], blind[0]["proprio"][:15])  # qpos
    np.testing.assert_allclose(seen[0]["proprio"], blind[0]["proprio"], atol=1e-6)
    assert seen[1]["success"] == blind[1]["success"] and seen[2] == blind[2] == 6


@pytest.mark.sim
def test_observe_after_blind_steps_equals_the_observed_step(lite_env):
    """``observe()`` renders the current state: the same observation a normal step would have returned."""
    env = lite_env("close")
    actions = np.random.default_rng(6).uniform(-1, 1, (3, 13))
    env.reset(seed=4)
    for a in actions:
        seen = env.step(a)[0]
    env.reset(seed=4)
    for a in actions:
        env.step(a, observe=False)
    late = env.observe()
    assert set(late) == set(seen)
    np.testing.assert_allclose(late["proprio"], seen["proprio"], atol=1e-6)
    np.testing.assert_array_equal(late["images"], seen["images"])
    np.testing.assert_array_equal(late["depth"], seen["depth"])
    # Subsampled by the episode's generator, which advanced once per observation: the same cloud, another
    # draw of its points.
    assert late["point_cloud"].shape == seen["point_cloud"].shape


@pytest.mark.sim
@pytest.mark.parametrize("task, own", [("pick", "lifted"), ("place", "at_goal"),
                                       ("open", "articulation_open"), ("close", "articulation_closed")])
def test_info_reports_each_success_term(lite_env, task, own):
    """``info`` carries the terms success is made of (incom.evaluate's failure labels), blind steps too."""
    env = lite_env(task, render=False)
    _, info = env.reset(seed=0)
    u = env.unwrapped
    assert {"tcp_obj_dist", "is_grasped", "ee_rest", "is_robot_static", "drawer_fraction", own} <= set(info)
    target = u.handle_pose().p if task in ("open", "close") else u.obj.pose.p[0].numpy()
    tcp = u.agent.tcp.pose.p[0].numpy()
    assert info["tcp_obj_dist"] == pytest.approx(float(np.linalg.norm(tcp - target)), abs=1e-5)
    # At the start nothing is done: place holds the object away from the goal, a drawer is at its far end.
    assert info[own] is False and info["success"] is False
    if task == "place":
        assert info["is_grasped"] and info["tcp_obj_dist"] < 0.05
        goal = u.goal_xyz + [0, 0, float(u.obj_half[2])]
        assert info["obj_goal_dist"] == pytest.approx(float(np.linalg.norm(target - goal)), abs=1e-5)
        assert info["obj_goal_dist"] > 0.15  # held at rest, away from the goal: at_goal is False
    else:
        assert info["tcp_obj_dist"] > 0.5  # the robot starts 1-2 m away
    blind = env.step(np.zeros(13), observe=False)[4]
    assert set(info) - {"reconfigure"} <= set(blind)


def _goal_and_start(env, seed: int) -> tuple[np.ndarray, np.ndarray]:
    env.reset(seed=seed)
    return env.unwrapped.goal_xyz[:2].copy(), env.unwrapped.base_pose().p[:2].copy()


@pytest.mark.sim
def test_place_wide_spreads_the_goal_and_hides_it_from_the_start(lite_env):
    """place_wide: the disc is spread across the table and the base's start says nothing of where it is
    (place's start is drawn around the object, next to its goal); the success terms are place's."""
    from incom.envs.scene import GOAL_THRESH, WIDE_GOAL_X, WIDE_GOAL_Y, WIDE_TARGET_XY
    wide, place = lite_env("place_wide", render=False).env, lite_env("place", render=False).env
    goals, starts = map(np.array, zip(*(_goal_and_start(wide, s) for s in range(24))))
    place_goals = np.array([_goal_and_start(place, s)[0] for s in range(12)])
    assert goals[:, 1].std() > 1.5 * place_goals[:, 1].std()
    assert (goals[:, 0] >= WIDE_GOAL_X[0]).all() and (goals[:, 0] <= WIDE_GOAL_X[1]).all()
    assert (np.abs(goals[:, 1]) <= WIDE_GOAL_Y).all()
    assert np.allclose(np.linalg.norm(starts - WIDE_TARGET_XY, axis=1).clip(1.0, 2.0),
                       np.linalg.norm(starts - WIDE_TARGET_XY, axis=1), atol=0.02)
    # a blind release at the goals' mean misses many scenes (place: 3 of 20)
    assert (np.linalg.norm(goals - goals.mean(0), axis=1) > GOAL_THRESH).mean() > 0.3
    info = wide.unwrapped.evaluate()
    assert {"at_goal", "obj_goal_dist"} <= set(info) and not bool(info["success"])
