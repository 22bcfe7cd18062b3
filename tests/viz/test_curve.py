"""``incom plot learning-curve`` on fake runs of real tiny InCoM checkpoints, a synthetic h5 held-out folder
and fake ``incom eval`` result JSONs."""

import importlib.util
import json
import math
import re
import shutil
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch

import incom.heldout
from incom import cli, curve
from incom.checkpoint import POLICY_DIR, save_checkpoint
from incom.data import make_dataset
from incom.policies.base import Policy, policy_class

# The h5 writer lives in the data tests' conftest; load it under its own name (``conftest`` is ambiguous).
_spec = importlib.util.spec_from_file_location("data_synth",
                                               Path(__file__).parents[1] / "data" / "conftest.py")
data_synth = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(data_synth)

STEPS, BATCH = (2, 5), 4


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """Held-out folder and runs ``a``, ``b`` (batch 4) with checkpoints at steps 2, 5 of different weights."""
    root = tmp_path_factory.mktemp("curve")
    heldout = root / "heldout"
    heldout.mkdir()
    data_synth.write_demo_h5(heldout / "demos.h5", lengths=(6, 9))
    torch.manual_seed(0)
    config = policy_class("incom").preset_config("tiny")
    data = make_dataset([heldout], config)
    policy = policy_class("incom").from_preset("tiny", proprio_dim=data.proprio_dim)
    policy.set_normalization(data.stats())
    for name in ("a", "b"):
        run = root / name
        run.mkdir()
        (run / "train_config.json").write_text(json.dumps({"args": {"batch_size": BATCH, "seed": 0}}))
        for step in STEPS:
            with torch.no_grad():  # each checkpoint a different policy, as training would leave it
                for p in policy.parameters():
                    p.add_(0.05 * torch.randn_like(p))
            save_checkpoint(run, step, policy, {"step": step}, keep=len(STEPS))
    return root


@pytest.fixture
def tree(template, tmp_path):
    """A fresh copy per test: the tool writes its cache into the run folders."""
    return Path(shutil.copytree(template, tmp_path / "t"))


def _curves(tree, *names):
    return {"incom": [tree / n for n in names]}


def test_cli_json_png_and_figures(tree, tmp_path):
    out, js = tmp_path / "plots" / "lc.png", tmp_path / "lc.json"
    assert cli.main(["plot", "learning-curve", "--curve", f"incom={tree / 'a'},{tree / 'b'}", "--curve",
                     f"solo={tree / 'b'}", "--heldout", str(tree / "heldout"), "--samples", "4",
                     "--device", "cpu", "--out", str(out), "--json", str(js)]) == 0
    img = plt.imread(out)
    assert img.ndim == 3 and img[..., :3].std() > 0.01
    result = json.loads(js.read_text())
    assert result["samples"] == 4 and result["task"] is None and result["heldout"] == str(tree / "heldout")
    runs = result["curves"]["incom"]["runs"]
    assert [r["run"] for r in runs] == [str(tree / "a"), str(tree / "b")]
    assert all(r["evals"] == [] for r in runs) and result["curves"]["incom"]["success"] == []
    for run in runs:
        assert [(c["step"], c["samples_seen"]) for c in run["checkpoints"]] == [(s, s * BATCH) for s in STEPS]
        assert all(math.isfinite(c[k]) for c in run["checkpoints"] for k in ("mse", "mse_base", "mse_arm"))
    assert runs[0]["checkpoints"][0]["mse"] != runs[0]["checkpoints"][1]["mse"]

    policy = Policy.load(tree / "a" / "checkpoints" / "step_0000002" / POLICY_DIR)
    direct = incom.heldout.heldout_error(policy, make_dataset([tree / "heldout"], policy.config), samples=4)
    assert runs[0]["checkpoints"][0]["mse"] == pytest.approx(direct["mse"], rel=1e-6)

    mean = result["curves"]["incom"]["mean"]
    assert [m["samples_seen"] for m in mean] == [s * BATCH for s in STEPS] and mean[0]["runs"] == 2
    both = np.array([runs[0]["checkpoints"][1]["mse"], runs[1]["checkpoints"][1]["mse"]])
    assert mean[1]["mse"] == pytest.approx({"mean": both.mean(), "std": both.std(), "min": both.min(),
                                            "max": both.max()})
    assert result["curves"]["solo"]["runs"] == runs[1:]  # run b measured once, then read from its cache
    cache = json.loads((tree / "b" / "curve" / "step_0000005.json").read_text())
    assert cache["heldout"]["settings"] == {"data": str((tree / "heldout").resolve()), "samples": 4}


def test_cache_reused_then_redone_when_samples_change(tree, monkeypatch):
    first = curve.learning_curves(_curves(tree, "a"), tree / "heldout", samples=4, device="cpu")

    def refuse(*a, **k):
        raise AssertionError("heldout_error called although the cache holds the figures")

    monkeypatch.setattr(incom.heldout, "heldout_error", refuse)
    assert curve.learning_curves(_curves(tree, "a"), tree / "heldout", samples=4, device="cpu") == first

    calls = []
    monkeypatch.setattr(incom.heldout, "heldout_error", lambda policy, data, samples: calls.append(samples) or
                        {"mse": 1.0, "mse_base": 2.0, "mse_arm": 3.0, "valid_steps": 7})
    third = curve.learning_curves(_curves(tree, "a"), tree / "heldout", samples=3, device="cpu")
    assert calls == [3, 3] and third["samples"] == 3
    assert [c["mse"] for c in third["curves"]["incom"]["runs"][0]["checkpoints"]] == [1.0, 1.0]


def _eval_json(run: Path, name: str, step: int, successes: int, *, episodes: int = 20, seed: int = 1,
               overrides=None, task: str = "close") -> Path:
    """An ``incom eval`` result of the run's checkpoint ``step``: the first ``successes`` episodes succeed."""
    eps = [{"seed": seed, "episode": i, "env_seed": seed * 100000 + i, "success": i < successes}
           for i in range(episodes)]
    path = run / "eval" / name
    path.parent.mkdir(exist_ok=True)
    policy_dir = run / "checkpoints" / f"step_{step:07d}" / POLICY_DIR
    path.write_text(json.dumps({"task": task, "policy": "incom", "overrides": overrides or {},
                                "episodes": eps, "policy_dir": str(policy_dir)}))
    return path


def test_success_from_eval_jsons(tree, tmp_path):
    _eval_json(tree / "a", "close_seed1.json", 5, 3)
    _eval_json(tree / "a", "close_seed2.json", 5, 1, seed=2)  # another evaluation seed of the same checkpoint
    _eval_json(tree / "a", "early.json", 2, 0)
    _eval_json(tree / "b", "close_seed1.json", 5, 6)
    out = tmp_path / "lc.png"
    assert cli.main(["plot", "learning-curve", "--curve", f"incom={tree / 'a'},{tree / 'b'}", "--heldout",
                     str(tree / "heldout"), "--samples", "2", "--device", "cpu", "--out", str(out)]) == 0
    result = json.loads(out.with_suffix(".json").read_text())
    assert result["task"] == "close" and result["evals"] == curve.EVALS
    a = result["curves"]["incom"]["runs"][0]["evals"]
    assert [(p["step"], p["samples_seen"], p["successes"], p["episodes"], p["eval_seeds"]) for p in a] == [
        (2, 2 * BATCH, 0, 20, [1]), (5, 5 * BATCH, 4, 40, [1, 2])]
    pooled = result["curves"]["incom"]["success"]
    assert [(p["samples_seen"], p["runs"], p["successes"], p["episodes"]) for p in pooled] == [
        (2 * BATCH, 1, 0, 20), (5 * BATCH, 2, 10, 60)]
    assert pooled[1]["rate"] == pytest.approx(10 / 60)
    assert (pooled[1]["lo"], pooled[1]["hi"]) == pytest.approx(curve.wilson(10, 60))
    assert len(result["curves"]["incom"]["mean"]) == len(STEPS)  # MSE at every checkpoint all the same
    assert plt.imread(out).shape[1] > 1.5 * plt.imread(out).shape[0]  # two panels side by side

    only = curve.learning_curves(_curves(tree, "a"), tree / "heldout", samples=2,
                                 evals="eval/close_seed1.json", device="cpu")
    assert [(p["step"], p["successes"]) for p in only["curves"]["incom"]["runs"][0]["evals"]] == [(5, 3)]


def test_wilson_interval():
    lo, hi = curve.wilson(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.05 / 1.05)  # not zero-width at 0/n
    assert curve.wilson(20, 20) == pytest.approx((1 - hi, 1.0))
    lo, hi = curve.wilson(5000, 10000)
    assert (lo, hi) == pytest.approx((0.495, 0.505), abs=1e-4)  # large n: p ± sqrt(p (1 - p) / n)


def test_eval_jsons_that_cannot_be_pooled(tree):
    _eval_json(tree / "a", "t0.json", 5, 3)
    _eval_json(tree / "a", "t06.json", 5, 4, overrides={"flow_temperature": 0.6})
    with pytest.raises(ValueError, match="differ in task, execute or overrides"):
        curve.eval_points(tree / "a")
    assert curve.eval_points(tree / "a", "eval/t06.json")[0]["successes"] == 4
    _eval_json(tree / "a", "again.json", 2, 3)
    _eval_json(tree / "a", "again2.json", 2, 3)
    with pytest.raises(ValueError, match="repeat env seeds"):
        curve.eval_points(tree / "a", "eval/again*.json")
    _eval_json(tree / "b", "t0.json", 5, 1, task="pick")
    with pytest.raises(ValueError, match="several tasks"):
        curve.learning_curves({"x": [tree / "a", tree / "b"]}, tree / "heldout", evals="eval/t0.json")
    (tree / "b" / "eval" / "bad.json").write_text(json.dumps({"task": "close", "episodes": [],
                                                              "policy_dir": "x"}))
    with pytest.raises(ValueError, match=re.escape(f"{tree / 'b' / 'eval' / 'bad.json'}: not an `incom")):
        curve.eval_points(tree / "b", "eval/bad.json")
    path = _eval_json(tree / "b", "plain.json", 5, 1)
    path.write_text(path.read_text().replace("step_0000005/", ""))
    with pytest.raises(ValueError, match="is not a checkpoint's policy"):
        curve.eval_points(tree / "b", "eval/plain.json")


def test_bad_inputs_name_the_path(tree):
    empty = tree / "empty"
    (empty / "checkpoints").mkdir(parents=True)
    (empty / "train_config.json").write_text(json.dumps({"args": {"batch_size": 4}}))
    with pytest.raises(ValueError, match=re.escape(f"{empty}: no checkpoints")):
        curve.learning_curves({"x": [tree / "a", empty]}, tree / "heldout", samples=2)
    assert not (tree / "a" / "curve").exists()  # every run is checked before any is measured
    with pytest.raises(ValueError, match=re.escape(f"{tree / 'missing'}: no such held-out demo folder")):
        curve.learning_curves(_curves(tree, "a"), tree / "missing")
    with pytest.raises(ValueError, match=re.escape(f"{tree / 'nope' / 'train_config.json'}: no such file")):
        curve.learning_curves({"x": [tree / "nope"]}, tree / "heldout")
    (empty / "train_config.json").write_text(json.dumps({"args": {}}))
    with pytest.raises(ValueError, match="cannot read args.batch_size"):
        curve.batch_size(empty)
    for spec in ("runs/a", "=runs/a", "incom="):
        with pytest.raises(ValueError, match="expected LABEL=RUN"):
            curve.parse_curve(spec)
    with pytest.raises(ValueError, match="label 'x' given twice"):
        cli.main(["--debug", "plot", "learning-curve", "--curve", "x=a", "--curve", "x=b", "--heldout", "h"])
