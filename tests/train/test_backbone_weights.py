"""``incom train`` refuses a lora/frozen DINOv2 without weights unless ``vision.random_init=true``; loading
a saved policy (whose pretrained path is dropped at load) is unaffected."""

import argparse
import json

import pytest

from incom import cli
from incom.policies import make_policy
from incom.policies.base import Policy
from incom.train import _build_policy

# A tiny incom with the paper's lora fine-tuning: the same check as --preset paper, a CPU-cheap model.
TINY_LORA = ["--preset", "tiny", "--set", "vision.finetune=lora"]


def train_error(argv: list[str], tmp_path, capsys) -> tuple[int, str]:
    """(exit code, stderr) of ``incom train`` on a missing data folder: the check runs before the data."""
    base = ["train", "--data", str(tmp_path / "no-data"), "--out", str(tmp_path / "run")]
    code = cli.main(base + argv)
    return code, capsys.readouterr().err


REFUSED = [[], ["--preset", "paper"], ["--preset", "paper", "--set", "vision.finetune=frozen"],
           ["--policy", "dspv2", "--preset", "paper"], TINY_LORA]  # [] = the defaults: incom, paper


@pytest.mark.parametrize("argv", REFUSED)
def test_train_without_weights_is_refused_in_one_line(argv, tmp_path, capsys):
    code, err = train_error(argv, tmp_path, capsys)
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    assert err.startswith("incom train: error: vision.finetune="), err
    for needed in ("huggingface-cli download facebook/dinov2-base --local-dir weights/dinov2-base",
                   "--set vision.pretrained_path=weights/dinov2-base", "vision.random_init=true"):
        assert needed in err, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("extra", [["--set", "vision.random_init=true"], ["--set", "vision.finetune=full"]])
def test_random_init_on_purpose_or_full_finetune_passes_the_check(extra, tmp_path, capsys):
    code, err = train_error(TINY_LORA + extra, tmp_path, capsys)
    assert code == 1 and "no-data" in err and "vision.finetune" not in err, err  # got on to the data


def test_policies_without_dinov2_are_not_checked(tmp_path, capsys):
    code, err = train_error(["--policy", "act", "--preset", "paper"], tmp_path, capsys)
    assert code == 1 and "no-data" in err, err


def saved_lora_policy(tmp_path):
    """A lora policy as a run with the weights saves it: the pretrained folder named, random_init off."""
    policy = make_policy("incom", "tiny", **{"vision.finetune": "lora", "vision.random_init": True})
    path = policy.save(tmp_path / "policy")
    meta = json.loads((path / "config.json").read_text())
    meta["config"]["vision"].update(pretrained_path="weights/dinov2-base", random_init=False)
    (path / "config.json").write_text(json.dumps(meta))
    return path


def test_loading_a_saved_policy_is_unaffected(tmp_path):
    path = saved_lora_policy(tmp_path)
    vision = Policy.load(path).config.vision
    assert (vision.finetune, vision.pretrained_path, vision.random_init) == ("lora", None, False)
    args = argparse.Namespace(policy="incom", preset="paper", set=[])  # --resume: the checkpoint's policy/
    assert _build_policy(args, tmp_path).config.vision.finetune == "lora"


def test_config_without_the_field_loads_with_the_default(tmp_path):
    """Policies saved before ``random_init`` existed have no such key."""
    path = saved_lora_policy(tmp_path)
    meta = json.loads((path / "config.json").read_text())
    del meta["config"]["vision"]["random_init"]
    (path / "config.json").write_text(json.dumps(meta))
    assert Policy.load(path).config.vision.random_init is False
