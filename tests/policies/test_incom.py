import pytest
import torch

from incom.model.dcfm_plan import EulerPlan
from incom.model.dense_head import DenseHead
from incom.model.qformer import QFormerFusion
from incom.policies import make_policy
from incom.testing import random_batch

MICRO = {"dim": 64, "decoder_blocks": 2, "decoder_heads": 4, "vision.hidden_size": 48, "vision.num_heads": 2,
         "vision.num_layers": 3, "vision.levels": (1, 2, 3), "vision.image_size": 28,
         "points.channels": (8, 16, 32), "points.max_tokens": 32, "points.voxel_size": 0.1}


def micro(**kw):
    torch.manual_seed(0)
    return make_policy("incom", "tiny", **{**MICRO, **kw})


def batch(B=2, seed=0, **kw):
    return random_batch(B, S=37, img=28, N=128, seed=seed, **kw)


def test_tiny_preset_shapes_and_logs():
    policy = make_policy("incom", "tiny")
    loss, logs = policy(random_batch(2, S=37, N=256))
    assert torch.isfinite(loss)
    assert {"loss/flow", "loss/scale", "loss/align", "loss/flow_base", "loss/flow_arm"} <= logs.keys()
    w = logs["w_t"]
    assert w.shape == (2, 3) and torch.allclose(w.sum(-1), torch.ones(2))
    total = logs["loss/flow"] + 1.0 * logs["loss/scale"] + 0.01 * logs["loss/align"]
    assert torch.allclose(logs["loss/total"], total)  # Eq. 8 with the paper's lambdas


@pytest.mark.slow
def test_paper_preset_builds_and_runs(capsys):
    policy = make_policy("incom", "paper", flow_steps=2)
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    lora = sum(p.numel() for n, p in policy.named_parameters() if "lora_" in n)
    assert lora == 2_654_208  # rsLoRA r=16 on all linear layers of DINOv2-base (measured with peft)
    with capsys.disabled():
        print(f"\npaper preset: {trainable:,} trainable parameters ({lora:,} rsLoRA in DINOv2-base)")
    policy.eval()
    obs = random_batch(1, S=37, img=128, N=1024, with_targets=False)
    out = policy.predict_action_chunk(obs)
    assert out.shape == (1, 8, 13) and out.dtype == torch.float32 and torch.isfinite(out).all()


@pytest.mark.parametrize("mutate,match", [
    (lambda b: b.pop("intrinsics"), "intrinsics"),
    (lambda b: b.update(point_mask=torch.zeros_like(b["point_mask"])), "point_cloud"),
    (lambda b: b.update(images=b["images"].float()), "uint8"),
    (lambda b: b.update(images=b["images"][:, :1], depth=b["depth"][:, :1]), "images"),
    (lambda b: b.update(point_cloud=b["point_cloud"][..., :2]), "point_cloud"),
])
def test_bad_inputs(mutate, match):
    b = batch()
    mutate(b)
    with pytest.raises(ValueError, match=match):
        micro()(b)


def test_missing_depth_falls_back_and_still_runs():
    b = batch()
    b.pop("depth")
    loss, _ = micro()(b)
    assert torch.isfinite(loss)


def test_scale_weight_switches():
    b = batch()
    _, logs = micro(scale_weights="fixed_uniform")(b)
    assert torch.allclose(logs["w_t"], torch.full((2, 3), 1 / 3)) and "loss/scale" not in logs
    _, logs = micro(scale_weights="single_scale")(b)
    assert torch.equal(logs["w_t"], torch.tensor([[0.0, 0, 1]] * 2))
    _, logs = micro(scale_weights="intent")(b)
    assert "loss/scale" in logs and not torch.allclose(logs["w_t"], torch.full((2, 3), 1 / 3))


def test_single_scale_ignores_shallow_and_mid_levels():
    policy = micro(scale_weights="single_scale").eval()
    b = batch()
    norm = policy._normalized(b)
    enc = policy.encode(b, norm)
    uniform = micro(scale_weights="fixed_uniform").encode(b, norm)
    assert enc["cond"].shape[1] < uniform["cond"].shape[1]


def test_fusion_and_regulariser_switches():
    b = batch()
    policy = micro(fusion="qformer")
    _, logs = policy(b)
    assert isinstance(policy.fusion, QFormerFusion) and "loss/align" not in logs
    _, logs = micro(**{"darm.geometric_regulariser": False})(b)
    assert "loss/align" not in logs
    _, logs = micro()(b)
    assert logs["loss/align"] > 0


def test_history_tokens_extend_the_conditioning():
    b = batch()
    plain, extended = micro(), micro(history_tokens=True)
    n0 = plain.encode(b, plain._normalized(b))["cond"].shape[1]
    n1 = extended.encode(b, extended._normalized(b))["cond"].shape[1]
    assert n1 == n0 + 8


def test_dense_decoder_is_deterministic_and_flow_is_not():
    b = batch()
    b.pop("actions")
    dense = micro(decoder="dense").eval()
    assert isinstance(dense.head, DenseHead)
    g = lambda s: torch.Generator().manual_seed(s)
    assert torch.equal(dense.predict_action_chunk(b, g(0)), dense.predict_action_chunk(b, g(1)))
    flow = micro().eval()
    assert not torch.equal(flow.predict_action_chunk(b, g(0)), flow.predict_action_chunk(b, g(1)))


def test_observation_is_encoded_once_per_chunk(monkeypatch):
    policy = micro(flow_steps=5).eval()
    calls = {"encode": 0, "decoder": 0}
    encode, net = policy.encode, policy.head.net.forward

    def count(name, fn):
        def wrapped(*a, **k):
            calls[name] += 1
            return fn(*a, **k)
        return wrapped

    monkeypatch.setattr(policy, "encode", count("encode", encode))
    monkeypatch.setattr(policy.head.net, "forward", count("decoder", net))
    monkeypatch.setattr(EulerPlan, "__call__", count("decoder", EulerPlan.__call__))  # the batched fast path
    b = batch()
    b.pop("actions")
    policy.predict_action_chunk(b)
    assert calls == {"encode": 1, "decoder": 5}


def synthetic_task(n=32, seed=0):
    """Base velocity = where the object (point cluster) is; arm = keep doing what the history did."""
    g = torch.Generator().manual_seed(seed)
    b = random_batch(n, S=37, img=28, N=128, seed=seed)
    centre = torch.rand(n, 2, generator=g) * 1.6 - 0.8
    cloud = torch.randn(n, 128, 3, generator=g) * 0.05
    cloud[..., :2] += centre[:, None]
    b["point_cloud"], b["point_mask"] = cloud, torch.ones(n, 128, dtype=torch.bool)
    b["history_mask"] = torch.ones(n, 8, dtype=torch.bool)
    actions = torch.zeros(n, 8, 13)
    actions[..., 11:13] = centre[:, None]
    actions[..., :7] = b["action_history"][:, -1:, :7]
    b["actions"] = actions
    return b


@pytest.mark.slow
@pytest.mark.parametrize("decoder", ["dcfm", "shared"])
def test_learns_an_action_that_depends_on_points_and_history(decoder):
    """Tolerance: after 250 steps, sampled base and arm actions each have mean abs error < 50 % of the
    predict-the-mean error (measured: ~36 % for both)."""
    data = synthetic_task()
    policy = micro(decoder=decoder, flow_steps=10)
    opt = torch.optim.Adam(policy.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for step in range(250):
        idx = torch.randperm(32, generator=g)[:16]
        loss, _ = policy({k: v[idx] for k, v in data.items()}, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-20:]) / 20 < 0.5 * sum(losses[:20]) / 20
    policy.eval()
    obs = {k: v for k, v in data.items() if k != "actions"}
    pred = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    target = data["actions"]
    for idx in ([11, 12], list(range(7))):  # base follows the point cloud, arm follows the history
        err = (pred[..., idx] - target[..., idx]).abs().mean()
        baseline = (target[..., idx] - target[..., idx].mean(0, keepdim=True)).abs().mean()
        assert err < 0.5 * baseline, (idx, err.item(), baseline.item())


@pytest.mark.parametrize("decoder", ["dcfm", "dense"])
def test_global_cond_makes_the_chunk_depend_on_proprio_directly(decoder):
    b = batch()
    b.pop("actions")
    policy = micro(global_cond=True, adaln=False, decoder=decoder, flow_temperature=0.0).eval()
    enc = policy.encode(b, policy._normalized(b))
    assert enc["glob"].shape == (2, 64)
    moved = dict(b, proprio=b["proprio"] + 1.0)
    assert not torch.allclose(policy.predict_action_chunk(b), policy.predict_action_chunk(moved))
    loss, _ = micro(global_cond=True, adaln=False, decoder=decoder)(batch())
    assert torch.isfinite(loss)
    paper = micro(adaln=False)  # the paper's conditioning: c by cross-attention only
    assert paper.encode(b, paper._normalized(b))["glob"] is None


def test_sample_prediction_trains_and_predicts_and_bad_names_are_errors():
    loss, logs = micro(flow_prediction="sample")(batch())
    assert torch.isfinite(loss) and "loss/flow_base" in logs
    b = batch()
    b.pop("actions")
    out = micro(flow_prediction="sample").eval().predict_action_chunk(b)
    assert out.shape == (2, 8, 13) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="prediction"):
        micro(flow_prediction="noise")


def test_without_intent_token_the_history_reaches_the_decoder_only_through_the_scale_weights():
    b = batch()
    b.pop("actions")
    kept, dropped = micro(intent_token=True), micro(intent_token=False)
    n_kept = kept.encode(b, kept._normalized(b))["cond"].shape[1]
    assert dropped.encode(b, dropped._normalized(b))["cond"].shape[1] == n_kept - 1
    # With fixed weights nothing else carries the history, so the chunk cannot depend on it (adaLN off: its
    # zero-initialised gates would hide the dependence at initialisation).
    policy = micro(intent_token=False, adaln=False, scale_weights="fixed_uniform",
                   flow_temperature=0.0).eval()
    other = dict(b, action_history=b["action_history"].flip(1) * -1)
    assert torch.equal(policy.predict_action_chunk(b), policy.predict_action_chunk(other))
    with_token = micro(intent_token=True, adaln=False, scale_weights="fixed_uniform",
                       flow_temperature=0.0).eval()
    assert not torch.allclose(with_token.predict_action_chunk(b), with_token.predict_action_chunk(other))


def test_proprio_dims_select_what_the_policy_reads(tmp_path):
    b = batch()
    b.pop("actions")
    keep = list(range(15)) + list(range(30, 37))  # Fetch: qpos and tcp pose, not qvel (15..29)
    policy = micro(proprio_dims=keep, adaln=False, flow_temperature=0.0).eval()  # 0 gates hide inputs at init
    assert policy.config.proprio_dims == tuple(keep) and policy.proprio_in.in_features == len(keep)
    velocity, position = b["proprio"].clone(), b["proprio"].clone()
    velocity[:, 15:30] += 5.0
    position[:, 0] += 5.0
    out = policy.predict_action_chunk(b)
    assert torch.equal(out, policy.predict_action_chunk(dict(b, proprio=velocity)))
    assert not torch.allclose(out, policy.predict_action_chunk(dict(b, proprio=position)))
    loaded = type(policy).load(policy.save(tmp_path / "p")).eval()
    assert loaded.config.proprio_dims == tuple(keep) and torch.equal(out, loaded.predict_action_chunk(b))
    for bad in ([0, 37], [], [3, 3]):
        with pytest.raises(ValueError, match="proprio_dims"):
            micro(proprio_dims=bad)


def _kinematic_batch(base=(0.0, 0.0), arm=0.0, gripper=None):
    b = batch(B=1)
    h = torch.zeros(1, 8, 13)
    h[..., 7] = 1.0  # Fetch's gripper is an absolute target: held open, it is no motion
    h[..., 11], h[..., 12] = base
    h[..., 0] = arm
    if gripper is not None:
        h[0, :, 7] = torch.tensor(gripper)
    b["action_history"], b["history_mask"] = h, torch.ones(1, 8, dtype=torch.bool)
    return b


@pytest.mark.parametrize("case,expect", [
    ({}, "uniform"),
    ({"base": (0.8, 0.0)}, 2),  # driving -> D
    ({"arm": 0.3}, 0),  # arm only -> S
    ({"gripper": [1.0, 1.0, 1.0, -1.0, -1.0, -1.0, 1.0, 1.0]}, "not_D"),
])
def test_kinematic_target_through_forward_with_an_asymmetric_normaliser(case, expect):
    """w* from the raw history: min/max normalisation maps 0 away from 0, which must not count as motion."""
    policy = micro()
    low, high = [-0.3] * 13, [0.9] * 13
    low[11], high[11] = -0.2, 1.0
    policy.set_normalization({"action_low": low, "action_high": high, "proprio_mean": [0.1] * 37,
                              "proprio_std": [0.5] * 37})
    w = policy(_kinematic_batch(**case))[1]["w_star"][0]
    if expect == "uniform":
        assert torch.allclose(w, torch.full((3,), 1 / 3))
    elif expect == "not_D":
        assert w[2] < w[0]
    else:
        assert w.argmax() == expect and w[expect] > 0.9


def test_adaln_and_several_flow_samples_train_and_round_trip(tmp_path):
    from incom.policies import Policy
    policy = micro(adaln=True, flow_samples=3)
    loss, logs = policy(batch())
    loss.backward()
    assert torch.isfinite(loss) and logs["loss/flow"] > 0
    policy.eval()
    obs = batch(seed=2)
    obs.pop("actions")
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    policy.save(tmp_path / "p")
    b = Policy.load(tmp_path / "p").predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)


def test_forward_runs_under_cpu_bf16_autocast():
    """``incom train --mixed-precision bf16`` on a CPU: the sparse convs run in fp32, the rest in bf16."""
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = micro()(batch())
    loss.backward()
    assert torch.isfinite(loss)


def test_flow_time_reaches_the_head_and_bad_names_are_errors():
    policy = micro(flow_time="beta")
    assert policy.head.time == "beta"
    loss, _ = policy(batch())
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="flow_time"):
        micro(flow_time="logit")
