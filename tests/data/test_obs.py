import math

import numpy as np
import pytest
import torch

from incom.data.obs import PRIVILEGED_EXTRA_KEYS, convert_obs, is_privileged
from incom.geometry import backproject

IMG = 32


def raw_obs(synth, base=(1.0, 2.0, math.pi / 2), cam_offset=0.5, depth_mm=2000, batch=False, torch_in=False):
    """Base at (x, y, yaw); both cameras 1 m up, ``cam_offset`` ahead of the base, facing its heading."""
    x, y, yaw = base
    qpos = np.zeros(15, np.float32)
    qpos[:3] = base
    cam_pos = np.array([x + cam_offset * math.cos(yaw), y + cam_offset * math.sin(yaw), 1.0])
    rng = np.random.default_rng(0)
    cam = lambda: {"rgb": rng.integers(0, 256, (IMG, IMG, 3), dtype=np.uint8),
                   "depth": np.full((IMG, IMG, 1), depth_mm, np.int16)}
    par = lambda: {"intrinsic_cv": synth.intrinsic(IMG), "extrinsic_cv": synth.extrinsic(cam_pos, yaw),
                   "cam2world_gl": np.eye(4)}
    raw = {"agent": {"qpos": qpos, "qvel": np.arange(15, dtype=np.float32)},
           "extra": {"tcp_pose_wrt_base": np.arange(7, dtype=np.float32) + 100,
                     "obj_pose_wrt_base": np.ones(7), "goal_pos_wrt_base": np.ones(3),
                     "is_grasped": np.array(True)},
           "sensor_data": {"fetch_head": cam(), "fetch_hand": cam()},
           "sensor_param": {"fetch_head": par(), "fetch_hand": par()}}

    def wrap(d):
        if isinstance(d, dict):
            return {k: wrap(v) for k, v in d.items()}
        a = np.asarray(d)[None] if batch else np.asarray(d)
        return torch.from_numpy(a) if torch_in else a
    return wrap(raw)


def test_cam_to_base_geometry_sees_known_point(synth):
    # Base at (1, 2) facing world +y; camera 0.5 m ahead, 1 m up; a wall 2 m in front of the camera.
    out = convert_obs(raw_obs(synth), n_points=4096)
    expected = np.array([[0, 0, 1, 0.5], [-1, 0, 0, 0], [0, -1, 0, 1.0], [0, 0, 0, 1]], np.float32)
    np.testing.assert_allclose(out["cam_to_base"][0], expected, atol=1e-6)
    pts = out["point_cloud"][out["point_mask"]]
    assert len(pts) == 2 * IMG * IMG
    np.testing.assert_allclose(pts[:, 0], 2.5, atol=1e-5)  # the wall is 2.5 m ahead of the base
    c = IMG // 2 - 1  # the optical-axis pixel sees the point straight ahead at camera height
    grid = backproject(*(torch.from_numpy(out[k][0]) for k in ("depth", "intrinsics", "cam_to_base")))
    np.testing.assert_allclose(grid[c, c].numpy(), [2.5, 0, 1.0], atol=1e-5)
    assert out["depth"].dtype == np.float32 and out["depth"][0, 0, 0] == pytest.approx(2.0)


def test_privileged_extras_never_reach_proprio(synth):
    raw = raw_obs(synth)
    out = convert_obs(raw)
    expected = np.concatenate([raw["agent"]["qpos"], raw["agent"]["qvel"], raw["extra"]["tcp_pose_wrt_base"]])
    np.testing.assert_array_equal(out["proprio"], expected.astype(np.float32))
    for key in ("obj_pose_wrt_base", "goal_pos_wrt_base", "is_grasped"):
        raw["extra"][key] = np.full_like(np.asarray(raw["extra"][key], float), 7.0)
    np.testing.assert_array_equal(convert_obs(raw)["proprio"], out["proprio"])
    assert {"obj_pose_wrt_base", "goal_pos_wrt_base", "is_grasped"} <= PRIVILEGED_EXTRA_KEYS
    assert (is_privileged("cube_pose") and is_privileged("target_pos")
            and not is_privileged("tcp_pose_wrt_base"))


def test_torch_batched_input_matches_numpy(synth):
    g = lambda: torch.Generator().manual_seed(3)
    a = convert_obs(raw_obs(synth), generator=g(), n_points=256)
    b = convert_obs(raw_obs(synth, batch=True, torch_in=True), generator=g(), n_points=256)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert a["images"].shape == (2, 3, IMG, IMG) and a["images"].dtype == np.uint8


def test_point_subset_deterministic_given_generator(synth):
    raw = raw_obs(synth)
    a = convert_obs(raw, n_points=100, generator=torch.Generator().manual_seed(1))
    b = convert_obs(raw, n_points=100, generator=torch.Generator().manual_seed(1))
    c = convert_obs(raw, n_points=100, generator=torch.Generator().manual_seed(2))
    np.testing.assert_array_equal(a["point_rgb"], b["point_rgb"])
    assert not np.array_equal(a["point_rgb"], c["point_rgb"])


def test_invalid_depth_is_zero_and_not_a_point(synth):
    raw = raw_obs(synth, depth_mm=-5)
    raw["sensor_data"]["fetch_hand"]["depth"][:] = 1000
    out = convert_obs(raw, n_points=4096)
    assert (out["depth"][0] == 0).all()
    assert out["point_mask"].sum() == IMG * IMG


def test_missing_camera_names_it_and_the_present_ones(synth):
    raw = raw_obs(synth)
    del raw["sensor_data"]["fetch_hand"]
    with pytest.raises(ValueError, match=r"fetch_hand.*fetch_head"):
        convert_obs(raw)
    with pytest.raises(ValueError, match="qvel"):
        convert_obs({"agent": {"qpos": np.zeros(15)}, "sensor_data": {}, "sensor_param": {}})


def test_cameras_of_different_sizes_are_rejected(synth):
    raw = raw_obs(synth)
    raw["sensor_data"]["fetch_hand"] = {"rgb": np.zeros((16, 16, 3), np.uint8),
                                        "depth": np.ones((16, 16, 1), np.int16)}
    with pytest.raises(ValueError, match="different image shapes"):
        convert_obs(raw)


def test_root_pose_moves_the_base_frame(synth):
    # Root at (1, 2) turned +90°, base joints at the origin: the same world camera as the default scene.
    raw = raw_obs(synth)
    raw["agent"]["qpos"][:3] = 0
    half = math.pi / 4
    as_pq = convert_obs(raw, root_pose=np.array([1.0, 2.0, 0, math.cos(half), 0, 0, math.sin(half)]))
    expected = convert_obs(raw_obs(synth))["cam_to_base"]
    np.testing.assert_allclose(as_pq["cam_to_base"], expected, atol=1e-5)
    as_matrix = convert_obs(raw, root_pose=torch.eye(4)[None])
    assert not np.allclose(as_matrix["cam_to_base"], expected, atol=1e-3)
    with pytest.raises(ValueError, match="root_pose"):
        convert_obs(raw, root_pose=np.zeros(6))


@pytest.mark.sim
@pytest.mark.slow
def test_cam_to_base_matches_maniskill_fetch():
    # A moved root (PickCube puts Fetch's root at (-1.05, 0, -0.92)) and a driven base: compare with
    # base_link^-1 * cam2world from ManiSkill's own OpenGL pose, and check the floor lands at base z = 0.
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("mani_skill.envs")
    env = gym.make("PickCube-v1", robot_uids="fetch", obs_mode="rgb+depth", control_mode="pd_joint_delta_pos",
                   sensor_configs={"width": 32, "height": 32})
    try:
        env.reset(seed=0)
        action = np.zeros(13)
        action[11:] = (1.0, 0.5)
        for _ in range(4):
            raw, *_ = env.step(action)
        agent = env.unwrapped.agent
        out = convert_obs(raw, n_points=512, root_pose=agent.robot.pose.raw_pose)
        base_to_world = agent.base_link.pose.to_transformation_matrix()[0].numpy()
    finally:
        env.close()
    for v, cam in enumerate(("fetch_head", "fetch_hand")):
        cam_to_world = raw["sensor_param"][cam]["cam2world_gl"][0].numpy() @ np.diag([1, -1, -1, 1])
        np.testing.assert_allclose(out["cam_to_base"][v], np.linalg.inv(base_to_world) @ cam_to_world,
                                   atol=1e-4)
    assert out["point_cloud"][out["point_mask"]][:, 2].min() > -0.01
