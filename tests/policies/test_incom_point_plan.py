"""InCoM's loss and gradients are the same whether its batch carries the point plan its dataset made per
sample (as incom train batches it) or the encoder computes the plan in the step (evaluation, the server)."""

import torch

from incom.bench import planned_batch
from incom.model.point_plan import PointPlanner, batch_plan
from incom.policies import make_policy
from incom.testing import random_batch


def fitted():
    torch.manual_seed(0)
    policy = make_policy("incom", "tiny")
    A, S = policy.config.action_dim, policy.config.proprio_dim
    policy.set_normalization({"action_low": [-0.5] * A, "action_high": [1.0] * A,
                              "proprio_mean": [0.1] * S, "proprio_std": [0.7] * S})
    return policy


def loss_and_grads(batch):
    policy = fitted().train()
    loss, logs = policy(batch, torch.Generator().manual_seed(3))
    loss.backward()
    return loss.detach(), logs, {n: p.grad for n, p in policy.named_parameters() if p.grad is not None}


def test_tiny_loss_and_gradients_equal_with_the_per_sample_plan():
    b = random_batch(3, S=37, N=400, img=56, seed=2)
    b["point_mask"][1, 60:] = False  # a sparse sample: other voxel and token counts than the others
    b["point_cloud"][2] *= 2.0
    planner = fitted().config.batch_spec().sample_plan
    assert planner == PointPlanner(0.06, 32, "morton")
    planned = planned_batch(b, planner)
    assert batch_plan(planned) is not None and batch_plan(b) is None
    ref_loss, ref_logs, ref_grads = loss_and_grads(b)
    loss, logs, grads = loss_and_grads(planned)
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
