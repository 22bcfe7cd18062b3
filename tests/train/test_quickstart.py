"""The quick start is the public commands in order, with its CPU-budget choices; a failing stage stops it."""

import argparse
import json
from pathlib import Path

import pytest

import incom.quickstart as qs


def run(out: Path, argv=()):
    parser = argparse.ArgumentParser()
    qs.add_arguments(parser)
    return qs.main(parser.parse_args(["--out", str(out), *argv]))


def test_stages_flags_resume_and_summary(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_cli(argv):
        calls.append(argv)
        if argv[0] == "eval":
            out = Path(argv[argv.index("--out") + 1])
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps({"mean": 0.25}))
        return 0

    monkeypatch.setattr(qs, "cli", fake_cli)
    assert run(tmp_path) == 0
    assert [c[0] for c in calls] == ["collect", "train", "eval", "plot"]
    collect, train, evaluate = calls[:3]
    assert collect[collect.index("--perturb") + 1] == "0.0" and collect[collect.index("--hold") + 1] == "0"
    assert collect[collect.index("--episodes") + 1] == "30" and "--set" not in train
    assert not any("flow_temperature" in a for a in train) and "--resume" not in train  # the preset's
    assert evaluate[evaluate.index("--episodes") + 1] == "20"
    assert "success 25% over 20 episodes" in capsys.readouterr().out
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)  # an interrupted run is resumed, not restarted
    calls.clear()
    assert run(tmp_path, ["--steps", "10"]) == 0 and "--resume" in calls[1]
    calls.clear()
    assert run(tmp_path, ["--set", "intent_token=false", "--set", "global_cond=true"]) == 0
    assert calls[1][-5:-1] == ["--set", "intent_token=false", "--set", "global_cond=true"]  # then --resume
    calls.clear()
    assert run(tmp_path, ["--flow-temperature", "0"]) == 0 and "flow_temperature=0.0" in calls[1]
    calls.clear()
    assert run(tmp_path, ["--task", "pick"]) == 0 and calls[0][calls[0].index("--hold") + 1] == "30"
    assert calls[0][calls[0].index("--episodes") + 1] == "50"
    assert sets_of(calls[1]) == list(qs.TASK_SETS["pick"])  # pick's recipe
    calls.clear()
    assert run(tmp_path, ["--task", "pick", "--demos", "3", "--set", "keypoint_stages=1"]) == 0
    assert calls[0][calls[0].index("--episodes") + 1] == "3"
    assert sets_of(calls[1]) == [*qs.TASK_SETS["pick"], "keypoint_stages=1"]  # yours come last: they win


def sets_of(argv: list[str]) -> list[str]:
    return [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]


def test_failing_stage_is_named(tmp_path, monkeypatch):
    monkeypatch.setattr(qs, "cli", lambda argv: 3 if argv[0] == "train" else 0)
    with pytest.raises(SystemExit, match="stage 'train' failed"):
        run(tmp_path)
