"""benchmarks/diagnose.py's arm-onset figures: an action array's onset step, and its place in a chunk."""

import numpy as np
import torch
from benchmark_script import load

from incom.layout import FETCH

diagnose = load("diagnose")

ARM = list(range(7))


def test_arm_joints_are_fetch_0_to_7_not_layout_arm():
    assert diagnose.arm_joints(FETCH.names) == ARM
    assert len(FETCH.arm) == 11  # layout.arm also holds the gripper, head and torso


def test_onset_is_the_first_step_above_the_threshold_on_the_arm_joints_only():
    actions = np.zeros((10, 13))
    actions[:, 7:] = 1.0  # gripper, head, torso, base: never the arm
    actions[2, 0] = 1.0  # one joint past the threshold, the mean over the 7 (1/7) not
    actions[4, :7] = -0.4  # |.| counts
    actions[6, :7] = 0.5
    assert diagnose.ARM_THRESHOLD == 0.3 and diagnose.onset_step(actions, ARM) == 4
    assert diagnose.onset_step(actions, ARM, threshold=0.1) == 2
    assert diagnose.onset_step(actions, ARM, threshold=0.45) == 6
    assert diagnose.onset_step(actions, ARM, threshold=0.5) is None  # strictly above
    assert np.allclose(diagnose.arm_magnitude(actions, ARM)[[2, 4]], [1 / 7, 0.4])


def test_chunk_position_counts_from_the_last_replan():
    replans = [0, 4, 8, 12]
    assert [diagnose.chunk_position(s, replans) for s in (0, 3, 4, 7, 13)] == [1, 4, 1, 4, 2]


def test_arm_zeroed_history_touches_the_arm_joints_of_a_copy_only():
    hist = torch.ones(2, 8, 13)
    obs = {"action_history": hist, "proprio": torch.ones(2, 5)}
    out = diagnose._arm_zeroed(obs, ARM)
    assert (out["action_history"][..., :7] == 0).all() and (out["action_history"][..., 7:] == 1).all()
    assert (hist == 1).all() and out["proprio"] is obs["proprio"]
