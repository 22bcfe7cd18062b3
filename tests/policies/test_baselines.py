"""The paper's baselines (DP, ACT, WB-VIMA): shared policy behaviour plus each method's own mechanism."""

from __future__ import annotations

import math

import pytest
import torch

from incom.config import from_dict, to_dict
from incom.policies import make_policy, policy_class
from incom.policies.act import TemporalEnsembler
from incom.policies.base import Policy
from incom.policies.blocks.ddpm import NoiseScheduler, squared_cosine_betas
from incom.policies.blocks.unet1d import ConditionalUnet1D
from incom.testing import random_batch

NAMES = ("dp", "act", "wbvima")


def _stats(policy: Policy) -> dict:
    A, S = policy.config.action_dim, policy.config.proprio_dim
    return {"action_low": [-2.0] * A, "action_high": [4.0] * A, "proprio_mean": [0.5] * S,
            "proprio_std": [2.0] * S}


@pytest.fixture(scope="module", params=NAMES)
def policy(request) -> Policy:
    torch.manual_seed(0)
    p = make_policy(request.param, "tiny")
    p.normalizer.fit(_stats(p))  # no layout: its fixed [-1, 1] bounds would hide a wrong unnormalise
    return p


def test_forward_loss_is_finite_and_backprops(policy):
    policy.train()
    policy.zero_grad()
    loss, logs = policy(random_batch(B=2))
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert all(isinstance(v, float) and math.isfinite(v) for v in logs.values())
    loss.backward()
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert sum(g.abs().sum() for g in grads) > 0


def test_predict_shape_and_units(policy):
    policy.eval()
    out = policy.predict_action_chunk(random_batch(B=3, with_targets=False),
                                      generator=torch.Generator().manual_seed(1))
    assert out.shape == (3, 8, 13) and torch.isfinite(out).all()
    # normalised outputs live in about [-1, 1]; with low=-2, high=4 robot units are 1 + 3 * that
    assert out.min() > -2.0 - 3.0 and out.max() < 4.0 + 3.0
    assert not torch.allclose(out, torch.zeros_like(out))


def test_save_load_round_trip_gives_identical_actions(policy, tmp_path):
    policy.eval()
    obs = random_batch(B=2, with_targets=False, seed=3)
    before = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))
    policy.save(tmp_path / "ckpt")
    loaded = Policy.load(tmp_path / "ckpt")
    assert type(loaded) is type(policy) and loaded.config == policy.config
    after = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(after, before, rtol=0, atol=0)


def test_config_round_trips_through_json_dict(policy):
    cls = policy_class(policy.name).config_class
    assert from_dict(cls, to_dict(policy.config)) == policy.config


def test_batch_is_not_mutated(policy):
    batch = random_batch(B=2, seed=5)
    copy = {k: v.clone() for k, v in batch.items()}
    policy.train()
    policy(batch)
    policy.eval()
    policy.predict_action_chunk(batch)
    assert batch.keys() == copy.keys()
    for k in batch:
        assert torch.equal(batch[k], copy[k]), k


@pytest.mark.parametrize("field,bad,needle", [
    ("proprio",
     lambda b: b["proprio"].masked_fill(torch.ones_like(b["proprio"], dtype=torch.bool), float("nan")),
     "proprio"),
    ("action_history", lambda b: b["action_history"][:, :3], "action_history"),
    ("actions", lambda b: b["actions"][..., :5], "actions"),
])
def test_bad_input_raises_value_error_naming_the_field(policy, field, bad, needle):
    batch = random_batch(B=2)
    batch[field] = bad(batch)
    with pytest.raises(ValueError, match=needle):
        policy(batch)


def test_modalities_each_policy_needs(policy):
    policy.eval()
    batch = random_batch(B=2, with_targets=False)
    if policy.name == "wbvima":
        for k in ("images", "depth", "intrinsics", "cam_to_base"):
            batch.pop(k)
        assert policy.predict_action_chunk(batch).shape == (2, 8, 13)
        batch.pop("point_cloud")
        with pytest.raises(ValueError, match="point_cloud"):
            policy.predict_action_chunk(batch)
    else:
        for k in ("point_cloud", "point_rgb", "point_mask", "depth"):
            batch.pop(k)
        assert policy.predict_action_chunk(batch).shape == (2, 8, 13)  # no depth -> zeros
        batch["images"] = batch["images"][:, :1]
        with pytest.raises(ValueError, match="images"):
            policy.predict_action_chunk(batch)


def test_fully_padded_history_stays_finite(policy):
    policy.eval()
    batch = random_batch(B=2, with_targets=False)
    batch["history_mask"] = torch.zeros_like(batch["history_mask"])
    assert torch.isfinite(policy.predict_action_chunk(batch)).all()


@pytest.mark.parametrize("name", NAMES)
def test_unknown_preset_is_rejected(name):
    with pytest.raises(ValueError, match="preset"):
        policy_class(name).preset_config("huge")


# --- DDPM -----------------------------------------------------------------------------------------


def test_squared_cosine_schedule_values():
    T = 100
    betas = squared_cosine_betas(T)
    abar = lambda s: math.cos((s / T + 0.008) / 1.008 * math.pi / 2) ** 2
    assert betas[0].item() == pytest.approx(1 - abar(1) / abar(0), rel=1e-12)
    assert betas[50].item() == pytest.approx(1 - abar(51) / abar(50), rel=1e-12)
    s = NoiseScheduler(T)
    ac = s.alphas_cumprod
    assert (ac[1:] < ac[:-1]).all() and 0 < ac[-1] < ac[0] < 1
    assert ac[0].item() == pytest.approx(1 - betas[0].item())
    assert s.inference_timesteps(16) == list(range(90, -1, -6))


def test_x0_recovered_from_xt_and_eps():
    s = NoiseScheduler(100)
    g = torch.Generator().manual_seed(0)
    x0, eps = (torch.randn(4, 8, 3, generator=g, dtype=torch.float64) for _ in range(2))
    t = torch.tensor([0, 10, 50, 99])  # float64: at t=99 alpha_bar ~ 1e-5 amplifies float32 rounding
    torch.testing.assert_close(s.predict_x0(s.add_noise(x0, eps, t), eps, t), x0, atol=1e-9, rtol=0)


@pytest.mark.parametrize("method,steps", [("ddpm", 100), ("ddim", 16)])
def test_samplers_with_oracle_noise_return_x0(method, steps):
    s = NoiseScheduler(100)
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(2, 8, 3, generator=g) * 1.8 - 0.9

    def oracle(x_t, t):
        a = s.alphas_cumprod[t].float()[:, None, None]
        return (x_t - a.sqrt() * x0) / (1 - a).sqrt()

    out = s.sample(oracle, torch.randn(2, 8, 3, generator=g), steps, method, generator=g)
    torch.testing.assert_close(out, x0, atol=1e-4, rtol=0)


def test_unet_shapes_and_horizon_check():
    u = ConditionalUnet1D(5, 7, down_dims=(16, 32, 64), step_embed_dim=16)
    out = u(torch.randn(3, 8, 5), torch.tensor([0, 5, 99]), torch.randn(3, 7))
    assert out.shape == (3, 8, 5)
    with pytest.raises(ValueError, match="horizon"):
        u(torch.randn(3, 6, 5), torch.tensor([0, 5, 99]), torch.randn(3, 7))
    with pytest.raises(ValueError, match="horizon"):
        make_policy("dp", "tiny", horizon=7)


# --- ACT ------------------------------------------------------------------------------------------


def _chunk(k: int, Tp: int = 4) -> torch.Tensor:
    """Chunk predicted at call k: entry j (for step k + j) is 100 k + j, one sample, one action dim."""
    return torch.tensor([[[100.0 * k + j] for j in range(Tp)]])


def test_temporal_ensembling_matches_hand_computation():
    ens = TemporalEnsembler(horizon=4, m=0.01)
    assert ens.update(_chunk(0)).item() == 0.0
    ens.update(_chunk(1))
    got = ens.update(_chunk(2)).item()
    w = [1.0, math.exp(-0.01), math.exp(-0.02)]  # oldest prediction weighs most
    vals = [2.0, 101.0, 200.0]  # chunk0[2], chunk1[1], chunk2[0]
    assert got == pytest.approx(sum(a * b for a, b in zip(w, vals)) / sum(w), rel=1e-6)
    ens.update(_chunk(3))
    got = ens.update(_chunk(4)).item()  # chunk 0 no longer covers step 4
    vals = [103.0, 202.0, 301.0, 400.0]
    w = [math.exp(-0.01 * i) for i in range(4)]
    assert got == pytest.approx(sum(a * b for a, b in zip(w, vals)) / sum(w), rel=1e-6)


def test_act_select_action_ensembles_across_calls_and_reset_clears():
    policy = make_policy("act", "tiny", horizon=4).eval()
    calls = iter(range(10))
    policy.predict_action_chunk = lambda obs, generator=None: _chunk(next(calls))
    obs = random_batch(B=1, Tp=4, with_targets=False)
    assert policy.select_action(obs).item() == 0.0
    second = policy.select_action(obs).item()
    assert second == pytest.approx((1.0 + math.exp(-0.01) * 100.0) / (1 + math.exp(-0.01)), rel=1e-6)
    policy.reset()
    assert policy.select_action(obs).item() == 200.0
    with pytest.raises(ValueError, match="reset"):
        policy.ensembler.update(torch.zeros(2, 4, 1))


def test_act_kl_weight_and_latent_follow_the_original():
    c = policy_class("act").preset_config("paper")
    assert (c.kl_weight, c.latent_dim, c.ensemble_coeff) == (10.0, 32, 0.01)


# --- WB-VIMA --------------------------------------------------------------------------------------


def test_wbvima_arm_is_conditioned_on_the_base_not_vice_versa():
    torch.manual_seed(0)
    p = make_policy("wbvima", "tiny").eval()
    g = torch.Generator().manual_seed(0)
    feat = p.encode_obs(random_batch(B=2, with_targets=False))
    nb, na = len(p.layout.base), len(p.layout.arm)
    b1, b2 = torch.randn(2, 8, nb, generator=g), torch.randn(2, 8, nb, generator=g)
    a1, a2 = torch.randn(2, 8, na, generator=g), torch.randn(2, 8, na, generator=g)
    seen = []
    p.arm_head.register_forward_hook(lambda m, args, out: seen.append(args[2]))
    with torch.no_grad():
        base1, arm1 = p.decode(feat, b1, a1)
        base2, arm2 = p.decode(feat, b2, a1)
        base3, arm3 = p.decode(feat, b1, a2)
    assert not torch.allclose(base1, base2) and not torch.allclose(arm1, arm2)
    torch.testing.assert_close(base3, base1, rtol=0, atol=0)
    assert not torch.allclose(arm3, arm1)
    torch.testing.assert_close(seen[0][:, -8 * nb:], base1.flatten(1), rtol=0, atol=0)


# --- learning -------------------------------------------------------------------------------------


def test_dp_loss_falls_on_a_fixed_batch():
    torch.manual_seed(0)
    p = make_policy("dp", "tiny").train()
    batch = random_batch(B=4, seed=11)
    opt = torch.optim.Adam(p.parameters(), lr=1e-3)
    losses = []
    for _ in range(50):
        torch.manual_seed(1)  # same noise and timesteps each step: a fixed regression problem to overfit
        loss, _ = p(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.5 * first, (first, last)
