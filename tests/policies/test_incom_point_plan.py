"""InCoM's loss and gradients are the same whether its batch carries the point plan its dataset made per
sample (as incom train batches it) or the encoder computes the plan in the step (evaluation, the server)."""

import pytest
import torch

from incom.bench import planned_batch
from incom.model.point_plan import PointPlanner, batch_plan
from incom.policies import make_policy
from incom.testing import random_batch


def fitted(**overrides):
    torch.manual_seed(0)
    policy = make_policy("incom", "tiny", **overrides)
    A, S = policy.config.action_dim, policy.config.proprio_dim
    policy.set_normalization({"action_low": [-0.5] * A, "action_high": [1.0] * A,
                              "proprio_mean": [0.1] * S, "proprio_std": [0.7] * S})
    return policy


def loss_and_grads(batch, **overrides):
    policy = fitted(**overrides).train()
    loss, logs = policy(batch, torch.Generator().manual_seed(3))
    loss.backward()
    return loss.detach(), logs, {n: p.grad for n, p in policy.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("near_levels", [0, 2])
def test_tiny_loss_and_gradients_equal_with_the_per_sample_plan(near_levels):
    b = random_batch(3, S=37, N=400, img=56, seed=2)
    b["point_mask"][1, 60:] = False  # a sparse sample: other voxel and token counts than the others
    b["point_cloud"][2] *= 2.0
    over = {"points.near_levels": near_levels}
    planner = fitted(**over).config.batch_spec().sample_plan
    assert planner == PointPlanner(0.06, 32, "morton", near_levels, (30, 31, 32))
    planned = planned_batch(b, planner)
    assert batch_plan(planned) is not None and batch_plan(b) is None
    ref_loss, ref_logs, ref_grads = loss_and_grads(b, **over)
    loss, logs, grads = loss_and_grads(planned, **over)
    torch.testing.assert_close(loss, ref_loss, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(logs["loss/flow"], ref_logs["loss/flow"], rtol=1e-6, atol=1e-7)
    assert grads.keys() == ref_grads.keys() and any(n.startswith("points.") for n in grads)
    for name, g in ref_grads.items():
        torch.testing.assert_close(grads[name], g, rtol=1e-5, atol=1e-7, msg=name)


def test_inference_with_and_without_a_plan_gives_the_same_chunk():
    policy = fitted().eval()
    obs = random_batch(1, S=37, N=300, img=56, seed=4, with_targets=False)
    shape = (1, policy.config.horizon, policy.config.action_dim)
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(1))
    plain = policy.predict_action_chunk(obs, noise=noise)
    planned = planned_batch(obs, policy.config.batch_spec().sample_plan)
    assert torch.equal(policy.predict_action_chunk(planned, noise=noise), plain)


def test_near_levels_keep_the_tokens_nearest_the_gripper_and_follow_it():
    policy = fitted(**{"points.near_levels": 1}).eval()
    b = random_batch(2, S=37, N=400, img=56, seed=5, with_targets=False)
    b["proprio"][0, 30:33] = torch.tensor([0.3, -0.2, 0.1])
    b["proprio"][1, 30:33] = torch.tensor([-0.4, 0.4, 0.0])
    everything = fitted(**{"points.max_tokens": None}).eval().voxel_tokens(b)[0]

    def check_nearest(fine, i):
        tcp = b["proprio"][i, 30:33]
        kept = (fine.pos[i][fine.mask[i]] - tcp).norm(dim=-1)
        all_d = (everything.pos[i][everything.mask[i]] - tcp).norm(dim=-1)
        assert kept.numel() == 32 < all_d.numel()
        assert torch.allclose(kept.sort().values, all_d.sort().values[:32])

    fine = policy.voxel_tokens(b)[0]
    check_nearest(fine, 0)
    check_nearest(fine, 1)
    b["proprio"][0, 30:33] = torch.tensor([-0.4, 0.4, 0.0])  # the gripper moved: so did the kept tokens
    moved = policy.voxel_tokens(b)[0]
    check_nearest(moved, 0)
    assert not torch.equal(moved.pos[0], fine.pos[0]) and torch.equal(moved.pos[1], fine.pos[1])


def test_near_levels_need_the_gripper_position():
    with pytest.raises(ValueError, match="anchor_dims"):
        make_policy("incom", "tiny", **{"points.near_levels": 1, "points.anchor_dims": None})
    with pytest.raises(ValueError, match="near_relative .* needs near_levels"):
        make_policy("incom", "tiny", **{"points.near_relative": True})
    with pytest.raises(ValueError, match="outside the proprio"):
        make_policy("incom", "tiny", **{"points.near_levels": 1, "proprio_dim": 20})
    policy = fitted(**{"points.near_levels": 1})
    b = random_batch(1, S=37, N=100, img=56, with_targets=False)
    del b["proprio"]
    with pytest.raises(ValueError, match="needs its proprio"):
        policy.voxel_tokens(b)


def test_near_relative_tokens_carry_their_position_from_the_gripper():
    policy = fitted(**{"points.near_levels": 1, "points.near_relative": True}).eval()
    b = random_batch(2, S=37, N=300, img=56, seed=6, with_targets=False)
    seen = []
    policy.fusion.pos_encoder.register_forward_hook(lambda _m, args, _out: seen.append(args[0]))
    with torch.no_grad():
        policy.encode(b, policy._normalized(b), with_losses=False)
    levels = policy.voxel_tokens(b)
    tcp = b["proprio"][:, 30:33]
    placed = seen[-3:]  # the last three calls place c's S, M, D tokens
    assert torch.allclose(placed[0], levels[0].pos - tcp[:, None])
    assert torch.allclose(placed[2], levels[2].pos)
