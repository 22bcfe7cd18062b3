"""benchmarks/distractor.py: the same place_wide scene with its distractor box moved, nothing else."""

import numpy as np
import pytest
from benchmark_script import load

distractor = load("distractor")


TASK = "place_wide"  # the conftest's env


def scene_of(env, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    env.reset(seed=seed)
    u = env.unwrapped
    return (u.distractor.pose.p[0].numpy().copy(), np.asarray(u.goal_xyz).copy(),
            u.obj.pose.p[0].numpy().copy())


@pytest.mark.parametrize("mode", distractor.MODES)
def test_the_box_moves_and_the_scene_stays(env, monkeypatch, mode):
    from incom.envs import scene
    monkeypatch.setattr(scene.HabLiteEnv, "_place_objects", scene.HabLiteEnv._place_objects)  # undone after
    box, goal, obj = scene_of(env, 100003)
    distractor.patch(mode)
    moved, goal2, obj2 = scene_of(env, 100003)
    np.testing.assert_allclose(goal2, goal)
    np.testing.assert_allclose(obj2, obj, atol=1e-3)
    if mode == "mirror":
        np.testing.assert_allclose(moved, box * [1, -1, 1], atol=0.01)
        assert np.sign(moved[1]) == np.sign(goal[1])  # now on the disc's side
    else:
        assert moved[0] - box[0] == pytest.approx(20.0, abs=0.01)


def test_an_unknown_mode_is_refused(monkeypatch):
    monkeypatch.setattr("sys.argv", ["distractor.py", "swap", "--run", "R"])
    with pytest.raises(SystemExit, match="hide"):
        distractor.main()


@pytest.mark.parametrize("args, match", [(["--task", "place_wide", "--workers", "2"], "--workers 1"),
                                         (["--task", "place"], "only place_wide"),
                                         (["--workers", "1"], "only place_wide")])
def test_what_would_evaluate_unchanged_scenes_is_refused(monkeypatch, args, match):
    monkeypatch.setattr("sys.argv", ["distractor.py", "hide", "--run", "R", *args])
    with pytest.raises(SystemExit, match=match):
        distractor.main()
    distractor.check_eval_args(["--run", "R", "--task", "place_wide", "--workers", "1"])  # its use passes
