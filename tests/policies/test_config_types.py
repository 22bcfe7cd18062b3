"""Config fields are checked against their declared types and ranges when a config is built (issue 15)."""

import json
import re

import numpy as np
import pytest

from incom import train
from incom.cli import build_parser
from incom.config import from_dict, parse_overrides, replace, to_dict
from incom.model.darm import DARMConfig
from incom.model.vision import VisionConfig
from incom.policies.base import policy_class
from incom.policies.blocks.resnet import ResNetConfig
from incom.policies.dp import DPConfig
from incom.policies.incom import InComConfig, InComPolicy, PointsConfig
from incom.testing import builtin_policies

PRESETS = ("tiny", "paper")


def overridden(*items: str) -> InComConfig:
    return replace(InComPolicy.preset_config("tiny"), **parse_overrides(list(items)))


@pytest.mark.parametrize("text", ["False", "false", "FALSE"])
def test_bool_overrides_read_false_in_any_case(text):
    cfg = overridden(f"stop_gradient={text}", f"darm.geometric_regulariser={text}", f"intent_token={text}")
    assert (cfg.stop_gradient, cfg.darm.geometric_regulariser, cfg.intent_token) == (False, False, False)
    assert type(cfg.stop_gradient) is bool


def test_bool_overrides_read_true_in_any_case():
    assert overridden("history_tokens=True").history_tokens is True
    assert overridden("history_tokens=tRuE").history_tokens is True


def test_set_through_the_train_cli_builds_a_policy_with_the_switches_really_off(tmp_path):
    sets = ["stop_gradient=False", "darm.geometric_regulariser=False", "history_tokens=False",
            "cameras=fetch_head"]
    argv = ["train", "--out", str(tmp_path), "--policy", "incom", "--preset", "tiny"]
    args = build_parser("train").parse_args(argv + [arg for item in sets for arg in ("--set", item)])
    policy = train._build_policy(args, None)
    assert policy.config.stop_gradient is False and policy.head.net.stop_gradient is False
    assert [level.cfg.geometric_regulariser for level in policy.fusion.levels] == [False] * 3
    assert policy.config.history_tokens is False and policy.history_in is None
    assert policy.config.cameras == ("fetch_head",)


@pytest.mark.parametrize("item, message", [
    ("stop_gradient=maybe", "InComConfig.stop_gradient must be true or false, got 'maybe'"),
    ("stop_gradient=1", "InComConfig.stop_gradient must be true or false, got 1"),
    ("lambda_align=null", "InComConfig.lambda_align must be a finite number >= 0, got None"),
    ("flow_steps=0", "InComConfig.flow_steps must be an int >= 1, got 0"),
    ("flow_steps=2.5", "InComConfig.flow_steps must be an int >= 1, got 2.5"),
    ("flow_temperature=nan", "InComConfig.flow_temperature must be a finite number >= 0, got nan"),
    ("points.n_points=0", "PointsConfig.n_points must be an int >= 1, got 0"),
    ("points.max_tokens=0", "PointsConfig.max_tokens must be an int >= 1 or null, got 0"),
    ("points.voxel_size=0", "PointsConfig.voxel_size must be a finite number > 0, got 0"),
    ("vision.lora_dropout=1.5", "VisionConfig.lora_dropout must be a finite number in [0, 1], got 1.5"),
    ("vision.levels=1,2", "VisionConfig.levels must be a tuple (an int >= 0, an int >= 0, an int >= 0)"),
    ("darm.sinkhorn_iters=zero", "DARMConfig.sinkhorn_iters must be an int >= 1, got 'zero'"),
])
def test_bad_override_fails_when_the_config_is_built_naming_field_value_and_allowed(item, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        overridden(item)


@pytest.mark.parametrize("item, key, expected", [
    ("cameras=fetch_head", "cameras", ("fetch_head",)),
    ("cameras=fetch_head,fetch_hand", "cameras", ("fetch_head", "fetch_hand")),
    ('cameras=["a", "b"]', "cameras", ("a", "b")),
    ("proprio_dims=0,3", "proprio_dims", (0, 3)),
    ("proprio_dims=[1]", "proprio_dims", (1,)),
    ("proprio_dims=null", "proprio_dims", None),
    ("flow_steps= 4", "flow_steps", 4),
])
def test_overrides_are_coerced_to_the_declared_type(item, key, expected):
    assert getattr(overridden(item), key) == expected


def test_numbers_are_normalised_to_python_types():
    overrides = {"lambda_align": 1, "proprio_dim": np.int64(12), "vision.levels": [1, 2, 3]}
    cfg = replace(InComPolicy.preset_config("tiny"), **overrides)
    assert type(cfg.lambda_align) is float and type(cfg.proprio_dim) is int and cfg.vision.levels == (1, 2, 3)
    json.dumps(to_dict(cfg))  # numpy scalars would not serialise


def test_null_only_for_optional_fields():
    assert overridden("points.max_tokens=null").points.max_tokens is None
    with pytest.raises(ValueError, match=r"InComConfig\.dim must be an int >= 1, got None"):
        overridden("dim=null")


def test_unknown_keys_are_errors_naming_the_key():
    with pytest.raises(ValueError, match="unknown field.*'nope'"):
        overridden("nope=1")
    with pytest.raises(ValueError, match="PointsConfig: unknown field.*'nope'"):
        overridden("points.nope=1")
    with pytest.raises(ValueError, match=r"InComConfig\.dim is not a nested config"):
        overridden("dim.x=1")
    with pytest.raises(ValueError, match="unknown field.*'nope'"):
        from_dict(InComConfig, {"nope": 1})


def test_a_dict_for_a_nested_config_changes_only_its_keys():
    cfg = overridden('points={"n_points": 512}')
    assert cfg.points == PointsConfig(n_points=512, channels=(16, 32, 64), max_tokens=32, voxel_size=0.06,
                                      anchor_dims=(30, 31, 32))


@pytest.mark.parametrize("build, field", [
    (lambda: InComConfig(stop_gradient="False"), "stop_gradient"),
    (lambda: InComConfig(cameras="fetch_head"), "cameras"),
    (lambda: InComConfig(flow_steps=0), "flow_steps"),
    (lambda: InComConfig(vision={"image_size": 56}), "vision"),
    (lambda: PointsConfig(n_points=0), "n_points"),
    (lambda: VisionConfig(num_heads=True), "num_heads"),
    (lambda: DARMConfig(sinkhorn_eps=0.0), "sinkhorn_eps"),
    (lambda: ResNetConfig(widths=(16, 0)), "widths"),
])
def test_direct_construction_with_a_wrong_value_raises(build, field):
    with pytest.raises(ValueError, match=rf"\.{field} must be"):
        build()


def test_diffusion_inference_steps_cannot_exceed_training_steps():
    with pytest.raises(ValueError, match="num_inference_steps must be in"):
        DPConfig(num_train_steps=10, num_inference_steps=20)


def preset_configs():
    return [(name, preset) for name in builtin_policies() for preset in PRESETS]  # not test stand-ins


@pytest.mark.parametrize("name, preset", preset_configs())
def test_every_preset_builds_and_round_trips_through_json(name, preset):
    cls = policy_class(name)
    cfg = cls.preset_config(preset)
    assert isinstance(cfg, cls.config_class)
    assert from_dict(cls.config_class, to_dict(cfg)) == cfg
    assert from_dict(cls.config_class, json.loads(json.dumps(to_dict(cfg)))) == cfg
