"""The sparse encoder's index plan: per-sample plans merge into the batch's, and the encoder's numbers do not
depend on where the plan was made."""

import pytest
import torch

from incom.batch import PLAN_POINTS, PLAN_PREFIX, BatchSpec, validate_batch
from incom.model import point_plan, sparse_conv
from incom.model.point_plan import PLAN_KEYS, PointPlanner, batch_plan, level_key, merge_plans
from incom.model.points import SparsePointEncoder
from incom.testing import random_batch

VS = 0.25


def cloud(B=4, N=300, seed=0):
    """Clouds with padding, one sample much sparser (another voxel count), one spread wider (more voxels)."""
    b = random_batch(B, N=N, seed=seed)
    pc, rgb, mask = b["point_cloud"], b["point_rgb"], b["point_mask"]
    mask[1, 40:] = False
    pc[2] = pc[2] * 2.5
    return pc, rgb, mask


def per_sample(planner: PointPlanner, pc, mask) -> dict:
    """Each sample planned alone, as a dataset does, then merged as the DataLoader's collate does."""
    samples = [{"point_cloud": c, "point_mask": m, "proprio": torch.zeros(2)} for c, m in zip(pc, mask)]
    return batch_plan(planner.collate([planner(s) for s in samples]))


def assert_plans_equal(a: dict, b: dict) -> None:
    assert set(a) == set(b) == set(PLAN_KEYS)
    for key in PLAN_KEYS:
        assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


@pytest.mark.parametrize("max_tokens,select", [(40, "morton"), (40, "fps"), (None, "morton"), (3, "fps")])
def test_merged_per_sample_plans_equal_the_batch_plan(max_tokens, select):
    pc, _, mask = cloud()
    planner = PointPlanner(VS, max_tokens, select)
    direct = planner.plan(pc, mask)
    counts = torch.bincount(direct[level_key("coords", 0)][:, 0])
    assert len(set(counts.tolist())) == 4  # every sample has its own voxel count
    if max_tokens == 40:  # the cap cuts some samples and not others, so the token rows are padded
        kept = direct[level_key("token_mask", 0)].sum(1)
        assert (kept == 40).any() and (kept < 40).any()
    assert_plans_equal(per_sample(planner, pc, mask), direct)


def test_near_levels_merge_too_and_keep_the_voxels_nearest_the_anchor():
    pc, _, mask = cloud()
    anchor = torch.tensor([[0.2, 0.1, 0.0], [-0.3, 0.0, 0.2], [0.0, 0.0, 0.0], [1.0, -1.0, 0.5]])
    planner = PointPlanner(VS, 10, "morton", near_levels=2, anchor_dims=(1, 2, 3))
    samples = [{"point_cloud": c, "point_mask": m, "proprio": torch.cat((torch.zeros(1), a))}
               for c, m, a in zip(pc, mask, anchor)]
    direct = planner.plan(pc, mask, anchor)
    assert_plans_equal(batch_plan(planner.collate([planner(s) for s in samples])), direct)
    for level in range(3):
        coords, sites = direct[level_key("coords", level)], direct[level_key("tokens", level)]
        centre = (coords[:, 1:].float() + 0.5) * VS * 2 ** level
        for i in range(4):
            d = (centre[coords[:, 0] == i] - anchor[i]).norm(dim=-1)
            kept = (centre[sites[i]] - anchor[i]).norm(dim=-1)
            if level < 2:  # nearest first, and no voxel left out is nearer
                assert torch.equal(kept, kept.sort().values) and kept.max() <= d.sort().values[9] + 1e-6
    with pytest.raises(ValueError, match="anchor"):
        planner.plan(pc, mask)
    with pytest.raises(ValueError, match="anchor_dims"):
        PointPlanner(VS, 10, near_levels=1)


def test_merging_sub_batches_of_any_size():
    pc, _, mask = cloud(B=5)
    planner = PointPlanner(VS, 16, "morton")
    parts = [planner.plan(pc[a:b], mask[a:b]) for a, b in ((0, 2), (2, 3), (3, 5))]
    assert_plans_equal(merge_plans(parts), planner.plan(pc, mask))


def test_kernel_map_pairs_are_one_segment_per_offset():
    pc, _, mask = cloud()
    plan = per_sample(PointPlanner(VS, 40), pc, mask)
    pairs, counts = plan[level_key("pairs", 0)], plan[level_key("offset_pairs", 0)]
    offset = torch.repeat_interleave(torch.arange(26), counts)
    coords = plan[level_key("coords", 0)]
    taps = torch.tensor([d for d in [(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)]
                         if d != (0, 0, 0)])
    # the in site is the out site's neighbour at that segment's offset, in the same sample
    assert torch.equal(coords[pairs[0], 1:] - coords[pairs[1], 1:], taps[offset])
    assert torch.equal(coords[pairs[0], 0], coords[pairs[1], 0])
    assert counts.sum() == pairs.shape[1] > 0


def encoder(**kw) -> SparsePointEncoder:
    torch.manual_seed(0)
    return SparsePointEncoder(**{"out_dim": 24, "channels": (8, 12, 16), "voxel_size": VS, "max_tokens": 40,
                                 **kw})


@pytest.mark.parametrize("select", ["morton", "fps"])
def test_encoder_same_numbers_and_gradients_with_a_merged_plan(select, monkeypatch):
    pc, rgb, mask = cloud()
    enc = encoder(token_select=select)
    plan = per_sample(enc.planner, pc, mask)

    def run(**kw):
        enc.zero_grad()
        out = enc(pc, rgb, mask, **kw)
        sum((t.feats * torch.linspace(-1, 1, t.feats.shape[-1])).sum() for t in out).backward()
        return out, {n: p.grad.clone() for n, p in enc.named_parameters()}

    ref, ref_grads = run()

    def no_index_work(*_, **__):
        raise AssertionError("index work inside the step despite a plan")

    for module, name in ((sparse_conv, "voxel_map"), (sparse_conv, "kernel_pairs"), (sparse_conv, "cell_map"),
                         (point_plan, "select_sites"), (point_plan, "voxel_map"),
                         (point_plan, "kernel_pairs"), (point_plan, "cell_map")):
        monkeypatch.setattr(module, name, no_index_work)
    got, grads = run(plan=plan)
    for a, b in zip(ref, got):
        assert torch.equal(a.feats, b.feats) and torch.equal(a.pos, b.pos) and torch.equal(a.mask, b.mask)
    for name, g in ref_grads.items():
        assert torch.equal(g, grads[name]), name


def test_empty_clouds_and_incomplete_plans_raise():
    pc, _, mask = cloud()
    planner = PointPlanner(VS, 40)
    with pytest.raises(ValueError, match="point_cloud is empty \\(no point"):
        planner({"point_cloud": pc[0], "point_mask": torch.zeros(pc.shape[1], dtype=torch.bool)})
    mask[3] = False
    with pytest.raises(ValueError, match="point_cloud is empty for sample 3"):
        planner.plan(pc, mask)
    with pytest.raises(ValueError, match="point_cloud is empty for sample 3"):
        encoder()(pc, torch.rand_like(pc), mask)
    mask[3] = True
    plan = planner.plan(pc, mask)
    plan.pop(level_key("down", 1))
    with pytest.raises(ValueError, match="point plan lacks"):
        encoder()(pc, torch.rand_like(pc), mask, plan=plan)
    with pytest.raises(ValueError, match="token_select"):
        PointPlanner(VS, 40, "random")


def test_collate_without_plans_and_refuses_a_mix():
    planner = PointPlanner(VS, 8)
    plain = [{"point_cloud": torch.rand(20, 3), "proprio": torch.zeros(2)} for _ in range(2)]
    batch = planner.collate(plain)
    assert batch["point_cloud"].shape == (2, 20, 3) and batch_plan(batch) is None
    with pytest.raises(ValueError, match="some samples carry a point plan"):
        planner.collate([planner(plain[0]), plain[1]])
    assert planner({"proprio": torch.zeros(2)}).keys() == {"proprio"}  # no cloud, nothing to plan


def test_validate_batch_takes_a_plan_of_its_own_points_only():
    b = random_batch(3, N=200, seed=1)
    b["point_mask"][2, 20:] = False
    spec = BatchSpec(action_dim=13, horizon=8, history=8, proprio_dim=32, cameras=("cam0", "cam1"))
    planned = b | PointPlanner(VS, 16).plan(b["point_cloud"], b["point_mask"])
    assert validate_batch(planned, spec, train=True) == 3
    with pytest.raises(ValueError, match="must be an integer tensor"):
        validate_batch(planned | {level_key("tokens", 0): planned[level_key("tokens", 0)].float()}, spec)
    other = b["point_mask"].clone()
    other[0, :10] = False  # a plan of another cloud's valid points
    stale = b | PointPlanner(VS, 16).plan(b["point_cloud"], other)
    with pytest.raises(ValueError, match="does not plan this batch's valid points"):
        validate_batch(stale, spec)
    with pytest.raises(ValueError, match="missing from the batch's point plan"):
        validate_batch({k: v for k, v in planned.items() if k != PLAN_POINTS}, spec)
    assert all(k.startswith(PLAN_PREFIX) for k in PLAN_KEYS)
