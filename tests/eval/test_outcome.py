"""Per-episode outcome and failure label (incom.evaluate.episode_outcome) on synthetic info sequences, their
counts in the result JSON, and where `incom eval` writes for a run and for its checkpoints."""

import json

import numpy as np
import pytest
import torch
import train_fakes

from incom import checkpoint as ck
from incom.cli import main as cli_main
from incom.curve import eval_points
from incom.evaluate import (
    closest_text,
    default_out,
    dropped,
    episode_outcome,
    evaluate,
    info_terms,
    markdown_table,
    reach_text,
    subtask_of,
)

FAR, NEAR = {"tcp_obj_dist": 0.30}, {"tcp_obj_dist": 0.02}
HELD = {**NEAR, "is_grasped": True}
UP = {**HELD, "lifted": True}
DONE = {**UP, "ee_rest": True, "is_robot_static": True}


def pick_step(**kw) -> dict:
    """One pick info; unset terms take their failing value (far, not grasped, not lifted, moving)."""
    return {"success": False, "tcp_obj_dist": 0.30, "is_grasped": False, "lifted": False, "ee_rest": False,
            "is_robot_static": False, "drawer_fraction": 0.0} | kw


def label(steps: list[dict], subtask: str = "pick") -> str | None:
    infos = [pick_step()] + [pick_step(**s) for s in steps] if subtask == "pick" else steps
    return episode_outcome(infos, subtask, ran_to_length=True)["failure"]


@pytest.mark.parametrize("steps, expected", [
    ([FAR, FAR], "never_near"),
    ([FAR, NEAR], "no_grasp"),
    ([NEAR, HELD, NEAR], "no_lift"),  # grasped, let go before lifting: lifting is the first stage missed
    ([HELD, UP, NEAR], "dropped"),
    ([HELD, UP], "not_at_rest"),
    ([HELD, UP, {**UP, "ee_rest": True}], "not_static"),
    ([HELD, {**DONE, "success": True}], None),
    ([HELD, {**DONE, "success": True}, UP], "lost:not_at_rest"),  # success once, not at the end
])
def test_pick_labels_name_the_first_missing_stage(steps, expected):
    assert label(steps) == expected


def test_pick_outcome_fields():
    infos = [pick_step(), pick_step(**HELD), pick_step(**UP), pick_step(tcp_obj_dist=0.011)]
    out = episode_outcome(infos, "pick", ran_to_length=True)
    assert out == {"closest_tcp_obj_dist": 0.011, "timed_out": True, "ee_rest_at_end": False,
                   "static_at_end": False, "grasped_ever": True, "grasped_at_end": False, "dropped": True,
                   "lifted_ever": True, "at_goal_at_end": None, "obj_goal_dist_at_end": None,
                   "failure": "dropped"}
    assert not episode_outcome(infos, "pick", ran_to_length=False)["timed_out"]  # ended early, not by time
    assert json.dumps(out)


def place_step(**kw) -> dict:
    return {"success": False, "tcp_obj_dist": 0.01, "is_grasped": True, "at_goal": False, "ee_rest": False,
            "is_robot_static": False} | kw


@pytest.mark.parametrize("last, expected", [
    ({}, "not_at_goal"),
    ({"at_goal": True}, "still_grasped"),
    ({"at_goal": True, "is_grasped": False}, "not_at_rest"),
    ({"at_goal": True, "is_grasped": False, "ee_rest": True}, "not_static"),
    ({"at_goal": True, "is_grasped": False, "ee_rest": True, "is_robot_static": True, "success": True}, None),
])
def test_place_labels(last, expected):
    assert label([place_step(), place_step(**last)], "place") == expected


def test_place_reports_the_objects_distance_from_its_goal_at_the_end():
    """Place's gripper holds the object from the start (tcp-object ~0): the miss is the object's distance from
    the goal where the episode ended, which closest_text and reach_text then report instead."""
    infos = [place_step(obj_goal_dist=0.9), place_step(obj_goal_dist=0.1),
             place_step(obj_goal_dist=0.31, is_grasped=False)]
    out = episode_outcome(infos, "place", ran_to_length=True)
    assert out["obj_goal_dist_at_end"] == 0.31 and out["closest_tcp_obj_dist"] == 0.01
    records = [{"outcome": out}, {"outcome": out | {"obj_goal_dist_at_end": 0.05}}]
    assert closest_text(records) == "median 18.0 cm (min 5.0)"
    assert reach_text(records) == "object-goal distance at the end median 18.0 cm (min 5.0)"
    pick = [{"outcome": {"closest_tcp_obj_dist": 0.02, "obj_goal_dist_at_end": None}}]
    assert reach_text(pick) == "closest gripper-target distance median 2.0 cm (min 2.0)"
    assert reach_text([{"outcome": None}]) is None


def test_dropped_counts_releases_away_from_goal_and_not_at_a_success():
    at_goal = [place_step(), place_step(at_goal=True), place_step(at_goal=True, is_grasped=False)]
    away = [place_step(), place_step(is_grasped=False)]
    at_success = [pick_step(**HELD), pick_step(success=True), pick_step()]  # released at the success step
    assert dropped(at_goal) is False and dropped(away) is True and dropped(at_success) is False
    assert dropped([{"success": False}, {"success": False}]) is None  # grasp not reported


def drawer_step(dist: float, fraction: float, done: bool, name: str = "articulation_open") -> dict:
    return {"success": done, "tcp_obj_dist": dist, "drawer_fraction": fraction, name: done,
            "is_grasped": True, "ee_rest": False, "is_robot_static": False}


@pytest.mark.parametrize("subtask, steps, expected", [
    ("open", [drawer_step(0.4, 0.0, False), drawer_step(0.2, 0.1, False)], "never_near"),
    ("open", [drawer_step(0.4, 0.0, False), drawer_step(0.01, 0.5, False)], "not_enough_travel"),
    ("open", [drawer_step(0.01, 0.95, True)], None),
    ("close", [drawer_step(0.01, 0.0, True, "articulation_closed"),
               drawer_step(0.3, 0.2, False, "articulation_closed")], "lost:not_enough_travel"),
])
def test_drawer_labels_and_final_fraction(subtask, steps, expected):
    out = episode_outcome(steps, subtask, ran_to_length=True)
    assert out["failure"] == expected and out["drawer_fraction"] == steps[-1]["drawer_fraction"]
    assert "grasped_ever" not in out  # HabLite's is_grasped there is the table object's


def test_missing_terms_are_skipped():
    # MS-HAB's pick reports no distance or lift, and is_static under its own name.
    mshab = [{"success": False, "is_grasped": False, "ee_rest": True, "is_static": True},
             {"success": False, "is_grasped": True, "ee_rest": True, "is_static": True}]
    out = episode_outcome(mshab, "pick", ran_to_length=False)
    assert out["closest_tcp_obj_dist"] is None and out["lifted_ever"] is None and out["static_at_end"]
    assert out["grasped_at_end"] and out["failure"] == "unexplained"  # every reported term holds
    assert episode_outcome(mshab[:1], "pick", ran_to_length=False)["failure"] == "no_grasp"
    place = [{"success": False, "is_grasped": False, "obj_at_goal": False}]
    assert episode_outcome(place, "place", ran_to_length=True)["failure"] == "not_at_goal"
    bare = episode_outcome([{"success": False}], "fake_never", ran_to_length=True)
    assert bare["failure"] == "unexplained" and bare["grasped_ever"] is None and bare["dropped"] is None
    with pytest.raises(ValueError, match="reset's info"):
        episode_outcome([], "pick", ran_to_length=True)


def test_info_terms_keeps_scalars_of_the_success_terms_only():
    info = {"success": torch.tensor([True]), "tcp_obj_dist": torch.tensor([0.25]), "elapsed_steps": 3,
            "is_static": torch.tensor([False])}
    assert info_terms(info) == {"success": True, "tcp_obj_dist": 0.25, "is_static": False}
    assert [subtask_of(t) for t in ("pick", "HabLiteClose-v0", "mshab:set_table/open@val", "fake_reach",
                                    "place_wide", "HabLitePlaceWide-v0")] == \
        ["pick", "close", "open", "fake_reach", "place", "place"]


class TermsEnv(train_fakes.FakeEnv):
    """The fake 1-D reach reporting pick terms: the tcp is at x, the object at 0.5 + ``gap``; nothing grasps
    (x moves at most 3 in an episode)."""

    blind_steps = True

    def __init__(self, gap: float):
        super().__init__("fake_never")
        self.gap, self.blind = gap, 0

    def _terms(self, info):
        return info | {"tcp_obj_dist": abs(self.x - 0.5 - self.gap), "is_grasped": False, "lifted": False}

    def reset(self, seed=None):
        obs, info = super().reset(seed)
        return obs, self._terms(info)

    def step(self, action, observe=True):
        self.blind += not observe
        obs, r, term, trunc, info = super().step(action)
        return None if not observe else obs, r, term, trunc, self._terms(info)


@pytest.mark.parametrize("gap, expected", [(10.0, "never_near"), (0.0, "no_grasp")])
def test_result_counts_failures_overall_and_per_seed(forward_policy, gap, expected):
    envs = []

    def make_env(task, **kw):
        envs.append(TermsEnv(gap))
        return envs[-1]

    res = evaluate(forward_policy, "pick", seeds=(0, 1), episodes=2, execute=4, make_env=make_env)
    assert envs[0].blind > 0  # the outcome also saw the steps taken without observing
    assert res["failures"] == {expected: 4}
    assert res["failures_seeds"] == {"0": {expected: 2}, "1": {expected: 2}}
    ep = res["episodes"][0]
    assert ep["failure"] == expected and ep["outcome"]["timed_out"] and ep["outcome"]["grasped_ever"] is False
    assert json.loads(json.dumps(res))["failures"] == {expected: 4}
    assert f"Why episodes were not a success at the end (4 of 4): `{expected}` 4" in markdown_table(res)
    closest = [100 * e["outcome"]["closest_tcp_obj_dist"] for e in res["episodes"]]
    reach = f"; closest gripper-target distance median {np.median(closest):.1f} cm (min {min(closest):.1f})"
    assert reach in markdown_table(res)


def test_successes_count_no_failure(forward_policy):
    res = evaluate(forward_policy, "fake_reach", seeds=(0,), episodes=2, make_env=train_fakes.make_env)
    assert res["failures"] == {} and all(e["failure"] is None for e in res["episodes"])
    assert "(0 of 2): none" in markdown_table(res)
    lost = evaluate(forward_policy, "fake_pass", seeds=(0,), episodes=1, make_env=train_fakes.make_env)
    assert lost["failures"] == {"lost:unexplained": 1}  # success once, not at the end; no terms reported


def test_default_out_is_the_runs_eval_folder(tmp_path):
    run = tmp_path / "run"
    policy = run / "checkpoints" / "step_0000010" / "policy"
    assert default_out(str(run), policy, "pick") == run / "eval" / "pick.json"
    assert default_out(str(policy.parent), policy, "pick") == run / "eval" / "pick_step_0000010.json"
    assert default_out(str(policy), policy, "pick") == run / "eval" / "pick_step_0000010.json"
    alone = tmp_path / "my_policy"
    assert default_out(str(alone), alone, "pick") == alone / "eval" / "pick.json"


def test_cli_writes_checkpoint_evals_where_the_learning_curve_reads_them(forward_policy, tmp_path):
    run = tmp_path / "run"
    for step in (5, 10):
        ck.save_checkpoint(run, step, forward_policy, {"step": step})
    (run / "train_config.json").write_text(json.dumps({"args": {"batch_size": 4}}))
    base = ["eval", "--task", "fake_reach", "--episodes", "1", "--seeds", "0"]
    assert cli_main(base + ["--run", str(run / "checkpoints" / "step_0000005")]) == 0
    assert cli_main(base + ["--run", str(run)]) == 0  # the newest checkpoint, step 10
    assert sorted(p.name for p in (run / "eval").glob("*.json")) == ["fake_reach.json",
                                                                     "fake_reach_step_0000005.json"]
    assert [(p["step"], p["samples_seen"]) for p in eval_points(run)] == [(5, 20), (10, 40)]
    assert not list((run / "checkpoints").rglob("eval"))  # nothing left where pruning deletes it
