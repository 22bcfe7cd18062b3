"""benchmarks/tables.py with a fake ``incom`` (no simulator, no training): each run writes its cell JSON, a
second invocation skips it, another config is an error unless --redo, tables.md and the success plot are built
from the cells alone."""

import json
import re
from collections import Counter

import matplotlib.pyplot as plt
import pytest
from benchmark_script import load

from incom import cli, viz
from incom.config import to_dict
from incom.envs import EXPERT_VERSION
from incom.policies.incom import PRESETS, InComPolicy

tables = load("tables")

SUCCESSES = {1: 6, 2: 3}  # the fake evaluation's successes once per training seed (at the end: one fewer)


def _flag(cmd: list[str], name: str) -> str:
    return cmd[cmd.index(name) + 1]


def _fake_eval(cmd: list[str]) -> dict:
    """An `incom eval` result: the first SUCCESSES[training seed] episodes succeed; records carry actions."""
    seed, ev = int(re.search(r"_s(\d+)_", _flag(cmd, "--run"))[1]), int(_flag(cmd, "--seeds"))
    episodes = []
    for i in range(int(_flag(cmd, "--episodes"))):
        once, end = i < SUCCESSES[seed], i < SUCCESSES[seed] - 1
        episodes.append({"seed": ev, "episode": i, "env_seed": ev * 100_000 + i, "success": once,
                         "success_once": once, "success_at_end": end, "actions": [[0.0] * 13] * 3,
                         "success_step": 40 + i if once else None,
                         "failure": None if end else "lost:not_static" if once else "never_near",
                         "outcome": {"closest_tcp_obj_dist": 0.2, "timed_out": not end}})
    failures = Counter(e["failure"] for e in episodes if e["failure"])
    return {"task": _flag(cmd, "--task"), "mean": SUCCESSES[seed] / len(episodes), "std": 0.0,
            "failures": dict(failures.most_common()), "episodes": episodes}


@pytest.fixture
def calls(monkeypatch):
    """tables.run replaced: collect writes empty demo files, train nothing, eval a result JSON; the stages run
    are recorded."""
    stages = []

    def run(cmd, log=None, threads=None):
        stage, out = cmd[3], tables.ROOT / _flag(cmd, "--out")  # cmd: python -m incom STAGE ...
        stages.append(stage)
        if stage == "collect":
            out.mkdir(parents=True, exist_ok=True)
            for i in range(int(_flag(cmd, "--episodes"))):
                (out / f"HabLiteClose-v0_seed{1000 + i:06d}.h5").touch()
        elif stage == "eval":
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(_fake_eval(cmd)))
    monkeypatch.setattr(tables, "run", run)
    return stages


def _no_runs(monkeypatch):
    def run(cmd, log=None, threads=None):
        raise AssertionError(f"ran {cmd}")
    monkeypatch.setattr(tables, "run", run)


def _main(tmp_path, *args) -> int:
    """tables.py on one task (close), every path in tmp_path."""
    return tables.main(["--work", str(tmp_path / "work"), "--cells-dir", str(tmp_path / "cells"),
                        "--out", str(tmp_path / "out"), "--tables", "1", "--tasks", "close", *args])


def _cell(tmp_path, name="incom_s1") -> dict:
    return json.loads((tmp_path / "cells" / "close" / f"{name}.json").read_text())


def test_a_cell_json_holds_its_run(tmp_path, calls):
    assert _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8") == 0
    assert calls == ["collect", "train", "eval"]
    cell = _cell(tmp_path)
    assert (cell["table"], cell["row"], cell["task"], cell["train_seed"]) == ("1", "InCoM", "close", 1)
    assert cell["config_key"] == tables.config_key(cell["config"])
    preset = json.loads(json.dumps(to_dict(InComPolicy.preset_config("tiny"))))
    assert cell["config"].pop("model") == preset
    assert cell["config"] == {
        "policy": "incom", "overrides": [],
        "train": {"preset": "tiny", "steps": 8, "batch_size": 16, "lr": 3e-4, "warmup": 100},
        "demos": {"task": "close", "n": 30, "first_seed": 1000, "hold": 0, "expert": EXPERT_VERSION},
        "eval": {"task": "close", "seed": 1, "episodes": 20, "execute": 4}}
    train, ev = cell["train"], cell["eval"]
    assert all(x in train["command"] for x in (" train ", "--seed 1", "--steps 8", "--threads 1"))
    assert train["demo_seeds"] == list(range(1000, 1030)) and train["demos"].endswith("demos/close")
    assert train["threads"] == 1 and not train["resumed"] and train["seconds"] >= 0
    assert train["seconds_of"] == "sitting"  # the fake run wrote no checkpoint to tell its own
    assert " eval " in ev["command"] and "--seeds 1" in ev["command"] and "--episodes 20" in ev["command"]
    assert ev["env_seeds"] == [100_000, 100_019] and ev["seconds"] >= 0
    assert set(cell["commit"]) == {"hash", "dirty"} and cell["commit"]["hash"]
    assert set(cell["machine"]) == {"node", "cores", "cpu", "gpus"} and cell["machine"]["cores"] >= 1
    assert cell["success_once"] == {"successes": 6, "episodes": 20}
    assert cell["success_at_end"] == {"successes": 5, "episodes": 20}
    assert cell["failures"] == {"never_near": 14, "lost:not_static": 1}
    assert len(cell["episodes"]) == 20 and set(cell["episodes"][0]) == set(tables.EPISODE_KEYS)  # no actions
    assert [e["success_step"] for e in cell["episodes"][:7]] == [40, 41, 42, 43, 44, 45, None]
    assert [p.name for p in (tmp_path / "cells").rglob("*") if p.is_file()] == ["incom_s1.json"]  # no .tmp
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["tables.md"]  # run outputs stay under --work
    assert list((tmp_path / "work" / "close").glob("incom_s1_*/run"))


def test_a_resumed_cell_reports_its_runs_own_training_seconds(tmp_path, calls, monkeypatch):
    cell, a = tables.Cell("1", "InCoM", "close", 1), tables.parse_args(["--steps", "8"])
    work = tmp_path / "work" / "close" / f"incom_s1_{tables.config_key(tables.config(cell, a))}"
    (work / "run" / "checkpoints").mkdir(parents=True)  # as a killed run leaves it
    monkeypatch.setattr(tables, "own_seconds", lambda run_dir: 1234.56 if run_dir == work / "run" else None)
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8")
    train = _cell(tmp_path)["train"]
    assert "--resume" in train["command"] and train["resumed"]
    assert (train["seconds"], train["seconds_of"]) == (1234.6, "run")
    md = (tmp_path / "out" / "tables.md").read_text()
    assert "| InCoM | close | 1 of 1 | 20.6 | median 20.0 cm (min 20.0) |" in md  # no *


def test_a_finished_cell_is_skipped(tmp_path, calls, monkeypatch, capsys):
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "1")
    before = _cell(tmp_path)
    _no_runs(monkeypatch)
    assert _main(tmp_path, "--only", "InCoM", "--train-seeds", "1") == 0
    assert re.search(r"skip .*close/incom_s1\.json: done with this config", capsys.readouterr().out)
    assert _cell(tmp_path) == before


def test_another_config_is_an_error_unless_redo(tmp_path, calls, monkeypatch):
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8")
    with pytest.raises(SystemExit, match=r"incom_s1\.json \(train\.steps 8, now 16\).*Delete them.*--redo"):
        _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "16")
    monkeypatch.setitem(tables.METHODS, ("1", "InCoM"), ("incom", ["fusion=qformer"]))
    with pytest.raises(SystemExit, match=r"overrides \[\], now \['fusion=qformer'\]"):
        _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8", "--render")
    assert calls == ["collect", "train", "eval"]  # the errors come before anything runs


def test_a_changed_preset_is_another_config(tmp_path, calls, monkeypatch):
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8")
    monkeypatch.setitem(PRESETS["tiny"], "flow_samples", 3)
    with pytest.raises(SystemExit, match=r"incom_s1\.json \(model\.flow_samples 2, now 3\)"):
        _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8", "--render")


def test_redo_runs_another_configs_cell_again(tmp_path, calls):
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8")
    old = _cell(tmp_path)["config_key"]
    assert _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "16", "--redo") == 0
    cell = _cell(tmp_path)
    assert calls == ["collect", "train", "eval"] * 2
    assert cell["config"]["train"]["steps"] == 16 and cell["config_key"] != old
    assert "--resume" not in cell["train"]["command"]  # a new config trains in a run dir of its own
    assert len(list((tmp_path / "work" / "close").glob("incom_s1_*"))) == 2


def test_tables_md_from_cells_pooled_over_seeds(tmp_path, calls, monkeypatch):
    assert _main(tmp_path, "--only", "InCoM") == 0  # training seeds 1 and 2
    md = (tmp_path / "out" / "tables.md").read_text()
    assert md.startswith("<!-- command: python benchmarks/tables.py --work ")
    assert "holds its own commands, commit and machine" in md
    assert "| InCoM | 9/40 ±2.6 (22.5 %) · end 7/40 | 22.5 |" in md  # √(40·0.225·0.775) = 2.6 successes
    assert "| MLP (floor) | not run | - |" in md
    failures = "`never_near` 31, `lost:not_static` 2"
    assert f"| InCoM | close | 2 of 2 | 0.0 | median 20.0 cm (min 20.0) | {failures} |" in md
    (tmp_path / "cells" / "close" / "incom_s2.json").unlink()
    _no_runs(monkeypatch)
    assert _main(tmp_path, "--render") == 0  # from the cells alone
    md = (tmp_path / "out" / "tables.md").read_text()
    assert "| InCoM | 6/20 ±2.0 (30.0 %) · end 5/20 · 1 of 2 seeds | - |" in md
    assert "--render" not in md.splitlines()[0]  # the command that makes the cells


def test_render_without_cells(tmp_path, monkeypatch):
    _no_runs(monkeypatch)
    assert _main(tmp_path, "--render") == 0
    assert "No cell has been run yet" in (tmp_path / "out" / "tables.md").read_text()


def test_only_must_name_a_row(tmp_path, calls):
    with pytest.raises(SystemExit, match="--only nothing matches no row"):
        _main(tmp_path, "--only", "nothing")
    assert calls == []


def test_hold_per_task_enters_the_config(tmp_path, calls):
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--hold", "close=30", "pick=10")
    assert _cell(tmp_path)["config"]["demos"]["hold"] == 30
    with pytest.raises(SystemExit, match="TASK=STEPS"):
        _main(tmp_path, "--hold", "close=many")


def test_success_plot_reads_cells(tmp_path, calls):
    _main(tmp_path, "--only", "InCoM", "ACT")
    cells = tmp_path / "cells"
    rows = viz.success_rows([cells])
    assert [(r["method"], r["successes"], r["episodes"], r["seeds"]) for r in rows] == [("ACT", 9, 40, 2),
                                                                                     ("InCoM", 9, 40, 2)]
    assert rows[0]["mean"] == pytest.approx(0.225)
    assert rows[0]["std"] == pytest.approx((0.225 * 0.775 / 40) ** 0.5)  # binomial sd of the rate
    one = viz.success_rows([cells / "close" / "incom_s1.json"])
    assert (one[0]["successes"], one[0]["episodes"]) == (6, 20)
    assert viz.success_rows([cells], table="3") == []
    out = tmp_path / "s.png"
    assert cli.main(["plot", "success", "--results", str(cells), "--table", "1", "--out", str(out)]) == 0
    img = plt.imread(out)
    assert img.ndim == 3 and img[..., :3].std() > 0.01


def test_success_plot_will_not_pool_two_configs(tmp_path, calls):
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "1")
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "2", "--steps", "16")
    with pytest.raises(ValueError, match="InCoM on close: cells .* different configs"):
        viz.success_rows([tmp_path / "cells"])


def _drop_model_key(tmp_path, key: str) -> None:
    """Rewrite the cell as a run made before ``key`` existed would have written it (its key included)."""
    path = tmp_path / "cells" / "close" / "incom_s1.json"
    cell = json.loads(path.read_text())
    del cell["config"]["model"][key]
    cell["config_key"] = tables.config_key(cell["config"])
    path.write_text(json.dumps(cell))


def test_a_field_added_since_with_its_default_keeps_the_cell(tmp_path, calls, monkeypatch, capsys):
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8")
    _drop_model_key(tmp_path, "flow_time")  # today's preset leaves flow_time at its default
    _no_runs(monkeypatch)
    assert _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8") == 0
    assert "done with this config" in capsys.readouterr().out


def test_a_field_added_since_with_another_value_is_another_config(tmp_path, calls, monkeypatch):
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8")
    _drop_model_key(tmp_path, "flow_prediction")  # the tiny preset sets it off the class default
    with pytest.raises(SystemExit, match=r"model\.flow_prediction None, now 'sample'"):
        _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--steps", "8", "--render")


def test_perturb_per_task_collects_dart_demos_apart_and_enters_the_config(tmp_path, calls, monkeypatch):
    collects, run = [], tables.run

    def recording(cmd, *args, **kwargs):
        collects.extend([cmd] if cmd[3] == "collect" else [])
        return run(cmd, *args, **kwargs)
    monkeypatch.setattr(tables, "run", recording)
    _main(tmp_path, "--only", "InCoM", "--train-seeds", "1", "--perturb", "close=0.3", "pick=0.1")
    assert _cell(tmp_path)["config"]["demos"]["perturb"] == 0.3
    assert _flag(collects[0], "--perturb") == "0.3"
    assert _flag(collects[0], "--out").endswith("close_perturb0.3")
    assert "DART --perturb close 0.3" in (tmp_path / "out" / "tables.md").read_text()
    with pytest.raises(SystemExit, match="TASK=SCALE"):
        _main(tmp_path, "--perturb", "close=-1")


def test_without_perturb_a_committed_cells_demos_recipe_is_unchanged():
    committed = json.loads((tables.ROOT / "benchmarks/results/tables/close/incom_s1.json").read_text())
    a = tables.parse_args(["--tasks", "close"])
    assert tables.demos_config(a, "close") == committed["config"]["demos"]
    assert tables.demo_dir(a, "close").name == "close"
