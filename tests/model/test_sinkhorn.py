"""Sinkhorn to a tolerance: converged on the peaked maps training produces, cheap on flat ones, any dtype."""

import pytest
import torch

from incom.model import sinkhorn as sk
from incom.model.darm import DARM, DARMConfig
from incom.model.posenc import PositionEncoder
from incom.model.sinkhorn import MIN_EPS, sinkhorn
from incom.model.tokens import TokenSet


def affinity_cost(shape, sharpness, seed=0):
    """C = 1 - softmax(A_geo) as DARM builds it; sharpness 10: one patch per voxel, as trained maps."""
    g = torch.Generator().manual_seed(seed)
    return 1 - (sharpness * torch.randn(*shape, generator=g)).softmax(-1)


def reference(cost, eps, rows=None, cols=None):
    """The converged float64 plan (1e-9: a million times tighter than the default tolerance)."""
    plan, err = sinkhorn(cost.double(), rows, cols, eps=eps, iters=100_000, tol=1e-9)
    assert err <= 1e-9
    return plan


def row_targets(plan):
    return plan / plan.sum(-1, keepdim=True).clamp_min(1e-30)


def assert_marginals(plan, rows, cols, tol, col_tol=1e-4):
    for b in range(plan.shape[0]):
        n, m = int(rows[b].sum()), int(cols[b].sum())
        assert (plan[b].sum(1)[rows[b]] * n - 1).abs().max() <= tol
        assert torch.allclose(plan[b].sum(0)[cols[b]] * m, torch.ones(m, dtype=plan.dtype), atol=col_tol)
        assert plan[b, ~rows[b]].abs().sum() == 0 and plan[b][:, ~cols[b]].abs().sum() == 0


def masks(B, N, M):
    """All valid, but item 1 (when there is one) has padded voxels and a camera without patches."""
    rows, cols = torch.ones(B, N, dtype=torch.bool), torch.ones(B, M, dtype=torch.bool)
    rows[1:, N * 2 // 3:] = False
    cols[1:, M // 2:] = False
    return rows, cols


@pytest.mark.parametrize("shape, sharpness, eps", [((2, 96, 72), 10, 0.05), ((1, 256, 256), 3, 0.05),
                                                   ((2, 96, 72), 10, MIN_EPS)])
def test_peaked_maps_converge_to_the_float64_plan(shape, sharpness, eps):
    cost, (rows, cols) = affinity_cost(shape, sharpness), masks(*shape)
    plan, err = sinkhorn(cost, rows, cols, eps=eps)
    assert plan.dtype == torch.float32 and err <= 1e-3
    assert_marginals(plan, rows, cols, 1.01e-3)
    ref = reference(cost, eps, rows, cols)
    assert (plan.double() - ref).abs().sum() / ref.sum() < 2e-3
    tv = 0.5 * (row_targets(plan.double()) - row_targets(ref)).abs().sum(-1)[rows]
    assert tv.max() < 5e-3  # the row-normalised target is what L_align reads


def test_twenty_iterations_were_not_enough():
    """The old fixed budget on a peaked map: rows off by over 20 %, now reported rather than hidden."""
    _, err = sinkhorn(affinity_cost((2, 96, 72), 10), iters=20, tol=0)
    assert err > 0.2


def test_flat_maps_stop_after_a_few_iterations(monkeypatch):
    calls = []
    monkeypatch.setattr(sk, "_matvec", lambda m, v, f=sk._matvec: calls.append(1) or f(m, v))
    _, err = sinkhorn(affinity_cost((4, 512, 512), 0.5))
    assert err <= 1e-3 and len(calls) <= 1 + 2 * 5  # the 1000-iteration cap costs flat maps nothing


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-9), (torch.bfloat16, 2e-2), (torch.float16, 5e-3)])
def test_plan_in_the_cost_dtype(dtype, tol):
    cost = affinity_cost((2, 96, 72), 10)
    rows, cols = masks(2, 96, 72)
    plan, err = sinkhorn(cost.to(dtype), rows, cols, tol=min(tol, 1e-3))
    assert plan.dtype == dtype and torch.isfinite(plan).all() and err <= min(tol, 1e-3)
    assert_marginals(plan.double(), rows, cols, tol, max(tol, 1e-4))  # bf16/fp16: the plan's own rounding


def test_under_autocast_the_iterations_stay_float32():
    cost = affinity_cost((2, 96, 72), 10)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        plan, err = sinkhorn(cost)
    assert plan.dtype == torch.float32 and err <= 1e-3
    assert (plan.double() - reference(cost, 0.05)).abs().sum() < 2e-3


def test_items_without_rows_or_columns_get_no_mass():
    cost = affinity_cost((3, 6, 5), 3)
    rows, cols = torch.ones(3, 6, dtype=torch.bool), torch.ones(3, 5, dtype=torch.bool)
    rows[1], cols[2] = False, False
    plan, err = sinkhorn(cost, rows, cols)
    assert torch.isfinite(plan).all() and plan[1:].abs().sum() == 0 and err <= 1e-3
    assert_marginals(plan[:1], rows[:1], cols[:1], 1e-3)


def test_eps_below_the_float32_safe_bound_is_refused():
    with pytest.raises(ValueError, match="sinkhorn_eps"):
        DARMConfig(sinkhorn_eps=MIN_EPS / 2)


def tokens(B, N, D=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TokenSet(torch.randn(B, N, D, generator=g), torch.rand(B, N, 3, generator=g),
                    torch.ones(B, N, dtype=torch.bool))


def test_darm_exposes_the_marginal_error_for_the_logs():
    torch.manual_seed(0)
    darm = DARM(32, DARMConfig(), PositionEncoder(32))
    pts, patches = [tokens(2, 10)] * 3, [tokens(2, 12, seed=1)] * 3
    darm(pts, patches)
    assert darm.sinkhorn_err.dim() == 0 and 0 <= darm.sinkhorn_err <= 1e-3
    capped = DARM(32, DARMConfig(sinkhorn_iters=1), PositionEncoder(32))
    for level in capped.levels:  # a peaked A_geo, as after training
        level.q_geo.weight.data *= 30
    capped(pts, patches)
    assert capped.sinkhorn_err > 1e-3  # the cap reached: the logs show how far off
    darm(pts, patches, with_losses=False)
    assert darm.sinkhorn_err is None


def test_a_policy_training_forward_leaves_the_error_for_its_logs():
    from incom.policies import make_policy
    from incom.testing import random_batch
    torch.manual_seed(0)
    policy = make_policy("incom", "tiny")
    policy(random_batch(2, S=37, N=256))
    assert policy.fusion.sinkhorn_err.dim() == 0 and torch.isfinite(policy.fusion.sinkhorn_err)


def counted(monkeypatch):
    """The iterations each sinkhorn() call runs (two mat-vecs an iteration after the first)."""
    calls = []
    monkeypatch.setattr(sk, "_matvec", lambda m, v, f=sk._matvec: calls.append(1) or f(m, v))
    return lambda: (len(calls) - 1) // 2 + (calls.clear() or 0)


def test_a_sparser_check_runs_on_to_its_next_check_and_is_exactly_that_many_iterations(monkeypatch):
    """What check_every saves a GPU is syncs, not arithmetic: the plan is the one of that many iterations."""
    cost, (rows, cols) = affinity_cost((2, 96, 72), 10), masks(2, 96, 72)
    iterations = counted(monkeypatch)
    _, err = sinkhorn(cost, rows, cols)
    every_one = iterations()
    plan, sparse_err = sinkhorn(cost, rows, cols, check_every=8)
    ran = iterations()
    assert every_one > 8 and ran == -(-every_one // 8) * 8 and sparse_err <= err <= 1e-3
    same, same_err = sinkhorn(cost, rows, cols, iters=ran, tol=0)
    assert torch.equal(plan, same) and torch.equal(sparse_err, same_err)


def test_the_last_iteration_is_always_checked():
    cost = affinity_cost((2, 96, 72), 10)
    _, err = sinkhorn(cost, iters=7, tol=0, check_every=5)
    assert torch.equal(err, sinkhorn(cost, iters=7, tol=0, check_every=1)[1]) and err > 1e-3


def test_check_cadence_defaults_by_device_and_refuses_nonsense():
    assert sk._check_every(None, torch.device("cpu")) == 1
    assert sk._check_every(None, torch.device("cuda")) == sk.ACCELERATOR_CHECK_EVERY > 1
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="check_every"):
            sinkhorn(affinity_cost((1, 4, 5), 1), check_every=bad)
