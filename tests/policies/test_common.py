"""Every built-in policy honours the shared contract (LeRobot style)."""

import pytest
import torch

from incom.policies import Policy, make_policy
from incom.testing import builtin_policies, random_batch

# Built-in only: the stand-ins other tests register (tests/serve/conftest.py) depend on collection order.
POLICIES = builtin_policies()


def batch_for(policy, B=2, seed=0):
    c = policy.config
    return random_batch(B, A=c.action_dim, S=c.proprio_dim, V=len(c.cameras), H=c.history, Tp=c.horizon,
                        seed=seed)


@pytest.fixture(scope="module", params=POLICIES)
def policy(request):
    torch.manual_seed(0)
    return make_policy(request.param, "tiny")


def test_forward_gives_finite_loss_and_leaves_the_batch_alone(policy):
    batch = batch_for(policy)
    before = {k: v.clone() for k, v in batch.items()}
    loss, logs = policy(batch)
    loss.backward()
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert isinstance(logs, dict) and logs
    assert batch.keys() == before.keys() and all(torch.equal(batch[k], before[k]) for k in batch)
    policy.zero_grad()


def test_predict_shape_units_and_no_mutation(policy):
    policy.eval()
    obs = batch_for(policy)
    for key in ("actions", "action_mask"):
        obs.pop(key)
    before = {k: v.clone() for k, v in obs.items()}
    out = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    c = policy.config
    assert out.shape == (2, c.horizon, c.action_dim) and out.dtype == torch.float32
    assert all(torch.equal(obs[k], before[k]) for k in obs)
    policy.train()


def test_save_load_round_trip_gives_identical_actions(policy, tmp_path):
    policy.eval()
    stats = {"action_low": [-2.0] * policy.config.action_dim,
             "action_high": [3.0] * policy.config.action_dim,
             "proprio_mean": [0.5] * policy.config.proprio_dim,
             "proprio_std": [2.0] * policy.config.proprio_dim}
    if policy.layout.low is None:  # layouts with fixed bounds ignore fitted action ranges
        policy.set_normalization(stats)
    obs = batch_for(policy, seed=3)
    obs.pop("actions")
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))
    policy.save(tmp_path / "p")
    loaded = Policy.load(tmp_path / "p")
    assert type(loaded) is type(policy) and loaded.config == policy.config
    b = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, b)
    policy.train()


@pytest.mark.parametrize("field,corrupt,match", [
    ("proprio", lambda t: t.index_fill(1, torch.tensor([0]), float("nan")), "proprio"),
    ("action_history", lambda t: t[:, :-1], "action_history"),
    ("action_history", lambda t: t.index_fill(2, torch.tensor([1]), float("inf")), "action_history"),
    ("images", lambda t: t[:, :1], "images"),
])
def test_bad_input_names_the_field(policy, field, corrupt, match):
    batch = batch_for(policy)
    if field not in batch:
        pytest.skip(f"{policy.name} does not read {field}")
    bad = dict(batch, **{field: corrupt(batch[field])})
    with pytest.raises(ValueError, match=match):
        policy(bad)


def test_load_rejects_missing_and_corrupt_files(policy, tmp_path):
    with pytest.raises(ValueError, match="not a saved policy"):
        Policy.load(tmp_path)
    policy.save(tmp_path / "p")
    (tmp_path / "p" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cannot read weights"):
        Policy.load(tmp_path / "p")
