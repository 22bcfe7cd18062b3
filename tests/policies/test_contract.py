"""Each policy's BatchSpec is its real input contract, the server states it, and garbage never becomes NaN."""

import math

import numpy as np
import pytest
import torch

from incom.batch import MAX_ABS, BatchSpec, validate_batch
from incom.policies import policy_class
from incom.policies.base import NonFiniteActionError, Policy
from incom.serve.server import PolicyServer
from incom.testing import builtin_policies, small_policy, spec_batch

NAMES = builtin_policies()
OPTIONAL = ("point_cloud", "point_rgb", "point_mask", "images", "depth", "intrinsics", "cam_to_base",
            "history_mask")
# A change of each field that any policy reading it must notice.
PERTURB = {
    "point_cloud": lambda t: t + 0.3,
    "point_rgb": lambda t: 1 - t,
    "images": lambda t: 255 - t,
    "depth": lambda t: t * 1.5,
    "intrinsics": lambda t: t * torch.tensor([[1.3, 1, 1], [1, 1.3, 1], [1, 1, 1]]),
    "cam_to_base": lambda t: t + torch.tensor([[0, 0, 0, 0.3], [0, 0, 0, 0.2], [0, 0, 0, 0.1], [0, 0, 0, 0]]),
    "proprio": lambda t: t + 1,
    "action_history": lambda t: -t,
}


@pytest.fixture(scope="module", params=NAMES)
def policy(request) -> Policy:
    return small_policy(request.param)


def obs_for(policy: Policy, B: int = 2) -> dict:
    return spec_batch(policy.config.batch_spec(), B, img=32, N=64, with_targets=False)


def predict(policy: Policy, obs: dict) -> torch.Tensor:
    return policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))


def test_every_builtin_policy_is_covered():
    assert {"incom", "dspv2", "dp", "act", "wbvima", "mlp"} <= set(NAMES)


def test_a_field_the_spec_does_not_need_can_be_dropped(policy):
    spec, obs = policy.config.batch_spec(), obs_for(policy)
    for key in OPTIONAL:
        if key not in spec.required:
            out = predict(policy, {k: v for k, v in obs.items() if k != key})
            assert out.shape == (2, spec.horizon, spec.action_dim) and torch.isfinite(out).all(), key


def _jittered(name: str) -> Policy:
    """A fresh policy with noise on every weight: zero-initialised gates (adaLN-Zero) hide inputs at init."""
    policy = small_policy(name)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy


def test_a_field_the_spec_needs_is_named_when_missing_and_really_read(policy):
    policy = _jittered(policy.name)
    spec, obs = policy.config.batch_spec(), obs_for(policy)
    base = predict(policy, obs)
    for key in spec.required:
        with pytest.raises(ValueError, match=f"'{key}'"):
            predict(policy, {k: v for k, v in obs.items() if k != key})
        changed = predict(policy, dict(obs, **{key: PERTURB[key](obs[key])}))
        assert not torch.allclose(changed, base), f"{policy.name} needs {key!r} but ignores it"


def test_the_specs_say_what_the_paper_policies_read():
    specs = {n: policy_class(n).preset_config("tiny").batch_spec()
             for n in ("incom", "dp", "act", "wbvima", "mlp")}
    assert set(specs["incom"].required) == {"proprio", "action_history", "point_cloud", "point_rgb", "images",
                                            "intrinsics", "cam_to_base"}
    assert all(not specs[n].needs_points and specs[n].needs_images for n in ("dp", "act"))
    assert specs["wbvima"].needs_points and not specs["wbvima"].needs_images
    assert set(specs["mlp"].required) == {"proprio", "action_history"}
    assert (specs["incom"].n_points == 1024 and specs["dp"].n_points is None
            and specs["mlp"].image_size is None)


def test_incom_without_rgb_does_not_need_point_rgb():
    policy = small_policy("incom", **{"points.use_rgb": False})
    assert not policy.config.batch_spec().needs_point_rgb
    obs = obs_for(policy)
    obs.pop("point_rgb")
    assert torch.isfinite(predict(policy, obs)).all()


def test_server_metadata_states_the_spec(policy):
    spec, meta = policy.config.batch_spec(), PolicyServer(policy).metadata
    for flag in ("points", "point_rgb", "images", "depth", "camera_geometry"):
        assert meta[f"needs_{flag}"] is getattr(spec, f"needs_{flag}"), flag
    assert meta["n_points"] == spec.n_points
    assert meta["image_size"] == (None if spec.image_size is None else [spec.image_size] * 2)


def test_spec_sizes_must_be_positive():
    with pytest.raises(ValueError, match="n_points"):
        BatchSpec(action_dim=13, horizon=8, history=8, n_points=0)
    assert BatchSpec(action_dim=13, horizon=8, history=8).cloud_points == 1024


# --- garbage in: named errors ----------------------------------------------------------------------------
def _rigid_broken(t):
    t = t.clone()
    t[..., :3, :3] *= 2  # a scaled "rotation"
    return t


GARBAGE = [
    ("intrinsics", torch.zeros_like, "intrinsics"),
    ("intrinsics", lambda t: -t, "intrinsics"),
    ("cam_to_base", torch.zeros_like, "cam_to_base"),
    ("cam_to_base", _rigid_broken, "cam_to_base"),
    ("depth", lambda t: -t, "depth"),
    ("point_rgb", lambda t: t * 255, "point_rgb"),
    ("proprio", lambda t: t + 1e30, "proprio"),
    ("action_history", lambda t: t * 1e9, "action_history"),
    ("point_cloud", lambda t: t + MAX_ABS * 2, "point_cloud"),
    ("proprio", lambda t: t.long(), "proprio"),
    ("depth", lambda t: (t * 1000).to(torch.int32), "depth"),
]


@pytest.mark.parametrize("key,corrupt,match", GARBAGE)
def test_garbage_is_a_value_error_naming_the_field(policy, key, corrupt, match):
    obs = obs_for(policy)
    obs[key] = corrupt(obs[key])
    with pytest.raises(ValueError, match=f"'{match}'"):
        predict(policy, obs)


def test_an_empty_batch_is_named(policy):
    obs = {k: v[:0] for k, v in obs_for(policy).items()}
    with pytest.raises(ValueError, match="batch is empty"):
        predict(policy, obs)


def test_an_empty_cloud_is_an_error_only_where_points_are_needed(policy):
    obs = obs_for(policy)
    obs["point_mask"] = torch.zeros_like(obs["point_mask"])
    if policy.config.batch_spec().needs_points:
        with pytest.raises(ValueError, match="point_cloud"):
            predict(policy, obs)
    else:
        assert torch.isfinite(predict(policy, obs)).all()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16])
def test_other_float_dtypes_are_cast_to_the_models(policy, dtype):
    obs = obs_for(policy)
    reference = predict(policy, obs)
    cast = {k: v.to(dtype) if v.is_floating_point() else v for k, v in obs.items()}
    out = predict(policy, cast)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    if dtype == torch.float64:
        torch.testing.assert_close(out, reference, rtol=1e-4, atol=1e-4)


def test_training_casts_too(policy):
    batch = spec_batch(policy.config.batch_spec(), 2, img=32, N=64)
    loss, _ = policy({k: v.double() if v.is_floating_point() else v for k, v in batch.items()})
    assert torch.isfinite(loss)


def test_rotation_check_accepts_rounded_calibrations():
    spec = BatchSpec(action_dim=13, horizon=8, history=8, proprio_dim=32, cameras=("a", "b"))
    batch = spec_batch(spec, 2, img=16, N=32)
    batch["cam_to_base"] = (batch["cam_to_base"] * 1000).round() / 1000  # printed to 3 decimals
    assert validate_batch(batch, spec, train=True) == 2


# --- NaN out: never --------------------------------------------------------------------------------------
def test_non_finite_actions_are_an_error_not_a_result(policy, monkeypatch):
    monkeypatch.setattr(policy, "_predict_chunk", lambda obs, generator: torch.full((2, 8, 13), math.nan))
    with pytest.raises(NonFiniteActionError, match="non-finite"):
        predict(policy, obs_for(policy))


def test_the_server_answers_non_finite_actions_with_an_error(monkeypatch):
    policy = small_policy("mlp")
    monkeypatch.setattr(policy, "_predict_chunk", lambda obs, generator: torch.full((1, 8, 13), math.inf))
    server = PolicyServer(policy)
    reply = server.process(server.new_history(), {"proprio": np.zeros(policy.config.proprio_dim, np.float32)})
    assert "actions" not in reply and "non-finite" in reply["error"]


def test_a_policy_cannot_bypass_the_checked_inference_path():
    with pytest.raises(TypeError, match="_predict_chunk"):
        class Sneaky(Policy):
            def forward(self, batch):
                raise NotImplementedError

            def predict_action_chunk(self, obs, generator=None):
                return torch.zeros(1)
