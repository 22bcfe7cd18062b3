import dataclasses
import json

import av
import numpy as np
import pytest
import torch
import train_fakes

from incom.cli import main as cli_main
from incom.evaluate import env_seed, evaluate, markdown_table

SCHEMA = {"task", "policy", "episodes_per_seed", "seeds", "mean", "std", "episodes", "wall_s"}


def test_protocol_result_schema_and_rates(forward_policy):
    res = evaluate(forward_policy, "fake_reach", seeds=(0, 1), episodes=3, make_env=train_fakes.make_env)
    assert SCHEMA <= set(res)
    assert res["seeds"] == {"0": 1.0, "1": 1.0} and res["mean"] == 1.0 and res["std"] == 0.0
    assert [(e["seed"], e["episode"]) for e in res["episodes"]] == [(s, i) for s in (0, 1) for i in range(3)]
    ep = res["episodes"][4]
    assert ep["env_seed"] == env_seed(1, 1) == 100_001
    assert 3 <= ep["success_step"] <= 8 and ep["steps"] == 30  # MS-HAB's protocol: run to the env's length
    assert ep["success_once"] and ep["success_at_end"] and res["mean_at_end"] == 1.0
    assert len(ep["actions"]) == ep["steps"] and len(ep["actions"][0]) == 13
    assert (len(ep["scale_weights"]) == ep["steps"]
            and sum(ep["scale_weights"][0]) == pytest.approx(1, abs=1e-3))
    json.dumps(res)  # the whole record must be JSON-serialisable


def test_success_once_and_at_end_differ_when_success_is_lost(forward_policy):
    res = evaluate(forward_policy, "fake_pass", seeds=(0,), episodes=2, make_env=train_fakes.make_env)
    assert res["mean"] == 1.0 and res["mean_at_end"] == 0.0
    assert all(e["success_once"] and e["success_at_end"] is False for e in res["episodes"])
    table = markdown_table(res)
    assert "| fake_pass | test_mlp | success once | 100.0 | 100.0 ± 0.0 | 2 |" in table
    assert "| fake_pass | test_mlp | success at end | 0.0 | 0.0 ± 0.0 | 2 |" in table


def test_stop_at_success_ends_episodes_early_and_leaves_at_end_unmeasured(forward_policy):
    res = evaluate(forward_policy, "fake_pass", seeds=(0,), episodes=2, make_env=train_fakes.make_env,
                   stop_at_success=True)
    assert all(e["steps"] == e["success_step"] < 30 and e["success_at_end"] is None for e in res["episodes"])
    assert res["mean"] == 1.0 and res["mean_at_end"] is None and res["seeds_at_end"] is None
    assert "success at end" not in markdown_table(res)


def test_stationary_head_zeroes_head_actions_in_execution_and_history(forward_policy):
    with torch.no_grad():
        forward_policy.net[-1].bias.view(forward_policy.config.horizon, -1)[:, 8:10] = 0.7  # head pan, tilt
    moved = evaluate(forward_policy, "fake_never", seeds=(0,), episodes=1, max_steps=4,
                     make_env=train_fakes.make_env)["episodes"][0]["actions"]
    held = evaluate(forward_policy, "fake_never", seeds=(0,), episodes=1, max_steps=4,
                    make_env=train_fakes.make_env, stationary_head=True)["episodes"][0]["actions"]
    assert all(a[8] == pytest.approx(0.7) for a in moved)
    assert all(a[8] == a[9] == 0.0 and a[0] == pytest.approx(1.0) for a in held)


def test_failing_task_runs_env_length_and_mean_std_over_seeds(forward_policy, monkeypatch):
    res = evaluate(forward_policy, "fake_never", seeds=(0,), episodes=2, make_env=train_fakes.make_env)
    assert res["mean"] == 0.0 and all(e["steps"] == 30 for e in res["episodes"])  # FakeEnv length
    table = markdown_table({**res, "seeds": {"0": 0.5, "1": 1.0}, "mean": 0.75, "std": 0.25,
                            "seeds_at_end": None})
    assert "| fake_never | test_mlp | success once | 50.0 | 100.0 | 75.0 ± 25.0 | 2 |" in table


def test_receding_horizon_replans_and_feeds_executed_history(forward_policy):
    seen = []
    chunk = forward_policy.predict_action_chunk

    def spy(obs, generator=None):
        seen.append((obs["action_history"][0].clone(), obs["history_mask"][0].clone()))
        return chunk(obs, generator)

    forward_policy.predict_action_chunk = spy
    res = evaluate(forward_policy, "fake_never", seeds=(0,), episodes=1, execute=3, max_steps=8,
                   make_env=train_fakes.make_env)
    ep = res["episodes"][0]
    assert ep["replan_steps"] == [0, 3, 6] and ep["steps"] == 8
    hist, mask = seen[1]
    assert mask.tolist() == [False, True, True, True]  # H=4, three actions executed so far
    assert torch.allclose(hist[1:], torch.tensor(ep["actions"][:3]), atol=1e-4)
    assert not seen[0][1].any()


def test_a_keypoint_policys_keypoint_is_recorded_at_each_replan_and_others_record_none(forward_policy):
    res = evaluate(forward_policy, "fake_never", seeds=(0,), episodes=1, execute=3, max_steps=8,
                   make_env=train_fakes.make_env)
    assert "keypoints" not in res["episodes"][0]
    chunk, calls = forward_policy.predict_action_chunk, []

    def with_keypoint(obs, generator=None):
        calls.append(len(calls))
        forward_policy.last_keypoint = torch.tensor([[0.5, 0.1 * len(calls), 0.7]])
        return chunk(obs, generator)

    forward_policy.predict_action_chunk = with_keypoint
    ep = evaluate(forward_policy, "fake_never", seeds=(0,), episodes=1, execute=3, max_steps=8,
                  make_env=train_fakes.make_env)["episodes"][0]
    assert ep["replan_steps"] == [0, 3, 6]
    np.testing.assert_allclose(ep["keypoints"], [[0.5, 0.1, 0.7], [0.5, 0.2, 0.7], [0.5, 0.3, 0.7]])


def test_bad_options_are_rejected(forward_policy):
    for kw, msg in [({"execute": 9}, "must be in"), ({"temporal_ensemble": True}, "no select_action")]:
        with pytest.raises(ValueError, match=msg):
            evaluate(forward_policy, "fake_reach", episodes=1, make_env=train_fakes.make_env, **kw)


def test_video_of_head_camera(forward_policy, tmp_path):
    res = evaluate(forward_policy, "fake_reach", seeds=(0,), episodes=1, make_env=train_fakes.make_env,
                   video_dir=tmp_path)
    ep = res["episodes"][0]
    with av.open(ep["video"]) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == ep["steps"] and frames[0].shape == (8, 8, 3)
    assert abs(int(frames[-1].mean()) - int(frames[0].mean())) > 10  # the fake camera brightens as x grows


def test_parallel_workers_match_one_process(forward_policy, tmp_path):
    forward_policy.save(tmp_path / "policy")
    kw = {"seeds": (0, 1), "episodes": 2, "make_env": train_fakes.make_env_registering,
          "policy_dir": tmp_path / "policy"}
    one = evaluate(forward_policy, "fake_reach", **kw)
    two = evaluate(forward_policy, "fake_reach", workers=2, **kw)
    assert one["episodes"] == two["episodes"]


def test_cli_writes_json_and_markdown(forward_policy, tmp_path):
    forward_policy.save(tmp_path / "policy")
    out = tmp_path / "res" / "r.json"
    assert cli_main(["eval", "--run", str(tmp_path / "policy"), "--task", "fake_reach", "--episodes", "2",
                     "--seeds", "0", "1", "2", "--out", str(out), "--execute", "4"]) == 0
    res = json.loads(out.read_text())
    assert SCHEMA | {"run", "command"} <= set(res) and set(res["seeds"]) == {"0", "1", "2"}
    assert len(res["episodes"]) == 6 and res["execute"] == 4
    assert ("| fake_reach | test_mlp | success once | 100.0 | 100.0 | 100.0 | 100.0 ± 0.0 | 2 |"
            in out.with_suffix(".md").read_text())


@pytest.mark.sim
def test_real_env_one_short_episode(monkeypatch):
    if train_fakes.REAL_ENV_MAKE is None:
        pytest.skip("incom.envs.make is not available")
    train_fakes.install(monkeypatch)
    env = train_fakes.REAL_ENV_MAKE("pick", n_points=256)
    obs, _ = env.reset(seed=0)
    proprio_dim = int(np.asarray(obs["proprio"]).shape[-1])
    policy = train_fakes.MLPPolicy(train_fakes.MLPConfig(proprio_dim=proprio_dim))
    res = evaluate(policy.eval(), "pick", seeds=(0,), episodes=1, max_steps=10, n_points=256,
                   make_env=lambda task, **kw: env)
    ep = res["episodes"][0]
    assert ep["steps"] == len(ep["actions"]) <= 10 and res["seeds"]["0"] in (0.0, 1.0)
    # The scene's success terms reach the outcome (blind steps too: 7 of each chunk's 8 run unobserved).
    out = ep["outcome"]
    assert 0.0 < out["closest_tcp_obj_dist"] < 3.0 and out["grasped_ever"] is False and out["timed_out"]
    assert out["ee_rest_at_end"] in (True, False) and out["lifted_ever"] is False
    assert ep["failure"] in ("never_near", "no_grasp") and res["failures"] == {ep["failure"]: 1}


def test_cli_set_overrides_inference_config_and_names_bad_keys(forward_policy, tmp_path):
    forward_policy.save(tmp_path / "policy")
    out = tmp_path / "r.json"
    base = ["eval", "--run", str(tmp_path / "policy"), "--task", "fake_reach", "--episodes", "1",
            "--seeds", "0", "--out", str(out)]
    assert cli_main(base + ["--set", "sleep_s=0.5"]) == 0
    assert json.loads(out.read_text())["overrides"] == {"sleep_s": 0.5}
    with pytest.raises(ValueError, match="cannot override.*nope"):
        cli_main(["--debug", *base, "--set", "nope=1"])
    with pytest.raises(ValueError, match="does not match the config"):  # architecture, not inference
        cli_main(["--debug", *base, "--set", "hidden=64"])


def test_evaluation_makes_its_env_with_the_policys_sampling(forward_policy):
    policy = forward_policy
    calls = []
    make_env = lambda task, **kw: calls.append(kw) or train_fakes.make_env(task, **kw)
    evaluate(policy, "fake_reach", seeds=(0,), episodes=1, make_env=make_env)
    assert calls == [{"n_points": policy.config.batch_spec().cloud_points,
                      "sampling": policy.config.batch_spec().sampling, "render": False}]


@pytest.mark.parametrize("needs_images, video, render", [(False, False, False), (False, True, True),
                                                         (True, False, True)])
def test_only_a_policy_that_reads_a_camera_field_or_a_video_makes_the_env_render(
        forward_policy, monkeypatch, tmp_path, needs_images, video, render):
    spec = dataclasses.replace(forward_policy.config.batch_spec(), needs_images=needs_images)
    monkeypatch.setattr(type(forward_policy.config), "batch_spec", lambda self: spec)
    calls = []
    make_env = lambda task, **kw: calls.append(kw["render"]) or train_fakes.make_env(task, **kw)
    evaluate(forward_policy, "fake_reach", seeds=(0,), episodes=1, make_env=make_env,
             video_dir=tmp_path if video else None)
    assert calls == [render]


def test_first_env_seed_rolls_those_scenes_and_needs_one_seed(forward_policy, tmp_path):
    res = evaluate(forward_policy, "fake_reach", seeds=(1,), episodes=2, make_env=train_fakes.make_env,
                   first_env_seed=1000)
    assert [e["env_seed"] for e in res["episodes"]] == [1000, 1001] and res["first_env_seed"] == 1000
    with pytest.raises(ValueError, match="needs one --seeds"):
        evaluate(forward_policy, "fake_reach", seeds=(0, 1), episodes=1, make_env=train_fakes.make_env,
                 first_env_seed=1000)
    with pytest.raises(ValueError, match="value >= 0"):
        evaluate(forward_policy, "fake_reach", seeds=(0,), episodes=1, make_env=train_fakes.make_env,
                 first_env_seed=-1)
    forward_policy.save(tmp_path / "policy")
    two = evaluate(forward_policy, "fake_reach", seeds=(1,), episodes=2, first_env_seed=1000, workers=2,
                   make_env=train_fakes.make_env_registering, policy_dir=tmp_path / "policy")
    assert two["episodes"] == res["episodes"]  # the worker processes roll the same scenes
    out = tmp_path / "r.json"
    assert cli_main(["eval", "--run", str(tmp_path / "policy"), "--task", "fake_reach", "--episodes", "2",
                     "--seeds", "0", "--first-env-seed", "7", "--out", str(out)]) == 0
    assert [e["env_seed"] for e in json.loads(out.read_text())["episodes"]] == [7, 8]
