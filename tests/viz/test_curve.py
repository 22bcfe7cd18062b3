"""``incom plot learning-curve`` on fake runs of real tiny InCoM checkpoints and a synthetic h5 held-out
folder."""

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

import incom.evaluate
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
    assert result["samples"] == 4 and result["eval"] is None and result["heldout"] == str(tree / "heldout")
    runs = result["curves"]["incom"]["runs"]
    assert [r["run"] for r in runs] == [str(tree / "a"), str(tree / "b")]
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


def test_success_with_fake_evaluate(tree, monkeypatch, tmp_path):
    calls = []

    def fake_evaluate(policy, task, **kw):
        calls.append((task, kw))
        return {"task": task, "mean": 0.25 * len(calls), "std": 0.0, "seeds": {str(kw["seeds"][0]): 0.25}}

    monkeypatch.setattr(incom.evaluate, "evaluate", fake_evaluate)
    out = tmp_path / "lc.png"
    assert cli.main(["plot", "learning-curve", "--curve", f"incom={tree / 'a'}", "--heldout",
                     str(tree / "heldout"), "--samples", "2", "--task", "close", "--episodes", "3", "--seed",
                     "7", "--device", "cpu", "--out", str(out)]) == 0
    assert len(calls) == 2 and calls[0][0] == "close"
    assert {k: calls[0][1][k] for k in ("seeds", "episodes", "execute")} == {"seeds": (7,), "episodes": 3,
                                                                             "execute": 4}
    assert calls[0][1]["policy_dir"] == tree / "a" / "checkpoints" / "step_0000002" / POLICY_DIR
    result = json.loads(out.with_suffix(".json").read_text())
    assert result["eval"] == {"task": "close", "episodes": 3, "seed": 7, "execute": 4}
    assert [c["success"] for c in result["curves"]["incom"]["runs"][0]["checkpoints"]] == [0.25, 0.5]
    assert result["curves"]["incom"]["mean"][1]["success"]["mean"] == 0.5
    assert plt.imread(out).shape[1] > 1.5 * plt.imread(out).shape[0]  # two panels side by side

    again = curve.learning_curves(_curves(tree, "a"), tree / "heldout", samples=2, task="close", episodes=3,
                                  seed=7, device="cpu")
    assert len(calls) == 2 and again["curves"] == result["curves"]
    curve.learning_curves(_curves(tree, "a"), tree / "heldout", samples=2, task="close", episodes=4, seed=7,
                          device="cpu")
    assert len(calls) == 4  # other eval settings: rolled out again (the held-out part stays cached)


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
