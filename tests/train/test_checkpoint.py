"""Checkpoint verification and fallback, the pickle-free trainer state, cleaning what kills leave behind."""

import logging
import random
from pathlib import Path

import numpy as np
import pytest
import torch
import train_fakes

from incom import checkpoint as ck
from incom.cli import main as cli_main

TINY = ["--policy", "test_mlp", "--preset", "tiny", "--batch-size", "4", "--num-workers", "0"]


@pytest.fixture
def fakes(monkeypatch):
    train_fakes.install(monkeypatch)
    torch.set_num_threads(1)


@pytest.fixture
def policy(fakes):
    return train_fakes.MLPPolicy(train_fakes.MLPConfig())


def _state(step: int) -> dict:
    """A trainer state with what a real one holds: optimiser state (int keys, tuples), RNG states, tensors."""
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    return {"step": step, "optimizer": opt.state_dict(), "rng": [ck.rng_state()], "ema": None,
            "sampler": {"seed": 0, "n": 20, "batch_size": 4}}


def _run(tmp_path: Path, policy, steps=(4, 8), keep=3) -> Path:
    run = tmp_path / "run"
    for step in steps:
        ck.save_checkpoint(run, step, policy, _state(step), keep=keep)
    return run


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def _same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, torch.Tensor):
        return a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def test_trainer_state_roundtrips_exactly_without_pickle(tmp_path, policy):
    state = _state(4) | {"odd": {"__tuple__": (1.5, float("inf"), None)}}
    run = _run(tmp_path, policy, steps=())
    ck.save_checkpoint(run, 4, policy, state)
    ckpt = run / "checkpoints" / "step_0000004"
    assert not (ckpt / ck.LEGACY_STATE_FILE).exists()
    back = ck.load_trainer_state(ckpt)
    assert _same(back, state)  # int optimiser keys, betas tuple, numpy RNG array all come back as they were
    ck.set_rng_state(back["rng"][0])
    expect = (random.random(), np.random.rand(), torch.rand(2))
    ck.set_rng_state(state["rng"][0])
    assert (random.random(), np.random.rand()) == expect[:2] and torch.equal(torch.rand(2), expect[2])
    with pytest.raises(ValueError, match="no pickle-free form"):
        ck.save_trainer_state({"path": Path("x")}, tmp_path / "bad.safetensors")


class _Payload:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('ran')",)


def _make_legacy(ckpt: Path, state) -> None:
    """Turn a checkpoint into the pre-manifest layout: no manifest, ``trainer_state.pt`` from torch.save."""
    (ckpt / ck.MANIFEST_FILE).unlink()
    (ckpt / ck.STATE_FILE).unlink()
    torch.save(state, ckpt / ck.LEGACY_STATE_FILE)


def test_planted_pickle_payload_in_trainer_state_never_runs(tmp_path, policy, caplog):
    run = _run(tmp_path, policy)
    newest, marker = run / "checkpoints" / "step_0000008", tmp_path / "marker"
    _make_legacy(newest, {"step": 8, "rng": _Payload(marker)})
    with pytest.raises(ValueError, match=r"trainer_state\.pt with torch\.load\(weights_only=True\)"):
        ck.load_trainer_state(newest)
    ckpt, state = ck.resume_point(run)
    assert ckpt.name == "step_0000004" and state["step"] == 4
    assert "skipping checkpoint" in caplog.text and str(newest) in caplog.text
    assert not marker.exists()
    torch.load(newest / ck.LEGACY_STATE_FILE, weights_only=False)  # the full unpickler does run it
    assert marker.read_text() == "ran"


def test_legacy_checkpoint_without_manifest_still_resumes(tmp_path, policy):
    run = _run(tmp_path, policy)
    newest = run / "checkpoints" / "step_0000008"
    state = _state(8)
    _make_legacy(newest, state)
    ckpt, back = ck.resume_point(run)
    assert ckpt == newest and _same(back, state)
    weights = newest / "policy" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-10])  # legacy ones get a parse check only, which this fails
    assert ck.latest_checkpoint(run).name == "step_0000004"


@pytest.mark.parametrize("name", ["policy/model.safetensors", "trainer_state.safetensors",
                                  "policy/config.json"])
@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_corrupt_newest_falls_back_to_newest_intact(tmp_path, policy, caplog, name, damage):
    run = _run(tmp_path, policy)
    newest = run / "checkpoints" / "step_0000008"
    if damage == "flip":
        _flip_byte(newest / name)
    else:
        (newest / name).write_bytes((newest / name).read_bytes()[:-3])
    caplog.set_level(logging.WARNING, "incom.checkpoint")
    assert ck.latest_checkpoint(run).name == "step_0000004"
    assert str(newest / name) in caplog.text
    ckpt, state = ck.resume_point(run)
    assert ckpt.name == "step_0000004" and state["step"] == 4
    with pytest.raises(ValueError, match="manifest") as err:
        ck.verify_checkpoint(newest)
    assert str(newest / name) in str(err.value)
    serve_pick = ck.latest_policy_dir(run).parent.name
    if name.startswith("policy/"):
        assert serve_pick == "step_0000004"
        for explicit in (newest, newest / "policy"):  # named explicitly: an error, never a fallback
            with pytest.raises(ValueError, match=str(newest / name)):
                ck.latest_policy_dir(explicit)
    else:  # serving needs only policy/, which is intact
        assert serve_pick == "step_0000008" and ck.latest_policy_dir(newest) == newest / "policy"


def test_corrupt_manifest_and_no_intact_checkpoint(tmp_path, policy):
    run = _run(tmp_path, policy)
    (run / "checkpoints" / "step_0000008" / ck.MANIFEST_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="corrupt checkpoint manifest"):
        ck.verify_checkpoint(run / "checkpoints" / "step_0000008")
    _flip_byte(run / "checkpoints" / "step_0000004" / "policy" / "model.safetensors")
    assert ck.latest_checkpoint(run) is None
    with pytest.raises(ValueError, match="no intact checkpoint"):
        ck.resume_point(run)
    with pytest.raises(ValueError, match="has an intact policy"):
        ck.latest_policy_dir(run)
    assert ck.resume_point(tmp_path / "fresh") is None


def _leftovers(root: Path) -> list[Path]:
    """What kills mid-write and mid-prune leave: temp dirs, a temp ``last``, a half-deleted step dir."""
    made = [root / ".step_0000010.tmp-abc", root / ".step_0000002.del-1234", root / "step_0000003" / "policy"]
    for path in made:
        path.mkdir(parents=True)
        (path / "config.json").write_text("{}")
    (root / ".last.xyz").write_text("step_00")
    return [*made[:2], made[2].parent, root / ".last.xyz"]


def test_clean_removes_leftovers_and_keeps_last_and_protected(tmp_path, policy):
    run = _run(tmp_path, policy, steps=(4, 6, 8))
    root = run / "checkpoints"
    junk = _leftovers(root)
    (root / "last").write_text("step_0000004\n")
    ck.clean_checkpoints(run, keep=1, protect=root / "step_0000006")
    assert not any(p.exists() for p in junk)
    assert sorted(p.name for p in root.iterdir()) == ["last", "step_0000004", "step_0000006", "step_0000008"]
    ck.clean_checkpoints(run, keep=1)
    assert [p.name for p in ck.list_checkpoints(run)] == ["step_0000004", "step_0000008"]


def test_save_prunes_to_keep_and_cleans_leftovers(tmp_path, policy):
    run = _run(tmp_path, policy, steps=(4, 6, 8))
    root = run / "checkpoints"
    junk = _leftovers(root)
    ck.save_checkpoint(run, 8, policy, _state(8), keep=2)  # rewriting an existing step swaps it out first
    ck.save_checkpoint(run, 10, policy, _state(10), keep=2)
    assert not any(p.exists() for p in junk)
    assert sorted(p.name for p in root.iterdir()) == ["last", "step_0000008", "step_0000010"]
    assert ck.load_trainer_state(root / "step_0000008")["step"] == 8


def test_resume_skips_corrupt_newest_cleans_leftovers_and_accepts_data_slash(tmp_path, fakes, capsys, caplog):
    data = train_fakes.write_demo_dir(tmp_path / "demos", n=20)
    run = tmp_path / "run"
    common = ["--out", str(run), "--save-every", "2", "--keep", "2", *TINY]
    assert cli_main(["train", "--data", str(data), "--steps", "4", *common]) == 0
    root = run / "checkpoints"
    _flip_byte(root / "step_0000004" / "policy" / "model.safetensors")
    junk = _leftovers(root)
    capsys.readouterr()
    assert cli_main(["train", "--data", f"{data}/", "--steps", "6", "--resume", *common]) == 0
    assert f"resuming {root / 'step_0000002'} at step 2" in capsys.readouterr().out
    assert str(root / "step_0000004" / "policy" / "model.safetensors") in caplog.text
    assert not any(p.exists() for p in junk)
    assert [p.name for p in ck.list_checkpoints(run)] == ["step_0000004", "step_0000006"]
    ck.verify_checkpoint(root / "step_0000004")  # the corrupt one was rewritten by the resumed run


def test_train_seconds_add_up_over_a_resume(tmp_path, fakes):
    """The trainer state carries the loop's wall-clock over sittings, so a resumed run still says how long it
    trained (benchmarks/tables.py reads it); a checkpoint without it leaves the total unknown, not wrong."""
    data = train_fakes.write_demo_dir(tmp_path / "demos", n=20)
    run = tmp_path / "run"
    common = ["--data", str(data), "--out", str(run), "--save-every", "2", "--keep", "5", *TINY]
    assert cli_main(["train", "--steps", "4", *common]) == 0
    root = run / "checkpoints"
    first = [ck.load_trainer_state(root / f"step_000000{s}")["train_seconds"] for s in (2, 4)]
    assert 0 < first[0] < first[1]
    assert cli_main(["train", "--steps", "6", "--resume", *common]) == 0
    assert ck.load_trainer_state(root / "step_0000006")["train_seconds"] > first[1]
    state = ck.load_trainer_state(root / "step_0000006")
    del state["train_seconds"]  # as a checkpoint written before it was recorded
    ck.save_checkpoint(run, 6, train_fakes.MLPPolicy.load(root / "step_0000006" / "policy"), state, keep=5)
    assert cli_main(["train", "--steps", "8", "--resume", *common]) == 0
    assert ck.load_trainer_state(root / "step_0000008")["train_seconds"] is None
