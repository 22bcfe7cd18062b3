import json

import torch
import train_fakes

from incom import bench
from incom.cli import main as cli_main
from incom.policies import make_policy
from incom.train import make_optimizer

QUICK = ["--repeats", "1", "--warmup", "0", "--batch-size", "2", "--threads", "1"]


def run(tmp_path, *extra):
    out = tmp_path / "train_step.json"
    assert cli_main(["bench", "train-step", *QUICK, "--json", str(out), *extra]) == 0
    return json.loads(out.read_text())


def check_modules(result, policy_name):
    policy = make_policy(policy_name, result["preset"])
    with_params = [name for name, child in policy.named_children() if any(True for _ in child.parameters())]
    assert with_params and set(with_params) <= set(result["modules"])
    for name in with_params:
        m = result["modules"][name]
        assert m["forward_ms"] > 0 and m["backward_ms"] > 0 and m["params_m"] > 0, (name, m)
    assert result["samples_per_s"] > 0


def test_incom_tiny(tmp_path, capsys):
    result = run(tmp_path)
    assert result["policy"] == "incom" and result["preset"] == "tiny" and result["threads"] == 1
    assert {"vision", "points", "fusion", "idppm", "head"} <= set(result["modules"])
    check_modules(result, "incom")
    assert result["loader_ms"] == 0 and result["torch"] == torch.__version__ and result["point_plan"]
    assert len(result["load_average_start"]) == 3 and result["machine"]["cpu_count"] >= 1
    for key in ("forward_ms", "backward_ms", "optimizer_ms"):
        assert result[key] > 0 and result["profiled_step"][key] > 0
    assert "samples/s" in capsys.readouterr().out


def test_another_policy_and_set(tmp_path):
    result = run(tmp_path, "--policy", "act", "--set", "n_encoder_layers=1")
    assert result["policy"] == "act" and result["set"] == ["n_encoder_layers=1"]
    check_modules(result, "act")


def test_data_loader(tmp_path, monkeypatch):
    train_fakes.install(monkeypatch)
    demos = train_fakes.write_demo_dir(tmp_path / "demos", n=8)
    result = run(tmp_path, "--policy", "test_mlp", "--data", str(demos))
    assert result["data"] == str(demos) and result["loader_ms"] > 0
    check_modules(result, "test_mlp")
    calls = []
    import incom.data
    ds = incom.data.make_dataset([demos], make_policy("test_mlp", "tiny").config)
    get = type(ds).__getitem__
    monkeypatch.setattr(type(ds), "__getitem__", lambda self, i: calls.append(i) or get(self, i))
    result = run(tmp_path, "--policy", "test_mlp", "--data", str(demos), "--after-epoch")
    assert result["after_epoch"] and len(calls) >= len(ds) // 2 * 2 + 2  # untimed epoch, then the timed step


def test_batches_carry_the_plan_incom_train_gives_them_unless_told_not_to():
    from types import SimpleNamespace

    from incom.model.point_plan import PLAN_KEYS, batch_plan
    policy = make_policy("incom", "tiny")
    planned, plain = (next(bench._batches(policy, None, SimpleNamespace(batch_size=3, point_plan=flag)))[0]
                      for flag in (True, False))
    assert batch_plan(plain) is None and set(batch_plan(planned)) == set(PLAN_KEYS)
    direct = policy.config.batch_spec().sample_plan.plan(plain["point_cloud"], plain["point_mask"])
    assert all(torch.equal(planned[k], direct[k]) for k in PLAN_KEYS)


def test_profiled_step_keeps_numerics():
    torch.set_num_threads(1)  # as the runs above (--threads 1): quick on a loaded 2-core machine

    def trained(profiled: bool):
        torch.manual_seed(0)
        policy = make_policy("incom", "tiny")
        policy.set_normalization(bench._plausible_stats(policy.config))
        optimizer = make_optimizer(policy.parameters(), lr=1e-4)
        batch = bench.observation(policy, "cpu", 2, with_targets=True)
        torch.manual_seed(1)  # the flow noise and time
        step = bench._profiled_step if profiled else bench._train_step
        step(policy.train(), optimizer, batch)
        return policy.state_dict()

    plain, profiled = trained(False), trained(True)
    for key, value in plain.items():
        assert torch.equal(value, profiled[key]), key


def test_compiled_run_times_the_step_without_a_module_profile(tmp_path, capsys):
    result = run(tmp_path, "--policy", "mlp", "--compile", "net")
    assert result["compile"] == ["net"] and result["modules"] is None and result["samples_per_s"] > 0
    assert "no per-module profile" in capsys.readouterr().out


def test_compile_wraps_the_named_submodules_in_place():
    policy = make_policy("incom", "tiny")
    bench.compile_submodules(policy, ["head.net", "vision"])
    compiled = {n for n, m in policy.named_modules() if getattr(m, "_compiled_call_impl", None) is not None}
    assert compiled == {"head.net", "vision"}
