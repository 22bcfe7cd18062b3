"""Saved configs carry their format: old ones load with their old meaning or are refused, naming the file."""

import json
import re
from pathlib import Path

import pytest
import torch

import incom.config
from incom import checkpoint as ck
from incom.config import CONFIG_FORMAT, FORMAT_KEY, ConfigFormatError, FormatChange
from incom.policies.base import Policy
from incom.testing import small_policy

# Top-level InComConfig keys that dd7023e added (points.resample too), so a config saved before it has none.
ADDED_IN_DD7023E = ("token_positions", "image_shift", "flow_draws")


def _edit_config(policy_dir: Path, edit) -> Path:
    """Rewrite ``policy_dir/config.json`` through ``edit(config dict)``; returns the file."""
    path = policy_dir / "config.json"
    meta = json.loads(path.read_text())
    edit(meta["config"])
    path.write_text(json.dumps(meta))
    return path


def _as_before_formats(cfg: dict) -> None:
    del cfg[FORMAT_KEY]


def _as_before_dd7023e(cfg: dict) -> None:
    """What an InComConfig saved before commit dd7023e looked like: no format, none of the keys it added."""
    _as_before_formats(cfg)
    for key in ADDED_IN_DD7023E:
        del cfg[key]
    del cfg["points"]["resample"]


@pytest.fixture(scope="module")
def incom_dir(tmp_path_factory) -> Path:
    return small_policy("incom").save(tmp_path_factory.mktemp("saved") / "policy")


@pytest.fixture
def copy_of(tmp_path, incom_dir):
    def copy(name="policy") -> Path:
        dst = tmp_path / name
        dst.mkdir(parents=True)
        for f in incom_dir.iterdir():
            (dst / f.name).write_bytes(f.read_bytes())
        return dst
    return copy


def test_save_writes_the_format_and_a_round_trip_keeps_it(tmp_path, incom_dir):
    meta = json.loads((incom_dir / "config.json").read_text())
    assert next(iter(meta["config"])) == FORMAT_KEY and meta["config"][FORMAT_KEY] == CONFIG_FORMAT
    back = Policy.load(incom_dir)
    assert not hasattr(back.config, FORMAT_KEY)  # a property of the file, not a setting
    again = json.loads((back.save(tmp_path / "again") / "config.json").read_text())
    assert again == meta
    assert ck.latest_policy_dir(incom_dir) == incom_dir


def test_unversioned_config_from_before_dd7023e_is_refused_naming_file_formats_and_change(copy_of):
    path = _edit_config(copy_of(), _as_before_dd7023e)
    with pytest.raises(ConfigFormatError) as err:
        ck.latest_policy_dir(path.parent)
    msg = str(err.value)
    assert str(path) in msg and "config format 1 (unversioned" in msg
    assert f"this incom's is {CONFIG_FORMAT}" in msg
    assert "whole sequence" in msg and "dd7023e" in msg and "retrain" in msg
    with pytest.raises(ConfigFormatError, match="saved InComConfig is in config format 1"):
        Policy.load(path.parent)  # the direct load is refused too, not only the checkpoint readers


def test_unversioned_config_from_after_dd7023e_loads_as_saved(copy_of, incom_dir):
    """Saved between dd7023e and formats: it has token_positions, and today's meaning."""
    path = _edit_config(copy_of(), _as_before_formats)
    assert ck.latest_policy_dir(path.parent) == path.parent
    loaded, ref = Policy.load(path.parent), Policy.load(incom_dir)
    assert loaded.config == ref.config
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), ref.state_dict().values()))


def test_unversioned_baseline_loads_format_2_did_not_change_it(tmp_path):
    policy = small_policy("mlp")
    path = _edit_config(policy.save(tmp_path / "mlp"), _as_before_formats)
    assert Policy.load(path.parent).config == policy.config


@pytest.mark.parametrize("fmt", [CONFIG_FORMAT + 1, CONFIG_FORMAT + 7])
def test_newer_format_is_refused_with_upgrade_advice(copy_of, fmt):
    path = _edit_config(copy_of(), lambda cfg: cfg.update({FORMAT_KEY: fmt, "from_the_future": 1}))
    expect = (f"{path} is in config format {fmt}, newer than this incom's {CONFIG_FORMAT}: "
              "upgrade incom to load it")
    with pytest.raises(ConfigFormatError) as err:
        ck.latest_policy_dir(path.parent)
    assert str(err.value) == expect
    with pytest.raises(ValueError, match="unknown field.*'from_the_future'"):  # its new key is named there
        Policy.load(path.parent)


@pytest.mark.parametrize("bad", ["2", 0, 2.0, True, None])
def test_a_malformed_format_is_an_error(copy_of, bad):
    path = _edit_config(copy_of(), lambda cfg: cfg.update({FORMAT_KEY: bad}))
    expect = f"{path}: {FORMAT_KEY} must be an int >= 1, got {bad!r}"
    with pytest.raises(ConfigFormatError, match=re.escape(expect)):
        ck.latest_policy_dir(path.parent)


def test_stale_newest_checkpoint_is_an_error_not_a_fallback(tmp_path, incom_dir):
    """An older checkpoint of the same run would be no better: resume, eval and serve stop, naming it."""
    policy, run = Policy.load(incom_dir), tmp_path / "run"
    for step in (4, 8):
        ck.save_checkpoint(run, step, policy, {"step": step})
    newest = run / "checkpoints" / "step_0000008"
    path = _edit_config(newest / "policy", _as_before_dd7023e)
    (newest / ck.MANIFEST_FILE).unlink()  # as a checkpoint from before manifests: only parse checks
    for read in (ck.resume_point, ck.latest_checkpoint, ck.latest_policy_dir):
        with pytest.raises(ConfigFormatError, match=re.escape(f"{path} is in config format 1")):
            read(run)
    ck._write_manifest(newest)  # as one whose manifest matches the old config
    with pytest.raises(ConfigFormatError, match=re.escape(f"{path} is in config format 1")):
        ck.resume_point(run)


def test_a_restorable_change_loads_old_configs_with_their_old_meaning(copy_of, monkeypatch):
    """A future format 3 that added a key whose old value restores the old meaning (here token_positions:
    false) loads format-2 configs that lack it with that value, and still refuses format 1 (dd7023e)."""
    monkeypatch.setattr(incom.config, "CONFIG_FORMAT", 3)
    change = FormatChange("voxel tokens carry positions", ("InComConfig",), {"token_positions": False})
    monkeypatch.setitem(incom.config.FORMAT_CHANGES, 3, change)
    path = _edit_config(copy_of("v2"), lambda cfg: cfg.pop("token_positions"))
    assert Policy.load(path.parent).config.token_positions is False
    path = _edit_config(copy_of("v1"), _as_before_dd7023e)
    with pytest.raises(ConfigFormatError, match="format 1 .*this incom's is 3.*dd7023e"):
        ck.latest_policy_dir(path.parent)
