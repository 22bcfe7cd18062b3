"""benchmarks/diagnose.py release-eval: replaying a place episode's actions finds where it let go."""

import json

import numpy as np
import pytest
from benchmark_script import expert_actions, load

diagnose = load("diagnose")


TASK = "place"  # the conftest's env


def test_expert_release_is_at_the_goal_on_the_table_and_the_replay_reproduces_its_end(env):
    actions = expert_actions(env, 7)
    env.reset(seed=7)
    r = diagnose.release_point(env, actions)
    at = r["release"]
    assert 0 < at["step"] < len(actions)
    assert np.hypot(at["ahead"], at["left"]) < 0.03 and abs(at["height"]) < 0.02
    assert 0.5 < at["base_goal"] < 0.75  # the expert drives to 0.62 m from the goal
    np.testing.assert_allclose(at["obj_world"], np.asarray(env.unwrapped.goal_xyz)[:2], atol=0.03)
    assert r["end_goal_dist"] < 0.05
    assert diagnose._expert_release(env, 7) == r


def test_a_prefix_that_still_holds_the_object_never_releases_and_ends_away_from_the_goal(env):
    actions = expert_actions(env, 7)
    env.reset(seed=7)
    r = diagnose.release_point(env, actions[:20])
    assert r["release"] is None and r["end_goal_dist"] > 0.1


def test_summary_splits_by_success_and_skips_episodes_that_never_released(capsys):
    point = {"ahead": 0.1, "left": -0.02, "base_goal": 0.6, "height": 0.0}
    at = lambda step, **kw: {"release": {"step": step, **point, **kw}, "end_goal_dist": 0.2}
    rows = [{"policy": at(80), "success": True, "recorded": 0.2, "expert": None},
            {"policy": at(100, left=-0.2), "success": False, "recorded": 0.25, "expert": None},
            {"policy": {"release": None, "end_goal_dist": 0.3}, "success": False, "recorded": 0.3,
             "expert": None}]
    diagnose._print_release_summary(rows)
    out = capsys.readouterr().out
    assert "policy successes: 1 released; median step 80, object-goal ahead +10.0 cm left -2.0 cm" in out
    assert "policy failures: 1 released; median step 100" in out
    assert "left -2.0 cm, base-goal 60 cm, height 0.0 cm; |ahead| 10.0 cm, |left| 2.0 cm; sideways" in out
    assert "(|left| > |ahead|) 0\n" in out and "|left| 20.0 cm; sideways (|left| > |ahead|) 1\n" in out
    assert "expert: none released" in out
    assert "max |difference| 5.00 cm" in out


def test_goal_following_is_one_for_a_policy_that_finds_the_disc_and_zero_for_one_place():
    goals = [[0.0, -0.1], [-0.1, 0.2], [-0.05, 0.0], [-0.12, 0.1]]
    row = lambda g, obj: {"goal_world": g, "policy": {"release": {"obj_world": obj}}}
    sees = [row(g, [g[0] + 0.02, g[1] - 0.01]) for g in goals]
    blind = [row(g, [-0.06, 0.03]) for g in goals]
    np.testing.assert_allclose(diagnose.goal_following(sees), (1.0, 1.0))
    np.testing.assert_allclose(diagnose.goal_following(blind), (0.0, 0.0), atol=1e-12)
    never = {"goal_world": goals[0], "policy": {"release": None}}  # never let go: not a release point
    assert diagnose.goal_following(sees[:2] + [never]) is None


def test_off_centre_rows_are_the_goals_beyond_the_success_radius_of_the_mean_goal():
    from incom.envs.scene import GOAL_THRESH
    assert diagnose.GOAL_RADIUS == GOAL_THRESH
    rows = [{"goal_world": [0.0, y], "success": ok} for y, ok in ((0.0, True), (0.02, True), (-0.02, False),
                                                                   (0.3, True), (-0.3, False))]
    assert [r["goal_world"][1] for r in diagnose.off_centre(rows)] == [0.3, -0.3]
    assert diagnose.off_centre([{"goal_world": None}]) == []


def test_an_episode_without_actions_and_an_eval_of_another_task_are_named_errors(env, tmp_path):
    env.reset(seed=7)
    with pytest.raises(ValueError, match="recorded none"):
        diagnose.release_point(env, [])
    path = tmp_path / "close_seed1.json"
    path.write_text('{"task": "close", "episodes": []}')
    with pytest.raises(ValueError, match="reads place evaluations, not 'close'"):
        diagnose.release_eval(type("A", (), {"evals": [str(path)], "expert": False, "pool": False,
                                             "plot": None})())


@pytest.mark.parametrize("pool", [False, True])
def test_pool_summarises_the_files_episodes_together(env, tmp_path, capsys, pool):
    actions = expert_actions(env, 7)
    episode = {"env_seed": 7, "success": True, "actions": [a.tolist() for a in actions]}
    paths = []
    for s in (1, 2):
        paths.append(tmp_path / f"place_seed{s}.json")
        paths[-1].write_text(json.dumps({"task": "place", "episodes": [episode]}))
    png = tmp_path / "release.png"
    diagnose.release_eval(type("A", (), {"evals": [str(p) for p in paths], "expert": False, "pool": pool,
                                         "plot": str(png) if pool else None})())
    out = capsys.readouterr().out
    assert png.is_file() == pool and (not pool or png.read_bytes()[:4] == b"\x89PNG")
    assert out.count("policy successes: 1 released") == 2
    assert ("all 2 files pooled (2 episodes):" in out) == pool
    assert ("policy successes: 2 released" in out) == pool


def test_release_spread_is_zero_for_one_place_and_measures_the_offset_from_the_mean_goal():
    goals = [[0.0, -0.1], [-0.1, 0.2], [-0.05, 0.0], [-0.05, 0.1]]  # mean (-0.05, 0.05)
    row = lambda g, obj: {"goal_world": g, "policy": {"release": {"obj_world": obj}}}
    blind = diagnose.release_spread([row(g, [0.05, 0.05]) for g in goals])
    np.testing.assert_allclose(blind["std"], (0.0, 0.0), atol=1e-12)
    assert blind["from_mean_goal"] == pytest.approx(0.1)
    np.testing.assert_allclose(blind["offset"], (0.1, 0.0), atol=1e-12)
    sees = diagnose.release_spread([row(g, g) for g in goals])
    np.testing.assert_allclose(sees["std"], np.std(goals, axis=0))
    np.testing.assert_allclose(sees["offset"], (0.0, 0.0), atol=1e-12)
    assert diagnose.release_spread([row(g, g) for g in goals[:2]]) is None


def test_a_runs_label_is_its_folder_with_eval_folded_into_the_run():
    assert diagnose.run_label("runs/a/eval/place_seed1.json") == "runs/a"
    assert diagnose.run_label("runs/relay/place_seed2.json") == "runs/relay"
