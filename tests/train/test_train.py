import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import train_fakes
from safetensors.torch import load_file

from incom import checkpoint as ck
from incom.cli import main as cli_main
from incom.train import ResumableBatchSampler, _ema_decay, _make_ema, build_scheduler

RUNNER = Path(__file__).parent / "train_runner.py"
TINY = ["--policy", "test_mlp", "--preset", "tiny", "--batch-size", "4", "--num-workers", "0"]


@pytest.fixture
def fakes(monkeypatch):
    train_fakes.install(monkeypatch)
    torch.set_num_threads(1)


def _lr_at(sched, opt, step):
    for _ in range(step - sched.last_epoch):
        opt.step()
        sched.step()
    return sched.get_last_lr()[0]


def test_paper_schedule_values():
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1e-4)
    sched = build_scheduler(opt, 100_000, 1000)
    expect = {0: 0.0, 500: 5e-5, 1000: 1e-4, 50_500: 5e-5, 100_000: 0.0}
    for step, lr in expect.items():
        assert _lr_at(sched, opt, step) == pytest.approx(lr, abs=1e-10), step


def test_short_run_scales_warmup_to_ten_percent(capsys):
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    sched = build_scheduler(opt, 50, 1000)
    assert "warm-up 5" in capsys.readouterr().err
    assert _lr_at(sched, opt, 4) == pytest.approx(0.8)
    assert _lr_at(sched, opt, 5) == pytest.approx(1.0)


def test_sampler_epochs_are_permutations_and_resume_by_step():
    s = ResumableBatchSampler(10, 3, seed=7)
    epoch0 = [i for k in range(3) for i in s.batch_at(k)]
    assert len(set(epoch0)) == 9  # no repeats within an epoch, ragged tail dropped
    assert s.batch_at(3) != s.batch_at(0)  # a new epoch reshuffles
    it = iter(ResumableBatchSampler(10, 3, seed=7, start_step=5))
    assert next(it) == s.batch_at(5) and next(it) == s.batch_at(6)
    ranks = [ResumableBatchSampler(10, 4, 7, rank=r, world=2).batch_at(2) for r in range(2)]
    assert sorted(ranks[0] + ranks[1]) == sorted(ResumableBatchSampler(10, 4, 7).batch_at(2))
    with pytest.raises(ValueError, match="fewer than --batch-size"):
        ResumableBatchSampler(3, 4, 0)


def test_checkpoints_atomic_keep_last_and_latest(tmp_path, fakes):
    policy = train_fakes.MLPPolicy(train_fakes.MLPConfig())
    for step in (2, 4, 6):
        ck.save_checkpoint(tmp_path, step, policy, {"step": step}, keep=2)
    names = [p.name for p in ck.list_checkpoints(tmp_path)]
    assert names == ["step_0000004", "step_0000006"]
    (tmp_path / "checkpoints" / ".step_0000008.tmp-x").mkdir()  # an interrupted write is never picked
    assert ck.latest_checkpoint(tmp_path).name == "step_0000006"
    (tmp_path / "checkpoints" / "last").write_text("step_0000002\n")  # stale pointer falls back to newest
    assert ck.latest_checkpoint(tmp_path).name == "step_0000006"
    assert ck.latest_policy_dir(tmp_path) == tmp_path / "checkpoints" / "step_0000006" / "policy"
    assert ck.latest_policy_dir(tmp_path / "checkpoints" / "step_0000004").parent.name == "step_0000004"
    assert ck.load_trainer_state(ck.latest_checkpoint(tmp_path))["step"] == 6
    with pytest.raises(ValueError, match="neither a saved policy"):
        ck.latest_policy_dir(tmp_path / "nothing")


def test_rng_state_roundtrip():
    state = ck.rng_state()
    a = (torch.rand(3), __import__("random").random(), __import__("numpy").random.rand())
    ck.set_rng_state(state)
    b = (torch.rand(3), __import__("random").random(), __import__("numpy").random.rand())
    assert torch.equal(a[0], b[0]) and a[1:] == b[1:]


def _tb_tags(run: Path) -> set[str]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    return set(acc.Tags()["scalars"])


def test_cli_train_then_eval_smoke(tmp_path, fakes):
    data = train_fakes.write_demo_dir(tmp_path / "demos")
    run = tmp_path / "run"
    assert cli_main(["train", "--data", str(data), "--out", str(run), "--steps", "20", "--save-every", "10",
                     "--log-every", "5", *TINY]) == 0
    ckpt = ck.latest_checkpoint(run)
    assert ckpt.name == "step_0000020" and (ckpt / "policy" / "model.safetensors").is_file()
    assert json.loads((run / "train_config.json").read_text())["args"]["steps"] == 20
    assert ({"loss/total", "loss/flow", "loss/scale", "lr", "scale/w_S", "scale/w_M", "scale/w_D"}
            <= _tb_tags(run))
    assert cli_main(["eval", "--run", str(run), "--task", "fake_reach", "--episodes", "1", "--seeds", "0",
                     "--max-steps", "5"]) == 0
    result = json.loads((run / "eval" / "fake_reach.json").read_text())
    assert result["episodes"][0]["steps"] == 5 and result["policy"] == "test_mlp"  # --max-steps: to the end
    table = (run / "eval" / "fake_reach.md").read_text()
    assert table.count("| fake_reach | test_mlp | success once |") == table.count("| success at end |") == 1
    with pytest.raises(ValueError, match="already has checkpoints"):
        cli_main(["--debug", "train", "--data", str(data), "--out", str(run), "--steps", "20", *TINY])
    with pytest.raises(ValueError, match="lr=0.0001 but the command gives 0.5"):
        cli_main(["--debug", "train", "--out", str(run), "--steps", "30", "--resume", "--lr", "0.5", *TINY])


def test_multitask_folders_pool_stats(tmp_path, fakes):
    dirs = [train_fakes.write_demo_dir(tmp_path / f"task{i}", n=8 + 8 * i, seed=i) for i in range(2)]
    run = tmp_path / "run"
    cli_main(["train", "--data", *map(str, dirs), "--out", str(run), "--steps", "3", *TINY])
    cfg = train_fakes.MLPConfig()
    pooled = torch.cat([train_fakes.SyntheticDemos(d, cfg).items["proprio"] for d in dirs]).mean(0)
    saved = load_file(str(ck.latest_policy_dir(run) / "model.safetensors"))
    assert torch.allclose(saved["normalizer.proprio_mean"], pooled, atol=1e-5)


def test_ema_decay_warms_up_like_diffusion_policy():
    # diffusion_policy's EMAModel.get_decay(k) with update_after_step=0, inv_gamma=1, power=0.75.
    expect = [0.0, 0.0, 1 - 2 ** -0.75, 1 - 3 ** -0.75]
    assert [_ema_decay(k, 0.9999) for k in range(4)] == pytest.approx(expect)
    assert _ema_decay(10_000, 0.9999) == pytest.approx(1 - 10_000 ** -0.75)
    assert _ema_decay(10_000, 0.9) == 0.9  # capped at --ema


def _ema_after(values: list[float], decay: float = 0.9, ema=None):
    live = torch.nn.Linear(1, 1, bias=False)
    ema = ema if ema is not None else _make_ema(live, decay)
    for v in values:
        live.weight.data.fill_(v)
        ema.update_parameters(live)
    return ema


def _ema_weight(values: list[float]) -> float:
    return _ema_after(values).module.weight.detach().item()


def test_ema_follows_live_weights_early_and_averages_late():
    assert _ema_weight([5.0, 7.0]) == 7.0  # decay 0 for the first two updates
    assert _ema_weight([5.0, 7.0, 9.0]) == pytest.approx(7 + 2 * 2 ** -0.75)  # decay 1 - 2^-0.75
    assert _ema_weight([0.0] * 200 + [1.0]) == pytest.approx(0.1)  # warm-up over: constant decay 0.9


def test_ema_warmup_resumes_from_trainer_state(tmp_path):
    values = [float(v) for v in range(1, 9)]
    straight = _ema_after(values)
    ck.save_trainer_state({"ema": _ema_after(values[:3]).state_dict()}, tmp_path / ck.STATE_FILE)
    resumed = _make_ema(torch.nn.Linear(1, 1, bias=False), 0.9)
    resumed.load_state_dict(ck.load_trainer_state(tmp_path)["ema"])
    assert int(resumed.n_averaged) == 3  # the warm-up step count travels with the EMA state
    assert torch.equal(_ema_after(values[3:], ema=resumed).module.weight, straight.module.weight)


def _train(out: Path, data: Path, *extra: str, wait: bool = True):
    env = dict(os.environ, OMP_NUM_THREADS="1", CUDA_VISIBLE_DEVICES="")
    cmd = [sys.executable, str(RUNNER), "train", "--data", str(data), "--out", str(out), "--steps", "12",
           "--save-every", "4", "--ema", "0.9", *TINY, *extra]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if wait:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    return proc


def _weights(run: Path) -> tuple[dict, dict]:
    ckpt = ck.latest_checkpoint(run)
    return load_file(str(ckpt / "policy" / "model.safetensors")), ck.load_trainer_state(ckpt)["model"]


def test_sigkill_then_resume_matches_uninterrupted_run(tmp_path, fakes):
    data = train_fakes.write_demo_dir(tmp_path / "demos", n=20)
    straight = tmp_path / "straight"
    ref = _train(straight, data, wait=False)
    killed = tmp_path / "killed"
    # Slow steps leave time to kill between the step-8 checkpoint and the end.
    proc = _train(killed, data, "--set", "sleep_s=0.25", wait=False)
    deadline = time.time() + 300  # generous: interpreter start-up is slow on a loaded 2-core box
    # Wait until `last` names step 8: its dir appears just before `last` is rewritten, and a kill in between
    # is a (correct) resume from step 4, not the case this test checks.
    while getattr(ck.latest_checkpoint(killed), "name", None) != "step_0000008":
        assert proc.poll() is None and time.time() < deadline, "run ended before the step-8 checkpoint"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ck.latest_checkpoint(killed).name == "step_0000008"
    # Resuming in-process saves an interpreter start-up; the killed run was its own process.
    assert cli_main(["train", "--data", str(data), "--out", str(killed), "--steps", "12", "--save-every", "4",
                     "--ema", "0.9", "--set", "sleep_s=0.25", "--resume", *TINY]) == 0
    ref.communicate(timeout=300)
    assert ck.latest_checkpoint(killed).name == ck.latest_checkpoint(straight).name == "step_0000012"
    (ema_a, raw_a), (ema_b, raw_b) = _weights(straight), _weights(killed)
    for key in raw_a:
        assert torch.equal(raw_a[key], raw_b[key]), key
    for key in ema_a:
        assert torch.equal(ema_a[key], ema_b[key]), key
    assert not torch.equal(ema_a["net.0.weight"], raw_a["net.0.weight"])  # EMA really is a different average
    assert int(ck.load_trainer_state(ck.latest_checkpoint(killed))["ema"]["n_averaged"]) == 12


def test_policy_takes_proprio_size_from_data_and_rejects_wrong_action_size():
    import argparse
    from types import SimpleNamespace

    from incom.policies import make_policy
    from incom.train import _match_dataset

    acc = SimpleNamespace(print=lambda *a: None)
    args = argparse.Namespace(policy="act", preset="tiny", set=[])
    policy = make_policy("act", "tiny")
    matched = _match_dataset(policy, SimpleNamespace(action_dim=13, proprio_dim=5), args, acc)
    assert matched.config.proprio_dim == 5
    with pytest.raises(ValueError, match="layout"):
        _match_dataset(policy, SimpleNamespace(action_dim=16, proprio_dim=5), args, acc)
