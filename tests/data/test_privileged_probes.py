"""benchmarks' privileged diagnostics on demo files: the oracle's proprio, coverage's frames, per target."""

import functools
import importlib.util
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from incom.data.maniskill_h5 import ManiSkillH5Dataset

BENCH = Path(__file__).parents[2] / "benchmarks"


@functools.cache  # once per process: oracle.py registers a policy, which a second copy could not
def load(name: str):
    """A benchmarks/ script as the module ``name``, registered so that the scripts' own imports of each
    other (``import oracle``) find this copy."""
    if str(BENCH) not in sys.path:
        sys.path.append(str(BENCH))
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = sys.modules[name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("key", ["obj_pose_wrt_base", "obj_pos_wrt_base", "goal_pos_wrt_base"])
def test_oracle_proprio_ends_with_the_privileged_key_of_the_same_step(demo_h5, monkeypatch, key):
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "KEY", key)
    plain = ManiSkillH5Dataset([demo_h5], n_points=16)
    ds = oracle.OracleDataset([demo_h5], n_points=16)
    assert ds.proprio_dim == plain.proprio_dim + oracle.KEYS[key]
    i = len(ds) - 1
    e, t = ds.index.locate(i)
    with h5py.File(demo_h5) as f:
        want = f[ds.episodes[e].key][f"obs/extra/{oracle.source()}"][t][:oracle.KEYS[key]]
    out = ds[i]["proprio"]
    assert torch.equal(out[:plain.proprio_dim], plain[i]["proprio"])
    np.testing.assert_array_equal(out[plain.proprio_dim:].numpy(), want)


def test_the_yaw_key_is_the_objects_xyz_and_its_yaw_modulo_a_quarter_turn(monkeypatch):
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "KEY", "obj_pos_yaw4_wrt_base")
    yaws = np.array([0.3, 0.3 + np.pi / 2, -0.5])
    poses = np.concatenate((np.tile([0.6, -0.1, 0.64], (3, 1)),
                            np.stack((np.cos(yaws / 2), 0 * yaws, 0 * yaws, np.sin(yaws / 2)), -1)), -1)
    out = oracle.privileged(poses.astype(np.float32))
    assert out.shape == (3, oracle.KEYS["obj_pos_yaw4_wrt_base"]) and out.dtype == np.float32
    np.testing.assert_allclose(out[:, :3], poses[:, :3], rtol=1e-6)
    np.testing.assert_allclose(out[:, 3:], np.stack((np.cos(4 * yaws), np.sin(4 * yaws)), -1), atol=1e-5)
    np.testing.assert_allclose(out[0], out[1], atol=1e-5)  # a quarter turn looks the same


@pytest.mark.parametrize("argv, message", [(["--key", "obj_goal", "train"], "--key must be one of"),
                                           (["--key"], "--key needs a value"),
                                           (["--aux"], "--aux needs a loss weight"),
                                           (["--aux-feed", "one", "train"], "--aux-feed needs a loss weight"),
                                           (["--aux-tf"], "--aux-tf needs a loss weight"),
                                           (["--aux", "-1", "train"], "finite and >= 0, got -1.0"),
                                           (["--aux", "nan", "train"], "finite and >= 0, got nan"),
                                           (["--relay", "colour", "train"], "goes before eval"),
                                           (["--relay", "colour"], "goes before eval"),
                                           (["--relay", "colour", "eval"], "is a pose"),
                                           (["--given-keypoint", "eval"], "with --key obj_pos_wrt_base"),
                                           (["--key", "obj_pos_wrt_base", "--given-keypoint", "train"],
                                            "goes before eval")])
def test_oracle_rejects_an_unknown_or_missing_key_or_aux_weight(monkeypatch, argv, message):
    oracle = load("oracle")
    for name in ("KEY", "AUX_WEIGHT", "AUX_FEED", "AUX_TF", "AUX_POINTS", "RELAY"):  # main() sets; restored
        monkeypatch.setattr(oracle, name, getattr(oracle, name))
    monkeypatch.setattr("sys.argv", ["oracle.py", *argv])
    with pytest.raises(SystemExit, match=message):
        oracle.main()


def grasp_file(make_h5, name: str, held_steps: slice) -> Path:
    path = make_h5(name, lengths=(12,))
    held = np.zeros(13, bool)
    held[held_steps] = True
    with h5py.File(path, "r+") as f:
        del f["traj_0/obs/extra/is_grasped"]
        f["traj_0/obs/extra/is_grasped"] = held[:, None]  # the env's (T + 1, 1)
    return path


@pytest.mark.parametrize("target, held, frames", [
    ("object", slice(4, None), [0, 1, 2, 3]),  # pick: the frames before the grasp
    ("goal", slice(0, 9), list(range(9))),  # place: held from the start, the frames before the release
    ("goal", slice(0, 0), []),  # never held: no frame before a release
])
def test_coverage_frames_stop_at_the_grasp_for_the_object_and_at_the_release_for_the_goal(
        make_h5, target, held, frames):
    coverage = load("coverage")
    ds = ManiSkillH5Dataset([grasp_file(make_h5, f"{target}{held.start}.h5", held)], n_points=16)
    index, centre = coverage.frames_before_grasp(ds, 1, target)
    assert [ds.index.locate(i)[1] for i in index] == frames
    with h5py.File(ds.files[0]) as f:
        np.testing.assert_array_equal(centre[0], f[f"traj_0/obs/extra/{coverage.KEYS[target]}"][:, :3])


def test_oracle_aux_keeps_the_proprio_and_carries_the_position_as_a_target(demo_h5, monkeypatch):
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "KEY", "goal_pos_wrt_base")
    monkeypatch.setattr(oracle, "AUX_WEIGHT", 1.0)
    plain = ManiSkillH5Dataset([demo_h5], n_points=16)
    ds = oracle.OracleDataset([demo_h5], n_points=16)
    assert ds.proprio_dim == plain.proprio_dim
    i = len(ds) - 1
    e, t = ds.index.locate(i)
    with h5py.File(demo_h5) as f:
        want = f[ds.episodes[e].key]["obs/extra/goal_pos_wrt_base"][t]
    assert torch.equal(ds[i]["proprio"], plain[i]["proprio"])
    np.testing.assert_array_equal(ds[i]["aux_target"].numpy(), want[:3])


def aux_policy():
    from incom.policies import make_policy
    torch.manual_seed(0)
    policy = make_policy("incom_aux", "tiny", decoder="dense").train()
    A, S = policy.config.action_dim, policy.config.proprio_dim
    policy.set_normalization({"action_low": [-0.5] * A, "action_high": [1.0] * A,
                              "proprio_mean": [0.1] * S, "proprio_std": [0.7] * S})
    return policy


def test_aux_loss_is_the_readout_error_added_to_the_action_loss_and_trains_only_the_perception(monkeypatch):
    from incom.testing import random_batch
    oracle = load("oracle")
    b = random_batch(2, S=37, N=300, img=56, seed=1)
    b["aux_target"] = torch.tensor([[0.6, 0.1, 0.62], [0.9, -0.2, 0.62]])
    policy = aux_policy()
    losses, grads = {}, {}
    for weight in (0.0, 2.0):  # the same policy and draws: what changes is the aux term alone
        monkeypatch.setattr(oracle, "AUX_WEIGHT", weight)
        policy.zero_grad()
        torch.manual_seed(5)
        losses[weight], logs = policy(b, torch.Generator().manual_seed(3))
        losses[weight].backward()
        grads[weight] = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
    np.testing.assert_allclose(policy.aux_centre.numpy(), b["aux_target"].mean(0).numpy(), rtol=1e-6)
    assert logs["loss/aux"] > 0
    torch.testing.assert_close(losses[2.0] - losses[0.0], 2.0 * logs["loss/aux"])
    extra = {n: grads[2.0][n] - grads[0.0].get(n, 0) for n in grads[2.0]}
    assert extra["points.stem.0.weight"].abs().sum() > 0  # the aux term reaches the sparse encoder
    torch.testing.assert_close(extra["proprio_in.weight"], torch.zeros_like(extra["proprio_in.weight"]))
    pred = policy.eval().aux_prediction({k: v for k, v in b.items() if k not in ("actions", "aux_target")})
    assert pred.shape == (2, 3) and torch.isfinite(pred).all()


def test_aux_feed_hands_the_head_the_readout_without_training_it_by_the_action_loss(monkeypatch):
    from incom.testing import random_batch
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "AUX_WEIGHT", 1e-30)  # > 0: detached; the aux term's own gradient ~ 0
    monkeypatch.setattr(oracle, "AUX_FEED", True)
    b = random_batch(2, S=37, N=300, img=56, seed=1)
    b["aux_target"] = torch.tensor([[0.6, 0.1, 0.62], [0.9, -0.2, 0.62]])
    policy = aux_policy()
    loss, _ = policy(b, torch.Generator().manual_seed(3))
    loss.backward()
    assert policy.aux_in.weight.grad.abs().sum() > 0  # the head reads it
    assert policy.aux_out.weight.grad.abs().max() < 1e-20  # but its loss does not train the readout


def test_aux_points_readout_is_a_place_among_the_valid_points(monkeypatch):
    from incom.testing import random_batch
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "AUX_WEIGHT", 0.0)
    monkeypatch.setattr(oracle, "AUX_FEED", True)
    monkeypatch.setattr(oracle, "AUX_POINTS", True)
    b = random_batch(2, S=37, N=300, img=56, seed=1)
    b["aux_target"] = torch.tensor([[0.6, 0.1, 0.62], [0.9, -0.2, 0.62]])
    policy = aux_policy()
    loss, _ = policy(b, torch.Generator().manual_seed(3))
    loss.backward()  # label-free (weight 0): the head's loss trains the keypoint
    assert policy.aux_point.first.score[0].weight.grad.abs().sum() > 0
    obs = {k: v for k, v in b.items() if k not in ("actions", "aux_target")}
    obs["point_mask"] = torch.zeros_like(obs["point_mask"])
    obs["point_mask"][:, 7] = True  # one valid point: the keypoint is that point
    torch.testing.assert_close(policy.eval().aux_prediction(obs), obs["point_cloud"][:, 7].float())


def test_to_base_inverts_on_table():
    oracle, probe = load("oracle"), load("probe_position")
    rng = np.random.default_rng(0)
    xy, qpos = rng.normal(size=(5, 2)), rng.normal(size=(5, 3))
    np.testing.assert_allclose(oracle.to_base(probe.on_table(xy, qpos), qpos), xy, atol=1e-12)


def test_oracle_score_needs_aux(monkeypatch):
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "KEY", oracle.KEY)  # main() sets the globals; restored after the test
    monkeypatch.setattr(oracle, "AUX_WEIGHT", None)
    import incom.data
    import incom.envs
    monkeypatch.setattr(incom.envs, "make", incom.envs.make)  # main() patches both before score() refuses
    monkeypatch.setattr(incom.data, "make_dataset", incom.data.make_dataset)
    argv = ["oracle.py", "--key", "goal_pos_wrt_base", "score", "--run", "x", "--data", "y"]
    monkeypatch.setattr("sys.argv", argv)
    with pytest.raises(SystemExit, match="give --aux W"):
        oracle.main()


def disc_batch(oracle, hits: list[int]) -> dict:
    """Two frames of 6 grey points; frame b's first ``hits[b]`` points have the disc's colour."""
    xyz = torch.arange(36, dtype=torch.float32).reshape(2, 6, 3) / 10
    rgb = torch.full((2, 6, 3), 0.5)
    for b, n in enumerate(hits):
        rgb[b, :n] = torch.tensor(oracle.DISC_RGB) + 0.02  # inside the tolerance
    return {"point_cloud": xyz, "point_rgb": rgb, "point_mask": torch.ones(2, 6, dtype=torch.bool)}


def test_colour_reader_averages_the_disc_coloured_points_and_keeps_its_last_estimate():
    oracle = load("oracle")
    prior = torch.tensor([9.0, 8.0, 7.0])
    read = oracle.ColourReader(prior)
    first = disc_batch(oracle, [2, 0])
    with pytest.warns(UserWarning, match="prior stands in"):
        est = read(first)
    torch.testing.assert_close(est[0], first["point_cloud"][0, :2].mean(0))
    torch.testing.assert_close(est[1], prior)  # nothing seen yet: the prior
    assert read.found.tolist() == [True, False]
    second = disc_batch(oracle, [0, 3])
    second["point_mask"][1, 2] = False  # an invalid point of the colour does not count
    est2 = read(second)
    torch.testing.assert_close(est2[0], est[0])  # lost from view: the last estimate
    torch.testing.assert_close(est2[1], second["point_cloud"][1, :2].mean(0))


class FakeOracle:
    name, config = "fake", "its config"

    def __init__(self):
        self.seen, self.resets = None, 0
        self.normalizer = type("N", (), {"proprio_mean": torch.tensor([0.0, 0.0, 1.0, 2.0, 3.0])})()

    def reset(self):
        self.resets += 1

    def eval(self):
        return self

    def predict_action_chunk(self, batch, generator=None):
        self.seen = batch
        return torch.zeros(len(batch["proprio"]), 8, 2)


def test_relay_hands_the_oracle_the_readers_estimate_in_place_of_the_true_value(monkeypatch):
    from incom.policies.base import Policy
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "KEY", "goal_pos_wrt_base")
    monkeypatch.setattr(Policy, "load", lambda *a, **k: FakeOracle())  # restored after the test
    oracle.install_relay("colour")
    relay = Policy.load("some/dir").eval()
    assert isinstance(relay, oracle.Relay) and relay.name == "fake" and relay.config == "its config"
    torch.testing.assert_close(relay.read.prior, torch.tensor([1.0, 2.0, 3.0]))  # the oracle's mean goal
    batch = {**disc_batch(oracle, [1, 0]), "proprio": torch.ones(2, 2)}
    with pytest.warns(UserWarning, match="prior stands in"):  # frame 1 shows no disc
        relay.predict_action_chunk(batch)
    seen = relay.policy.seen["proprio"]
    assert seen.shape == (2, 5)
    torch.testing.assert_close(seen[0, 2:], batch["point_cloud"][0, 0])
    torch.testing.assert_close(seen[1, 2:], torch.tensor([1.0, 2.0, 3.0]))
    relay.reset()  # a new episode forgets the last disc
    assert relay.read.last is None and relay.policy.resets == 1


def test_relay_from_a_run_needs_the_aux_flags_and_the_oracles_point_path(monkeypatch, tmp_path):
    from incom.policies import make_policy
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "AUX_WEIGHT", None)
    monkeypatch.setattr("incom.checkpoint.latest_policy_dir", lambda run: run)
    monkeypatch.setattr(oracle, "read_policy_meta", lambda d: {"policy": "incom_aux"})
    with pytest.raises(SystemExit, match="give --aux W"):
        oracle.make_reader("runs/some_run", lambda d: None, FakeOracle())
    monkeypatch.setattr(oracle, "AUX_WEIGHT", 1.0)
    reader = aux_policy()
    other = make_policy("incom", "tiny", decoder="dense", **{"points.min_z": 0.05})
    with pytest.raises(SystemExit, match="points config differs"):
        oracle.make_reader("runs/aux", lambda d: reader, other)
    plain = make_policy("mlp", "tiny")
    with pytest.raises(SystemExit, match="neither an incom_aux run nor an incom run with a keypoint"):
        oracle.make_reader("runs/mlp", lambda d: plain, FakeOracle())


def test_relay_from_a_keypoint_run_renders_its_inputs_and_hands_the_oracle_its_keypoint(monkeypatch):
    from incom.policies import make_policy
    from incom.testing import random_batch
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "KEY", "obj_pos_wrt_base")
    monkeypatch.setattr("incom.checkpoint.latest_policy_dir", lambda run: run)
    monkeypatch.setattr(oracle, "read_policy_meta", lambda d: {"policy": "incom"})
    runner = make_policy("incom", "tiny", keypoint_target="obj_pose_wrt_base", **{"points.n_points": 300})
    relay = oracle.Relay(FakeOracle(), oracle.make_reader("runs/kt", lambda d: runner, FakeOracle()))
    assert relay.config.batch_spec() == runner.config.batch_spec()  # the env renders the reader's points
    assert relay.config.upper() == "ITS CONFIG"  # everything else is the oracle's
    b = random_batch(2, S=37, N=300, img=84, seed=1)
    obs = {k: v for k, v in b.items() if k != "actions"}
    relay.predict_action_chunk(obs)
    seen = relay.policy.seen["proprio"]
    torch.testing.assert_close(seen[:, :37], obs["proprio"])
    torch.testing.assert_close(seen[:, 37:], runner.keypoint_position(runner.prepare_batch(obs)))


def test_given_keypoint_hands_the_runs_head_the_true_xyz_in_place_of_its_keypoint(monkeypatch):
    from incom.policies import make_policy
    from incom.testing import random_batch
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "KEY", "obj_pos_wrt_base")
    run = make_policy("incom", "tiny", keypoint_target="obj_pose_wrt_base", decoder="dense",
                      **{"points.n_points": 300}).eval()
    given = oracle.GivenKeypoint(run)
    b = random_batch(2, S=37, N=300, img=56, seed=1)
    obs = {k: v for k, v in b.items() if k != "actions"}
    own = run.keypoint_position(run.prepare_batch(obs)).detach()

    def chunk(policy, batch):
        return policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(4))
    plain = chunk(run, obs)
    torch.testing.assert_close(chunk(given, {**obs, "proprio": torch.cat((obs["proprio"], own), 1)}), plain)
    moved = chunk(given, {**obs, "proprio": torch.cat((obs["proprio"], own + 0.3), 1)})
    assert not torch.allclose(moved, plain)  # the head reads what it is given
    torch.testing.assert_close(run.last_keypoint, own + 0.3)
    torch.testing.assert_close(chunk(run, obs), plain)  # the run itself is left as it was
    with pytest.raises(SystemExit, match="not an incom run with a keypoint_target"):
        oracle.GivenKeypoint(make_policy("mlp", "tiny"))


def test_aux_tf_feeds_the_head_the_true_position_in_training_and_the_readout_at_test(monkeypatch):
    from incom.testing import random_batch
    oracle = load("oracle")
    monkeypatch.setattr(oracle, "AUX_WEIGHT", 1.0)
    monkeypatch.setattr(oracle, "AUX_TF", True)
    b = random_batch(2, S=37, N=300, img=56, seed=1)
    b["aux_target"] = torch.tensor([[0.6, 0.1, 0.62], [0.9, -0.2, 0.62]])
    policy = aux_policy()
    obs = {k: v for k, v in b.items() if k not in ("actions", "aux_target")}
    flows, chunks = [], []
    for scale in (1.0, 50.0):  # the readout moved far: training's head input must not move with it
        with torch.no_grad():
            policy.aux_out.weight.mul_(scale)
        _, logs = policy.train()(b, torch.Generator().manual_seed(3))
        flows.append(logs["loss/flow"])
        chunks.append(policy.eval().predict_action_chunk(obs, generator=torch.Generator().manual_seed(4)))
    torch.testing.assert_close(flows[0], flows[1])
    assert not torch.allclose(chunks[0], chunks[1])  # at test the head reads the readout


def test_oracle_scores_an_incom_keypoint_run_on_its_own_key(demo_h5):
    from incom.policies import make_policy
    oracle = load("oracle")
    plain = make_policy("incom", "tiny", **{"points.n_points": 64})
    with pytest.raises(SystemExit, match="--reader keypoint scores an incom run trained with"):
        oracle._reader("keypoint", plain, str(demo_h5))
    policy = make_policy("incom", "tiny", **{"points.n_points": 64, "keypoint_target": "goal_pos_wrt_base"})
    read, key, ds = oracle._reader("keypoint", policy.eval(), str(demo_h5))
    assert key == "goal_pos_wrt_base" and ds.proprio_dim == ManiSkillH5Dataset([demo_h5]).proprio_dim
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    got = read(batch)
    cloud = batch["point_cloud"]
    assert got.shape == (2, 3) and ((got >= cloud.amin(1)) & (got <= cloud.amax(1))).all()


def test_keypoint_probe_learns_a_point_of_its_own_colour():
    probe = load("keypoint_probe")
    g = torch.Generator().manual_seed(0)
    xyz, rgb = torch.rand(64, 32, 3, generator=g) * 2, torch.rand(64, 32, 3, generator=g) * 0.5
    which = torch.randint(32, (64,), generator=g)
    rgb[torch.arange(64), which] = torch.tensor([0.9, 0.1, 0.1])  # the one red point of each cloud
    frames = {"point_cloud": xyz, "point_rgb": rgb, "point_mask": torch.ones(64, 32, dtype=torch.bool),
              "target/x": xyz[torch.arange(64), which]}
    kp = probe.train(frames, "target/x", steps=300, batch_size=16, lr=1e-2, seed=0)
    with torch.no_grad():
        err = (kp(xyz, rgb, frames["point_mask"]) - frames["target/x"]).norm(dim=-1)
    assert err.median() < 0.05  # the clouds spread over 2 m
    moved = probe.train(frames, "target/x", steps=300, batch_size=16, lr=1e-2, seed=0, jitter=(0.3, 0.5))
    with torch.no_grad():  # the red point is found wherever the cloud stands
        assert (moved(xyz, rgb, frames["point_mask"]) - frames["target/x"]).norm(dim=-1).median() < 0.05
    assert probe.parse_jitter("0.1,0.2") == (0.1, 0.2)
    for bad in ("0.1", "a,b", "-1,0"):
        with pytest.raises(SystemExit, match="--jitter"):
            probe.parse_jitter(bad)


def test_zero_history_makes_the_oracle_mlp_blind_to_its_own_past_actions(monkeypatch):
    from incom.policies import mlp
    from incom.testing import small_policy, spec_batch
    oracle = load("oracle")
    monkeypatch.setattr(mlp, "history_features", mlp.history_features)  # restored after the test
    policy = small_policy("mlp")
    batch = spec_batch(policy.config.batch_spec())
    other = {**batch, "action_history": batch["action_history"] + 1.0}
    with torch.no_grad():
        assert not torch.allclose(policy._chunk(batch), policy._chunk(other))
        oracle.zero_history()
        torch.testing.assert_close(policy._chunk(batch), policy._chunk(other))
