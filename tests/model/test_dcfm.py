import pytest
import torch

from incom.layout import FETCH
from incom.model.dcfm import DCFMDecoder, TrendToken
from incom.model.flow import FlowHead, branch_mse, flow_path

B, TP, D = 2, 8, 32


def inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, TP, 13, generator=g), torch.rand(B, generator=g),
            torch.randn(B, 5, D, generator=g), torch.ones(B, 5, dtype=torch.bool))


def decoder(**kw):
    torch.manual_seed(0)
    return DCFMDecoder(FETCH, TP, dim=D, heads=4, blocks=2, **kw)


def base_grad_through_arm_loss(stop_gradient: bool) -> float:
    dec = decoder(stop_gradient=stop_gradient)
    a, t, c, m = inputs()
    v = dec(a, t, c, m)
    v[..., list(FETCH.arm)].pow(2).sum().backward()
    return sum(p.grad.abs().sum().item() for p in dec.base.parameters() if p.grad is not None)


def test_stop_gradient_blocks_arm_loss_from_base_branch():
    assert base_grad_through_arm_loss(stop_gradient=True) == 0.0
    assert base_grad_through_arm_loss(stop_gradient=False) > 0.0


def dependence(dec):
    """(does base output change with arm input, does arm output change with base input)."""
    a, t, c, m = inputs()
    v = dec(a, t, c, m)
    a_arm, a_base = a.clone(), a.clone()
    a_arm[..., list(FETCH.arm)] += 1.0
    a_base[..., list(FETCH.base)] += 1.0
    base_moves = not torch.allclose(v[..., list(FETCH.base)], dec(a_arm, t, c, m)[..., list(FETCH.base)])
    arm_moves = not torch.allclose(v[..., list(FETCH.arm)], dec(a_base, t, c, m)[..., list(FETCH.arm)])
    return base_moves, arm_moves


@pytest.mark.parametrize("mode,expected", [("dcfm", (True, True)), ("unidirectional", (False, True)),
                                           ("sequential", (False, True)), ("shared", (True, True))])
def test_information_flow_per_mode(mode, expected):
    assert dependence(decoder(mode=mode).eval()) == expected


def test_trend_token_switch():
    assert any(isinstance(m, TrendToken) for m in decoder().modules())
    dec = decoder(trend_token=False)
    assert not any(isinstance(m, TrendToken) for m in dec.modules())
    assert dependence(dec.eval()) == (True, True)  # still exchanges, through the action tokens
    assert not hasattr(decoder(mode="shared"), "base")


def test_unknown_mode():
    with pytest.raises(ValueError, match="decoder mode"):
        decoder(mode="nope")


def test_flow_path_and_target():
    a0, a1 = torch.zeros(1, 2, 3), torch.ones(1, 2, 3)
    a_t, u = flow_path(a0, a1, torch.tensor([0.25]))
    assert torch.allclose(a_t, torch.full_like(a_t, 0.25)) and torch.equal(u, a1 - a0)


class ConstantVelocity(torch.nn.Module):
    def __init__(self, target):
        super().__init__()
        self.target = target

    def forward(self, a_t, t, cond, cond_mask):
        # The exact flow toward `target` from a_t at time t: (target - a_t) / (1 - t).
        return (self.target - a_t) / (1 - t.view(-1, 1, 1))


def test_euler_reaches_the_target_for_a_straight_flow():
    target = torch.randn(B, TP, 13)
    head = FlowHead(ConstantVelocity(target), FETCH, TP, steps=10)
    out = head.sample(torch.zeros(B, 1, D), torch.ones(B, 1, dtype=torch.bool), noise=torch.randn(B, TP, 13))
    assert torch.allclose(out, target, atol=1e-5)


def test_flow_loss_weighs_every_element_equally_and_respects_mask():
    """Eq. 7: one base element's error counts as much as one arm element's (11 arm dims, 2 base dims)."""
    pred, target = torch.zeros(1, 2, 13), torch.zeros(1, 2, 13)
    target[0, 0, 11:] = 2.0  # base error 4 on both base elements of step 0
    target[0, 1, :11] = 100.0  # huge arm error on a padded step
    mask = torch.tensor([[True, False]])
    loss, parts = branch_mse(pred, target, FETCH, mask)
    assert parts["base"].item() == pytest.approx(2 * 4.0 / 13) and parts["arm"].item() == 0.0
    assert loss.item() == pytest.approx(8.0 / 13)
    arm_err = torch.zeros(1, 2, 13)
    arm_err[0, 0, 0:2] = 2.0  # the same error on two arm elements instead
    assert branch_mse(pred, arm_err, FETCH, mask)[0].item() == pytest.approx(loss.item())


def test_cached_attention_equals_nn_multihead_attention():
    from incom.model.dcfm import attend, attend_folded, project_kv, self_attend

    torch.manual_seed(0)
    mha = torch.nn.MultiheadAttention(D, 4, batch_first=True)
    x, ctx = torch.randn(B, 3, D), torch.randn(B, 6, D)
    mask = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])
    ref = mha(x, ctx, ctx, key_padding_mask=~mask, need_weights=False)[0]
    assert torch.allclose(attend(mha, x, project_kv(mha, ctx), mask), ref, atol=1e-5)
    assert torch.allclose(self_attend(mha, x), mha(x, x, x, need_weights=False)[0], atol=1e-5)
    xs = torch.randn(3 * B, 3, D)  # three query rows per context row, folded
    ref = mha(xs, ctx.repeat_interleave(3, 0), ctx.repeat_interleave(3, 0),
              key_padding_mask=~mask.repeat_interleave(3, 0), need_weights=False)[0]
    assert torch.allclose(attend_folded(mha, xs, project_kv(mha, ctx), mask, 3), ref, atol=1e-5)


def test_prepared_conditioning_gives_the_same_velocity():
    dec = decoder().eval()
    a, t, c, m = inputs()
    assert torch.allclose(dec(a, t, c, m), dec(a, t, c, m, ctx=dec.prepare(c, m)), atol=1e-6)


def test_flow_temperature_scales_the_initial_noise():
    torch.manual_seed(0)
    net = decoder().eval()
    c, m = torch.randn(B, 5, D), torch.ones(B, 5, dtype=torch.bool)
    cold = FlowHead(net, FETCH, TP, steps=4, temperature=0.0)
    from_zero = cold.sample(c, m, noise=torch.zeros(B, TP, 13))
    for seed in (1, 2):  # deterministic: the generator no longer matters
        assert torch.equal(cold.sample(c, m, generator=torch.Generator().manual_seed(seed)), from_zero)
    warm = FlowHead(net, FETCH, TP, steps=4, temperature=1.0)
    g = lambda s: torch.Generator().manual_seed(s)
    assert not torch.allclose(warm.sample(c, m, generator=g(1)), warm.sample(c, m, generator=g(2)))
    half = FlowHead(net, FETCH, TP, steps=4, temperature=0.5)
    assert torch.allclose(half.sample(c, m, generator=g(1)), warm.sample(c, m, noise=0.5 * torch.randn(
        B, TP, 13, generator=g(1))))
    with pytest.raises(ValueError, match="temperature"):
        FlowHead(net, FETCH, TP, temperature=-0.1)


@pytest.mark.parametrize("mode", ["dcfm", "shared", "sequential"])
def test_global_cond_reaches_every_mode_and_must_match_the_build(mode):
    a, t, c, m = inputs()
    g = torch.randn(B, D)
    dec = decoder(mode=mode, global_cond=True).eval()
    assert not torch.allclose(dec(a, t, c, m, glob=g), dec(a, t, c, m, glob=g + 1.0))
    with pytest.raises(ValueError, match="global_cond"):
        dec(a, t, c, m)
    with pytest.raises(ValueError, match="global_cond"):
        decoder(mode=mode)(a, t, c, m, glob=g)


def test_flow_head_passes_glob_to_the_net():
    a, _, c, m = inputs()
    head = FlowHead(decoder(global_cond=True), FETCH, TP, steps=3, temperature=0.0)
    g = torch.randn(B, D)
    assert not torch.allclose(head.sample(c, m, glob=g), head.sample(c, m, glob=-g))
    loss, _ = head.loss(c, m, a, glob=g, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)


class CleanChunk(torch.nn.Module):
    """A sample-predicting net that always knows the answer: the sampler must land on it from any start."""

    def __init__(self, target):
        super().__init__()
        self.target = target

    def forward(self, a_t, t, cond, cond_mask):
        return self.target.expand_as(a_t)


def test_sample_prediction_integrates_to_the_predicted_chunk_and_regresses_it():
    target = torch.randn(1, TP, 13)
    head = FlowHead(CleanChunk(target), FETCH, TP, steps=10, prediction="sample")
    _, _, c, m = inputs()
    out = head.sample(c, m, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(out, target.expand(B, -1, -1), atol=1e-5)
    loss, _ = head.loss(c, m, target.expand(B, -1, -1).clone())
    assert loss.item() < 1e-10  # the loss is on the chunk itself, not the velocity
    head_v = FlowHead(CleanChunk(target), FETCH, TP, prediction="velocity")
    loss_v, _ = head_v.loss(c, m, target.expand(B, -1, -1))
    assert loss_v.item() > 0.1
    with pytest.raises(ValueError, match="prediction"):
        FlowHead(CleanChunk(target), FETCH, TP, prediction="epsilon")


@pytest.mark.parametrize("mode", ["dcfm", "shared", "sequential"])
def test_adaln_modulates_every_mode_and_starts_as_identity_blocks(mode):
    a, t, c, m = inputs()
    g = torch.randn(B, D)
    dec = decoder(mode=mode, adaln=True).eval()
    branches = dec.branches()
    out = dec(a, t, c, m, glob=g)
    assert torch.allclose(out, dec(a, t, c, m, glob=g + 1.0))  # zero-initialised gates: blocks are identities
    for b in branches:
        for blk in b.blocks:
            torch.nn.init.normal_(blk.ada[1].weight, std=0.1)
    assert not torch.allclose(dec(a, t, c, m, glob=g), dec(a, t, c, m, glob=g + 1.0))
    assert not torch.allclose(dec(a, t, c, m, glob=g), dec(a, t + 0.3, c, m, glob=g))  # time reaches blocks
    with pytest.raises(ValueError, match="adaln"):
        dec(a, t, c, m)


def test_batched_key_value_projection_equals_per_block():
    from incom.model.dcfm import project_kv, project_kv_blocks
    dec = decoder()
    _, _, c, _ = inputs()
    attns = [blk.cross_attn for blk in dec.base.blocks]
    for (k1, v1), mha in zip(project_kv_blocks(attns, c), attns):
        k2, v2 = project_kv(mha, c)
        assert torch.allclose(k1, k2, atol=1e-6) and torch.allclose(v1, v2, atol=1e-6)


@pytest.mark.parametrize("mode,adaln", [("dcfm", True), ("dcfm", False), ("shared", False),
                                        ("sequential", True), ("unidirectional", False)])
def test_several_flow_samples_share_the_observation_and_are_each_a_flow_loss(mode, adaln):
    """k draws per observation: the loss (and its gradients) are those of k single-draw losses on the
    repeated batch, though the draws' queries are folded onto one copy of the conditioning."""
    a, _, c, m = inputs()
    m[1, 3:] = False  # a padded conditioning: the fold must keep each sample's own mask
    glob = torch.randn(B, D) if adaln else None
    net = decoder(mode=mode, adaln=adaln)
    rep = lambda x: None if x is None else x.repeat_interleave(3, dim=0)

    def loss_and_grads(head, *args):
        net.zero_grad()
        loss, _ = head.loss(*args[:3], generator=torch.Generator().manual_seed(5), glob=args[3])
        loss.backward()
        return loss, {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}

    loss, grads = loss_and_grads(FlowHead(net, FETCH, TP, samples=3), c, m, a, glob)
    ref, ref_grads = loss_and_grads(FlowHead(net, FETCH, TP, samples=1), rep(c), rep(m), rep(a), rep(glob))
    assert torch.allclose(loss, ref, atol=1e-5)
    assert grads.keys() == ref_grads.keys() and any("cross_attn" in n for n in grads)
    for name, g in ref_grads.items():
        torch.testing.assert_close(grads[name], g, rtol=1e-4, atol=1e-6, msg=name)
    with pytest.raises(ValueError, match="samples"):
        FlowHead(net, FETCH, TP, samples=0)


@pytest.mark.parametrize("adaln,global_cond", [(True, False), (False, False), (False, True)])
def test_euler_plan_equals_the_per_step_decoder(adaln, global_cond, monkeypatch):
    dec = decoder(adaln=adaln, global_cond=global_cond)
    with torch.no_grad():
        for p in dec.parameters():  # away from adaLN-Zero's zero init, so every modulation path matters
            p.normal_(0, 0.3)
    head = FlowHead(dec, FETCH, TP, steps=5).eval()
    _, _, cond, mask = inputs()
    mask[1, 3:] = False
    glob = torch.randn(B, D) if adaln or global_cond else None
    noise = torch.randn(B, TP, 13)
    with torch.no_grad():
        assert dec.euler_plan(dec.prepare(cond, mask), 5, glob) is not None
        fast = head.sample(cond, mask, noise=noise, glob=glob)
        monkeypatch.setattr(DCFMDecoder, "euler_plan", lambda self, *a: None)
        slow = head.sample(cond, mask, noise=noise, glob=glob)
    assert slow.abs().max() > 1.0
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-5)


def test_euler_plan_follows_weight_updates_and_skips_other_modes():
    dec = decoder(adaln=True)
    head = FlowHead(dec, FETCH, TP, steps=3).eval()
    _, _, cond, mask = inputs()
    glob, noise = torch.randn(B, D), torch.randn(B, TP, 13)
    with torch.no_grad():
        before = head.sample(cond, mask, noise=noise, glob=glob)
        dec.base.blocks[0].ada[1].bias.add_(0.5)  # in place, like an optimiser step: the stacked copy follows
        after = head.sample(cond, mask, noise=noise, glob=glob)
    assert not torch.allclose(before, after)
    with torch.no_grad():
        for mode in ("shared", "sequential", "unidirectional"):
            other = decoder(mode=mode)
            assert other.euler_plan(other.prepare(cond, mask), 3, None) is None
        assert decoder(trend_token=False).euler_plan(dec.prepare(cond, mask), 3, None) is None
    assert dec.euler_plan(dec.prepare(cond, mask), 3, glob) is None  # autograd on: the generic path


def test_exchange_is_real_cross_attention_over_the_other_branch():
    """Each branch attends to the other's whole detached sequence: query/key sides learn, tokens differ."""
    dec = decoder()
    a, t, c, m = inputs()
    dec(a, t, c, m).pow(2).sum().backward()
    D_ = dec.dim
    for blk in (*dec.base.blocks, *dec.arm.blocks):
        assert blk.x_attn.in_proj_weight.grad[:2 * D_].abs().sum() > 0  # query and key projections
        assert blk.n_x.weight.grad.abs().sum() > 0 and blk.n_kv.weight.grad.abs().sum() > 0
    blk = dec.arm.blocks[0]
    with torch.no_grad():
        xb = torch.randn(B, TP + 1, D)
        xa = torch.randn(B, TP + 1, D)
        delta = blk.exchange(xa, xb) - xa
    assert not torch.allclose(delta[:, 1:], delta[:, :1].expand_as(delta[:, 1:]), atol=1e-5)


def test_mean_of_draws_is_the_mean_of_single_samples_from_the_same_noise():
    dec = decoder().eval()
    _, _, cond, mask = inputs()
    k = 3
    head = FlowHead(dec, FETCH, TP, steps=4, temperature=0.6, draws=k).eval()
    single = FlowHead(dec, FETCH, TP, steps=4, temperature=0.6).eval()
    mean = head.sample(cond, mask, generator=torch.Generator().manual_seed(1))
    noise = 0.6 * torch.randn(B * k, TP, 13, generator=torch.Generator().manual_seed(1))
    each = single.sample(cond.repeat_interleave(k, 0), mask.repeat_interleave(k, 0), noise=noise)
    torch.testing.assert_close(mean, each.unflatten(0, (B, k)).mean(1), rtol=1e-5, atol=1e-5)
    assert not torch.allclose(mean, each[::k], atol=1e-4)  # a mean, not the first draw


class RecordTime(torch.nn.Module):
    """Returns zeros and keeps the flow times the loss drew."""

    def forward(self, a_t, t, cond, cond_mask):
        self.t = t
        return torch.zeros_like(a_t)


def test_beta_flow_time_favours_the_noisy_end_and_uniform_is_unchanged():
    n = 20000
    g = torch.Generator().manual_seed(0)
    beta = FlowHead(RecordTime(), FETCH, TP, time="beta").draw_time(n, g, "cpu")
    uniform = FlowHead(RecordTime(), FETCH, TP).draw_time(n, torch.Generator().manual_seed(0), "cpu")
    assert torch.equal(uniform, torch.rand(n, generator=torch.Generator().manual_seed(0)))
    assert 0 <= beta.min() and beta.max() <= 0.999
    # 1 - t / 0.999 ~ Beta(1.5, 1): mean 0.6, so t's mean is 0.999 * 0.4; P(t < 0.5) = 1 - 0.5^1.5 ~ 0.65.
    assert abs(beta.mean().item() - 0.3996) < 0.01
    assert abs((beta < 0.5 * 0.999).float().mean().item() - (1 - 0.5 ** 1.5)) < 0.01
    net = RecordTime()
    head = FlowHead(net, FETCH, TP, time="beta")
    _, _, c, m = inputs()
    actions = torch.randn(B, TP, 13)
    head.loss(c, m, actions, generator=torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(1)
    torch.randn(actions.shape, generator=g)  # the loss draws a0 first, then t
    assert torch.equal(net.t, head.draw_time(B, g, "cpu"))
    with pytest.raises(ValueError, match="flow time"):
        FlowHead(RecordTime(), FETCH, TP, time="logit")
