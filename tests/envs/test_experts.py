"""The expert's base pose controller on an ideal unicycle (no simulator): it arrives from every spawn-like pose."""

import numpy as np
import pytest

from incom.envs.experts import Expert, wrap


class Unicycle:
    """Just what ``Expert.base_action`` reads: a robot whose qpos starts with the base (x, y, yaw)."""

    def __init__(self, x, y, yaw):
        self.q = np.array([x, y, yaw], dtype=np.float64)

    def step(self, action, dt=0.05):  # base action: +-1 = +-1 m/s, +-pi rad/s
        v, w = action[0], action[1] * np.pi
        self.q += dt * np.array([v * np.cos(self.q[2]), v * np.sin(self.q[2]), w])


def controller(robot: Unicycle, goal) -> Expert:
    expert = object.__new__(Expert)  # no env: the base controller only needs qpos and the goal
    expert.qpos = lambda: robot.q.copy()
    expert.base_goal = np.asarray(goal, dtype=np.float64)
    return expert


def spawns(n, seed=0):
    """Starts like the HAB-lite scenes: 1-2 m from the target within +-45 deg, heading +-90 deg off it."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        target = np.array([1.0, rng.uniform(-0.3, 0.3)])
        r, ang = rng.uniform(1.0, 2.0), np.pi + rng.uniform(-np.pi / 4, np.pi / 4)
        start = target + r * np.array([np.cos(ang), np.sin(ang)])
        yaw = np.arctan2(*(target - start)[::-1]) + rng.uniform(-np.pi / 2, np.pi / 2)
        yield start, yaw, np.array([target[0] - 0.72, target[1], 0.0])


@pytest.mark.parametrize("seed", [0, 1])
def test_base_arrives_from_every_spawn_without_circling(seed):
    for start, yaw, goal in spawns(50, seed):
        robot = Unicycle(*start, yaw)
        expert = controller(robot, goal)
        for step in range(100):
            action, arrived = expert.base_action()
            if arrived:
                break
            robot.step(action)
        assert arrived, f"no arrival in 100 steps from {start.round(2)}, yaw {yaw:.2f}: ended at {robot.q.round(3)}"
        assert abs(wrap(robot.q[2] - goal[2])) < 0.04 and np.linalg.norm(robot.q[:2] - goal[:2]) < 0.05


def test_base_command_is_a_function_of_the_pose_only():
    robot = Unicycle(-1.0, 0.4, 0.3)
    expert = controller(robot, [0.3, 0.0, 0.0])
    first, _ = expert.base_action()
    for _ in range(30):  # drive somewhere and come back to the same pose: the command is the same
        robot.step(expert.base_action()[0])
    robot.q[:] = [-1.0, 0.4, 0.3]
    again, _ = expert.base_action()
    assert np.allclose(first, again)
    assert np.all(np.abs(first) <= 1.0)
