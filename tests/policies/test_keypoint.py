"""InCoM's soft keypoint (``keypoint_target``): a training-only privileged target, read from the points."""

import pytest
import torch

from incom.model.keypoint import UNIT, PointKeypoint
from incom.policies import Policy, make_policy
from incom.testing import random_batch

MICRO = {"dim": 64, "decoder_blocks": 2, "decoder_heads": 4, "vision.hidden_size": 48, "vision.num_heads": 2,
         "vision.num_layers": 3, "vision.levels": (1, 2, 3), "vision.image_size": 28,
         "points.channels": (8, 16, 32), "points.max_tokens": 32, "points.voxel_size": 0.1}

KEY = "goal_pos_wrt_base"
TARGET = f"target/{KEY}"


def policy(**kw):
    torch.manual_seed(0)
    return make_policy("incom", "tiny", **{**MICRO, "keypoint_target": KEY, **kw})


def batch(seed=0, **kw):
    b = random_batch(4, S=37, img=28, N=128, seed=seed, **kw)
    if kw.get("with_targets", True):
        b[TARGET] = b["point_cloud"][:, 3].clone()  # a point of each cloud
    return b


def test_the_keypoint_is_a_weighted_mean_of_valid_points():
    kp = PointKeypoint()
    xyz, rgb = torch.rand(2, 5, 3), torch.rand(2, 5, 3)
    mask = torch.tensor([[True, False, False, False, False], [True] * 5])
    out = kp(xyz, rgb, mask)
    assert torch.allclose(out[0], xyz[0, 0])  # one valid point: the keypoint is that point
    lo, hi = xyz[1].min(0).values, xyz[1].max(0).values
    assert ((out[1] >= lo) & (out[1] <= hi)).all()


@pytest.mark.parametrize("context, fourier", [(False, 0), (True, 0), (True, 4)])
def test_padding_points_change_nothing(context, fourier):
    torch.manual_seed(0)
    kp = PointKeypoint(context=context, fourier=fourier)
    xyz, rgb = torch.rand(2, 6, 3), torch.rand(2, 6, 3)
    mask = torch.tensor([[True] * 4 + [False] * 2] * 2)
    moved_xyz, moved_rgb = xyz.clone(), rgb.clone()
    moved_xyz[:, 4:], moved_rgb[:, 4:] = 50.0, 1.0  # far and bright, but padding
    assert torch.allclose(kp(xyz, rgb, mask), kp(moved_xyz, moved_rgb, mask))


def test_with_context_a_points_weight_depends_on_the_rest_of_the_scene():
    torch.manual_seed(0)
    kp = PointKeypoint(context=True)
    xyz, rgb = torch.rand(1, 5, 3), torch.rand(1, 5, 3)
    other = xyz.clone()
    other[0, 4] += 1.0  # one point moves: every point's score sees it through the pooled features
    feats = torch.cat(((rgb - 0.5) * 4, xyz / 2), -1)
    moved = torch.cat(((rgb - 0.5) * 4, other / 2), -1)
    scores = [kp.first.score(torch.cat((loc, loc.amax(1, keepdim=True).expand_as(loc)), -1))[0, :4, 0]
              for loc in (kp.first.local(feats), kp.first.local(moved))]
    assert not torch.allclose(*scores)


def test_fourier_features_are_sin_and_cos_of_the_position_at_each_period():
    kp = PointKeypoint(use_rgb=False, fourier=3)
    assert kp.first.score[0].in_features == 3 + 18
    periods = 2 * torch.pi / kp.freqs
    assert torch.allclose(periods, torch.tensor([0.05, 0.05 ** 0.5 * 8 ** 0.5, 8.0]), rtol=1e-5)


def test_a_context_keypoint_trains_and_reloads(tmp_path):
    p = policy(keypoint_context=True, keypoint_fourier=2)
    loss, logs = p(batch())
    assert torch.isfinite(loss) and "loss/keypoint" in logs
    p.save(tmp_path / "p")
    obs = p.prepare_batch(batch(with_targets=False))
    assert torch.equal(Policy.load(tmp_path / "p").keypoint_position(obs), p.keypoint_position(obs))


def test_forward_adds_the_weighted_keypoint_loss_and_centres_on_the_first_batch():
    p = policy(keypoint_weight=2.0)
    b = batch()
    loss, logs = p(b)
    assert torch.allclose(p.keypoint_centre, b[TARGET].mean(0)) and bool(p.keypoint_centred)
    prepared = p.prepare_batch(b, train=True)
    kp = p.keypoint_position(prepared)
    want = ((kp - b[TARGET]) / UNIT).pow(2).mean()
    assert torch.allclose(logs["loss/keypoint"], want, atol=1e-6)
    assert torch.allclose(logs["keypoint/error_m"], (kp - b[TARGET]).norm(dim=-1).mean(), atol=1e-6)
    rest = logs["loss/flow"] + logs["loss/scale"] + 0.01 * logs["loss/align"]
    assert torch.allclose(loss, rest + 2.0 * want, atol=1e-5)
    p(batch(seed=1))
    assert torch.allclose(p.keypoint_centre, b[TARGET].mean(0))  # set once


def test_only_the_keypoint_loss_trains_the_keypoint():
    """The head reads a detached copy: the keypoint's gradient is its own loss's alone."""
    p = policy()
    b = batch()
    loss, _ = p(b)
    loss.backward()
    got = [q.grad.clone() for q in p.keypoint.parameters()]
    p.zero_grad()
    kp = p.keypoint_position(p.prepare_batch(b, train=True))
    ((kp - b[TARGET]) / UNIT).pow(2).mean().backward()
    for g, q in zip(got, p.keypoint.parameters()):
        assert torch.allclose(g, q.grad, atol=1e-6)
    assert p.keypoint_in.weight.grad is None  # that second loss never reached the head's copy


def test_the_head_reads_the_keypoint_as_a_token_and_in_its_global_vector():
    p = policy().eval()
    obs = p.prepare_batch(batch(with_targets=False))
    enc = p.encode(obs, p._normalized(obs), with_losses=False)
    fed = p.keypoint_in((p.keypoint_position(obs) - p.keypoint_centre) / UNIT)
    assert torch.allclose(enc["cond"][:, -1], fed) and enc["cond_mask"][:, -1].all()
    keypoint, p.keypoint = p.keypoint, None
    plain = p.encode(obs, p._normalized(obs), with_losses=False)
    p.keypoint = keypoint
    assert enc["cond"].shape[1] == plain["cond"].shape[1] + 1
    assert torch.allclose(enc["glob"], plain["glob"] + fed, atol=1e-6)
    assert torch.isfinite(p.predict_action_chunk(batch(with_targets=False))).all()


def test_a_predicted_chunk_leaves_its_keypoint_for_evaluation_to_record():
    p, plain = policy().eval(), make_policy("incom", "tiny", **MICRO).eval()
    b = batch(with_targets=False)
    p.predict_action_chunk(b)
    assert torch.allclose(p.last_keypoint, p.keypoint_position(p.prepare_batch(b)))
    plain.predict_action_chunk(b)
    assert plain.last_keypoint is None


def test_training_needs_the_target_and_inference_does_not():
    p = policy()
    b = batch()
    del b[TARGET]
    with pytest.raises(ValueError, match="missing the training target 'target/goal_pos_wrt_base'"):
        p(b)
    p.eval()
    assert torch.isfinite(p.predict_action_chunk(batch(with_targets=False))).all()


@pytest.mark.parametrize("corrupt, match", [(lambda t: t[:, :2], "has 2 entries"),
                                            (lambda t: t[:, 0], r"\(B, K\) floating-point"),
                                            (lambda t: t[:1], r"has shape \(1, 3\), expected \(4, \*\)"),
                                            (lambda t: t.fill_(float("nan")), "NaN")])
def test_a_bad_target_names_itself(corrupt, match):
    b = batch()
    b[TARGET] = corrupt(b[TARGET])
    with pytest.raises(ValueError, match=match):
        policy()(b)


def test_the_keypoint_and_its_centre_survive_save_and_load(tmp_path):
    p = policy()
    p(batch())
    p.save(tmp_path / "p")
    loaded = Policy.load(tmp_path / "p")
    assert loaded.config.keypoint_target == KEY
    assert torch.equal(loaded.keypoint_centre, p.keypoint_centre) and bool(loaded.keypoint_centred)
    obs = p.prepare_batch(batch(with_targets=False))
    assert torch.equal(loaded.keypoint_position(obs), p.keypoint_position(obs))


def test_an_incom_without_a_target_has_no_keypoint():
    p = make_policy("incom", "tiny", **MICRO)
    assert p.keypoint is None and "keypoint_centre" not in p.state_dict()
    assert p.config.batch_spec().targets == ()
    with pytest.raises(ValueError, match="no keypoint_target"):
        p.keypoint_position(batch())


def test_the_keypoint_gets_its_own_learning_rate_through_the_schedule():
    from incom.train import build_scheduler, make_optimizer
    p = policy(keypoint_lr_scale=10.0)
    groups = p.optimizer_groups(1e-3)
    ids = [id(q) for g in groups for q in g["params"]]
    assert sorted(ids) == sorted(id(q) for q in p.parameters() if q.requires_grad)  # each once
    assert {id(q) for q in groups[1]["params"]} == {id(q) for q in p.keypoint.parameters()}
    opt = make_optimizer(groups, 1e-3)
    sched = build_scheduler(opt, 100, 10)
    for _ in range(20):
        opt.step()
        sched.step()
    low, high = (g["lr"] for g in opt.param_groups)
    assert 0 < low < 1e-3 and high == pytest.approx(10 * low)
    assert len(policy().optimizer_groups(1e-3)) == 1


def test_a_later_stage_scores_the_points_from_the_first_stages_keypoint_too():
    torch.manual_seed(0)
    kp = PointKeypoint(context=True, fourier=2, stages=2)
    xyz, rgb, mask = torch.rand(2, 50, 3), torch.rand(2, 50, 3), torch.ones(2, 50, dtype=torch.bool)
    first = kp.first.local[0].in_features
    assert kp.refine[0].local[0].in_features == first + 3 + 12  # + the position from the first keypoint
    out = kp(xyz, rgb, mask)
    with torch.no_grad():  # the first stage moved: the second reads the points from elsewhere
        kp.first.score[-1].weight.mul_(20)
    assert not torch.allclose(out, kp(xyz, rgb, mask))
    loss = kp(xyz, rgb, mask).sum()
    loss.backward()
    assert kp.first.score[0].weight.grad.abs().sum() > 0  # trained through the second stage


def test_a_one_stage_keypoints_weights_load_from_before_stages_and_stages_are_checked():
    old = PointKeypoint(context=True, fourier=2)
    legacy = {k.replace("first.", "", 1): v for k, v in old.state_dict().items()}  # local.*, score.*
    new = PointKeypoint(context=True, fourier=2)
    new.load_state_dict(legacy)
    xyz, rgb, mask = torch.rand(1, 9, 3), torch.rand(1, 9, 3), torch.ones(1, 9, dtype=torch.bool)
    torch.testing.assert_close(new(xyz, rgb, mask), old(xyz, rgb, mask))
    with pytest.raises(ValueError, match="stages must be >= 1"):
        PointKeypoint(stages=0)


def test_the_near_target_term_is_the_log_weight_on_the_points_near_the_target():
    from incom.model.keypoint import near_target_loss
    xyz = torch.tensor([[[0.0, 0, 0], [0.01, 0, 0], [1.0, 0, 0], [2.0, 0, 0]],
                        [[5.0, 0, 0], [6.0, 0, 0], [7.0, 0, 0], [8.0, 0, 0]]])
    mask = torch.ones(2, 4, dtype=torch.bool)
    target = torch.zeros(2, 3)  # frame 1 has no point near it: it does not count
    uniform = torch.full((2, 4), 0.25)
    peaked = torch.tensor([[0.5, 0.5, 0.0, 0.0], [0.25] * 4])
    torch.testing.assert_close(near_target_loss([uniform], xyz, mask, target, 0.04), -torch.tensor(0.5).log())
    torch.testing.assert_close(near_target_loss([peaked], xyz, mask, target, 0.04), torch.tensor(0.0))
    both = near_target_loss([uniform, peaked], xyz, mask, target, 0.04)  # the stages' mean
    torch.testing.assert_close(both, -torch.tensor(0.5).log() / 2)
    mask[0, :2] = False  # the near points are padding: no frame counts
    assert near_target_loss([uniform], xyz, mask, target, 0.04) == 0


def test_forward_adds_the_near_target_term_and_it_raises_the_points_near_the_target():
    from incom.model.keypoint import near_target_loss
    p = policy(keypoint_near=0.5, keypoint_stages=2)
    b = batch()
    loss, logs = p(b)
    prepared = p.prepare_batch(b, train=True)
    weights = p._keypoint_and_weights(prepared)[1]
    near = near_target_loss(weights, prepared["point_cloud"], prepared["point_mask"], b[TARGET], 0.04)
    assert near > 0 and torch.allclose(logs["loss/keypoint_near"], near, atol=1e-6)
    rest = logs["loss/flow"] + logs["loss/scale"] + 0.01 * logs["loss/align"]
    assert torch.allclose(loss, rest + logs["loss/keypoint"] + 0.5 * near, atol=1e-5)
    p.zero_grad()
    near.backward()
    opt = torch.optim.SGD(p.keypoint.parameters(), lr=1.0)
    opt.step()
    after = near_target_loss(p._keypoint_and_weights(prepared)[1], prepared["point_cloud"],
                             prepared["point_mask"], b[TARGET], 0.04)
    assert after < near


def test_planar_jitter_moves_each_frame_rigidly_within_bounds_and_maps_a_keypoint_back():
    from incom.model.keypoint import planar_jitter
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(8, 20, 3, generator=g) * 2
    moved, back = planar_jitter(xyz, 0.1, 0.3, generator=g)
    torch.testing.assert_close(torch.cdist(moved, moved), torch.cdist(xyz, xyz), atol=1e-5, rtol=0)
    torch.testing.assert_close(moved[..., 2], xyz[..., 2])
    assert not torch.allclose(moved, xyz)
    turn = torch.atan2(*(moved[:, 1, :2] - moved[:, 0, :2]).T.flip(0)) - torch.atan2(
        *(xyz[:, 1, :2] - xyz[:, 0, :2]).T.flip(0))
    assert (torch.remainder(turn + torch.pi, 2 * torch.pi) - torch.pi).abs().max() <= 0.3 + 1e-5
    w = torch.rand(8, 20, generator=g).softmax(-1)
    torch.testing.assert_close(back((w[..., None] * moved).sum(1)), (w[..., None] * xyz).sum(1), atol=1e-5,
                               rtol=0)
    still, _ = planar_jitter(xyz, 0.0, 0.0)
    torch.testing.assert_close(still, xyz)


def test_a_jittered_keypoint_trains_on_moved_points_and_infers_on_the_true_ones():
    p = policy(keypoint_jitter=(0.2, 0.5))
    b = batch()
    prepared = p.prepare_batch(b, train=True)
    xyz = prepared["point_cloud"].float()
    kp, weights = p._keypoint_and_weights(prepared)
    torch.testing.assert_close(kp, (weights[-1][..., None] * xyz).sum(1), atol=1e-5, rtol=0)  # moved back
    p.eval()
    still = p._keypoint_and_weights(prepared)
    assert not torch.allclose(weights[-1], still[1][-1])  # training scored moved points
    torch.testing.assert_close(p._keypoint_and_weights(prepared)[0], still[0])  # inference: no jitter
    p.train()
    loss, logs = p(b)
    assert torch.isfinite(loss) and "loss/keypoint" in logs
    for bad in ((0.1,), (-0.1, 0.0)):
        with pytest.raises(ValueError, match="keypoint_jitter"):
            policy(keypoint_jitter=bad)


def test_keypoint_noise_moves_only_the_heads_copy_in_training():
    b = batch()
    p = policy(keypoint_noise=(0.0, 1.0))  # every frame swapped for a point of its cloud
    prepared = p.prepare_batch(b, train=True)
    kp = p.keypoint_position(prepared).detach()
    fed = p._head_keypoint(kp, prepared)
    xyz = prepared["point_cloud"].float()
    assert torch.cdist(fed[:, None], xyz)[:, 0].min(-1).values.max() < 1e-6  # each one a point of its cloud
    assert not torch.allclose(fed, kp)
    torch.manual_seed(1)
    many = {"point_cloud": xyz.repeat(500, 1, 1), "point_mask": p._point_mask(prepared).repeat(500, 1)}
    moved = policy(keypoint_noise=(0.05, 0.0))._head_keypoint(kp.repeat(500, 1), many)
    assert abs((moved - kp.repeat(500, 1)).std().item() - 0.05) < 0.005
    p.eval()
    torch.testing.assert_close(p._head_keypoint(kp, prepared), kp)  # inference reads the keypoint as is
    p.train()
    loss, logs = p(b)
    assert torch.isfinite(loss) and "loss/keypoint" in logs
    for bad in ((0.1,), (0.1, 1.5), (-0.1, 0.0)):
        with pytest.raises(ValueError, match="keypoint_noise"):
            policy(keypoint_noise=bad)
