"""The perfect-perception oracle (issue 25 item 4): a diagnostic only, never a shipped option.

A policy trained and evaluated with the object's base-frame pose (obs/extra/obj_pose_wrt_base, privileged:
every policy's own pipeline drops it) appended to its proprio. If this oracle cannot finish a task, what is
missing is in the demos or the controller, not in perception. Any policy can be the oracle (``--policy
incom``: does InCoM's head use what it is given?); for the `mlp` the env is state-only, so an evaluation
takes seconds. Arguments after the subcommand go to `incom train` / `incom eval`.

  python benchmarks/oracle.py train --data runs/pick/demos --policy mlp --out runs/pick/oracle \
      --steps 2400 --batch-size 16 --lr 3e-4 --warmup 100 --num-workers 0 --threads 1 --seed 1
  python benchmarks/oracle.py eval --run runs/pick/oracle --task pick --episodes 20 --seeds 1 --execute 4

``--key goal_pos_wrt_base`` (before the subcommand) appends place's goal position instead of the object's
pose; ``--key obj_pos_wrt_base`` only the object's xyz, ``--key obj_pos_yaw4_wrt_base`` its xyz and yaw (cos
4ψ, sin 4ψ): which part of the pose does the grasp need? ``--zero-history`` (first) hands the `mlp` an all-
zero action history in training and evaluation: does the oracle copy its own past actions (BC's copycat
failure)?

``--aux W`` (before the subcommand) asks instead whether InCoM's perception path *can* carry that position: it
is not an input but a training-only target of ``incom_aux`` (InCoM + one learnt query attending to its voxel
tokens alone, the proprio token excluded, read out to the position's xyz), squared error in 10 cm units,
weighted ``W`` beside the action loss; evaluation runs the plain env. ``--aux-feed W`` also hands the head
that readout (detached: only the aux loss trains it; with W = 0 the head's loss alone does, a label-free
keypoint) as a token of c and in its global vector: does the head use the position when perception gives it
in one place? ``--aux-tf W`` feeds it the same way, but in training the true position (teacher forcing: the
head learns on what the oracle had, the readout learns beside it) and the readout only at test.
``--aux-points`` after any of them: the readout is a soft keypoint over the points (``AuxInComPolicy``).
``score --run RUN --data DEMOS`` says how well the readout finds the position on demos it was not trained on:

  python benchmarks/oracle.py --key goal_pos_wrt_base --aux 1 train --data DEMOS --policy incom_aux ...
  python benchmarks/oracle.py --key goal_pos_wrt_base --aux 1 score --run RUN --data HELDOUT

``--relay READER`` (before ``eval``, after ``--aux W`` when READER is an ``incom_aux`` run) evaluates an
oracle run on the plain env, its proprio's last entries filled by READER's estimate instead of the true value:
an ``incom_aux`` run's readout, an InCoM run's keypoint (``keypoint_target``; no ``--aux`` then; the env
renders what that run reads), or ``colour`` (the mean of the cloud's points of the disc's rendered colour; a
hand-made detector). Does a position read from the observation place (or pick, into a ``--key
obj_pos_wrt_base`` oracle) as the true one does? ``score --reader colour`` scores that detector like a
readout:

  python benchmarks/oracle.py --key goal_pos_wrt_base --relay colour eval --run ORACLE_RUN --task TASK ...
  python benchmarks/oracle.py --key goal_pos_wrt_base --aux 1 --relay AUX_RUN eval --run ORACLE_RUN ...
  python benchmarks/oracle.py --key obj_pos_wrt_base --relay KEYPOINT_RUN eval --run ORACLE_RUN ...

``--given-keypoint`` (before ``eval``, with ``--key obj_pos_wrt_base``) evaluates an InCoM keypoint run with
the object's true xyz in place of its keypoint: what its head picks with a perfect keypoint (the relay's
converse: is the keypoint or the head the limit?):

  python benchmarks/oracle.py --key obj_pos_wrt_base --given-keypoint eval --run KEYPOINT_RUN --task pick ...

The ``--aux-feed W --aux-points`` keypoint ships as ``InComConfig.keypoint_target`` (``incom train --set
keypoint_target=KEY``, the same PointKeypoint); ``score --reader keypoint`` scores such a run's keypoint:

  python benchmarks/oracle.py score --reader keypoint --run RUN --data HELDOUT
"""

from __future__ import annotations

import argparse
import sys
import warnings

import numpy as np
import torch
from torch import nn

import incom.data
import incom.envs
from incom.cli import main as cli_main
from incom.data.maniskill_h5 import ManiSkillH5Dataset
from incom.envs.wrapper import IncomEnv
from incom.model.keypoint import PointKeypoint
from incom.policies.base import read_policy_meta, register_policy
from incom.policies.incom import InComPolicy

# privileged value -> its width; obj_pos_yaw4: xyz + (cos 4ψ, sin 4ψ) of the yaw ψ (a box looks the same
# every quarter turn), what a grasp needs of the pose
KEYS = {"obj_pose_wrt_base": 7, "obj_pos_wrt_base": 3, "obj_pos_yaw4_wrt_base": 5, "goal_pos_wrt_base": 3}
SOURCES = {"obj_pos_wrt_base": "obj_pose_wrt_base", "obj_pos_yaw4_wrt_base": "obj_pose_wrt_base"}
KEY = "obj_pose_wrt_base"
AUX_WEIGHT: float | None = None  # --aux: the value is a training target of incom_aux, not an input
AUX_UNIT = 0.1  # m: the auxiliary loss is the readout's squared error in units of 10 cm
AUX_FEED = False  # --aux-feed: the head also reads the readout
AUX_TF = False  # --aux-tf: fed like --aux-feed, the true value in training (teacher forcing)
AUX_POINTS = False  # --aux-points: the readout is a soft keypoint over the cloud's points instead
ZERO_HISTORY = False  # --zero-history: the mlp's action history input is all zeros
RELAY: str | None = None  # --relay READER: evaluation hands the oracle READER's estimate, not the true value
DISC_RGB = (0.8627, 0.2314, 0.2314)  # the red disc's colour as the minimal shader renders it (point_rgb)
DISC_RGB_TOL = 0.03  # per channel; nothing else in the scenes comes this close


def source() -> str:
    """The h5 / env extra that ``KEY`` is read from."""
    return SOURCES.get(KEY, KEY)


def privileged(value):
    """``KEY``'s entries of its source's (last axis) ``value`` (a pose: xyz, wxyz)."""
    value = np.asarray(value)
    if KEY != "obj_pos_yaw4_wrt_base":
        return value[..., :KEYS[KEY]]
    w, x, y, z = np.moveaxis(value[..., 3:7], -1, 0)
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.concatenate((value[..., :3], np.stack((np.cos(4 * yaw), np.sin(4 * yaw)), -1)), -1).astype(
        value.dtype)


class OracleDataset(ManiSkillH5Dataset):
    """Demos whose proprio ends with the privileged ``KEY`` (the object's xyz + wxyz) from the same step."""

    @property
    def proprio_dim(self) -> int:
        return super().proprio_dim + (0 if AUX_WEIGHT is not None else KEYS[KEY])

    def _stat_parts(self, ep):
        parts = super()._stat_parts(ep)
        if AUX_WEIGHT is None:
            value = privileged(self._file(ep.file)[ep.key][f"obs/extra/{source()}"])
            parts[f"obs/extra/{KEY}"] = value[:len(parts["actions"])]
        return parts

    def _load(self, index: int):
        """With ``--aux`` the value's xyz is ``aux_target`` (metres, base frame), the proprio unchanged."""
        out = super()._load(index)
        e, t = self.index.locate(index)
        ep = self.episodes[e]
        pose = torch.as_tensor(privileged(self._file(ep.file)[ep.key][f"obs/extra/{source()}"][t]),
                               dtype=torch.float32)
        if AUX_WEIGHT is not None:
            return {**out, "aux_target": pose[:3]}
        out["proprio"] = torch.cat((out["proprio"], pose))
        return out


@register_policy("incom_aux")
class AuxInComPolicy(InComPolicy):
    """InCoM + a readout of ``aux_target`` from its voxel tokens only (the extra tokens after them excluded,
    so the proprio cannot answer), trained with the action loss; the readout starts at the first batch's
    mean so that the loss is about the spread, not the offset. ``AUX_POINTS``: the readout is instead a soft
    keypoint, the softmax-weighted mean of the cloud's points under a per-point MLP of (rgb, xyz): every
    point takes part (no token cap), and the answer is a place in metres by construction."""

    def __init__(self, config):
        super().__init__(config)
        D = config.dim
        if AUX_POINTS:
            self.aux_point = PointKeypoint()
        else:
            self.aux_query = nn.Parameter(torch.randn(1, 1, D) * 0.02)
            self.aux_attn = nn.MultiheadAttention(D, config.decoder_heads, batch_first=True)
            self.aux_out = nn.Linear(D, 3)
        self.aux_in = nn.Linear(3, D) if AUX_FEED or AUX_TF else None
        self.register_buffer("aux_centre", torch.full((3,), float("nan")))

    def _readout(self, batch, enc) -> torch.Tensor:
        """(B, 3) the readout's offset from ``aux_centre`` (metres)."""
        if AUX_POINTS:
            xyz, rgb = batch["point_cloud"].float(), batch["point_rgb"].float()
            return self.aux_point(xyz, rgb, batch["point_mask"]) - self.aux_centre
        c = self.config
        extra = 1 + c.intent_token + (c.history if c.history_tokens else 0)
        tokens, mask = enc["cond"][:, :-extra], enc["cond_mask"][:, :-extra]
        out, _ = self.aux_attn(self.aux_query.expand(len(tokens), -1, -1), tokens, tokens,
                               key_padding_mask=~mask)
        return self.aux_out(out[:, 0]) * AUX_UNIT

    def encode(self, batch, norm, with_losses: bool = True) -> dict:
        enc = super().encode(batch, norm, with_losses)
        aux = self._readout(batch, enc)
        if self.aux_in is None:
            return {**enc, "aux": aux}
        # In 10 cm units from the centre, as the loss sees it; weight 0: the head's loss alone trains it.
        fed = aux if AUX_WEIGHT == 0 else aux.detach()
        if AUX_TF and "aux_target" in batch:  # training: the head learns on the true value
            fed = batch["aux_target"].to(aux) - self.aux_centre
        fed = self.aux_in(fed / AUX_UNIT)
        cond = torch.cat((enc["cond"], fed[:, None]), 1)
        cond_mask = torch.cat((enc["cond_mask"], enc["cond_mask"][:, :1]), 1)
        glob = fed if enc["glob"] is None else enc["glob"] + fed
        return {**enc, "aux": aux, "cond": cond, "cond_mask": cond_mask, "glob": glob}

    def aux_prediction(self, batch) -> torch.Tensor:
        """(B, 3) the readout's position (metres, base frame) for an observation batch."""
        batch = self.prepare_batch(batch)
        return self.encode(batch, self._normalized(batch), with_losses=False)["aux"] + self.aux_centre

    def forward(self, batch, generator=None):
        if torch.isnan(self.aux_centre).any():
            self.aux_centre.copy_(batch["aux_target"].float().mean(0))
        captured = {}
        encode = self.encode
        self.encode = lambda *a, **k: captured.setdefault("enc", encode(*a, **k))
        try:
            total, logs = super().forward(batch, generator)
        finally:
            del self.encode
        err = (captured["enc"]["aux"] + self.aux_centre - batch["aux_target"].to(self.aux_centre)) / AUX_UNIT
        aux = err.pow(2).mean()
        total = total + AUX_WEIGHT * aux
        logs["loss/aux"], logs["loss/total"] = aux.detach(), total.detach()
        return total, logs


class OracleEnv(IncomEnv):
    """The live env with the same pose appended (raw obs' ``extra`` still holds it)."""

    @property
    def proprio_dim(self) -> int:
        return super().proprio_dim + KEYS[KEY]

    def convert(self, raw: dict) -> dict:
        obs = super().convert(raw)
        pose = raw["extra"][source()]
        pose = pose.cpu().numpy() if isinstance(pose, torch.Tensor) else np.asarray(pose)
        pose = privileged(pose.reshape(-1)).astype(np.float32)
        return {**obs, "proprio": np.concatenate((obs["proprio"], pose))}


class ColourReader:
    """The disc's position as the mean of the cloud's points of its colour (the batch's base frame). A frame
    without one keeps the episode's last estimate, or ``prior`` (the oracle's training mean) before the first;
    ``found`` says which frames had one."""

    def __init__(self, prior: torch.Tensor):
        self.prior, self.last, self.found = prior.float(), None, None

    def __call__(self, batch) -> torch.Tensor:
        rgb, xyz = batch["point_rgb"].float(), batch["point_cloud"].float()
        hit = ((rgb - torch.tensor(DISC_RGB)).abs().amax(-1) < DISC_RGB_TOL) & batch["point_mask"]
        n = hit.sum(1, keepdim=True)
        self.found = n[:, 0] > 0
        if self.last is None and not self.found.all():
            warnings.warn("colour reader: no point of the disc's colour in an episode's first frame; the "
                          "prior stands in (a changed shader or colour finds none at all)", stacklevel=2)
        keep = self.prior.expand_as(xyz[:, 0]) if self.last is None else self.last
        self.last = torch.where(n > 0, (xyz * hit[..., None]).sum(1) / n.clamp(min=1), keep)
        return self.last


def make_reader(spec: str, load, oracle):
    """``colour``, an ``incom_aux`` run or an InCoM keypoint run (``keypoint_target``), loaded with ``load``,
    -> a callable batch -> (B, 3) estimate, for ``oracle``: the colour reader's prior is its training mean;
    a run must fuse its points as an oracle that reads points does."""
    if spec == "colour":
        return ColourReader(oracle.normalizer.proprio_mean[-KEYS[KEY]:].detach().cpu())
    from incom.checkpoint import latest_policy_dir
    directory = latest_policy_dir(spec)
    if read_policy_meta(directory)["policy"] == "incom_aux" and AUX_WEIGHT is None:
        raise SystemExit("--relay RUN reads an incom_aux run's readout: give --aux W [--aux-points] first")
    reader = load(directory).eval()
    points = getattr(oracle.config, "points", None)
    if points is not None and getattr(reader.config, "points", None) != points:
        raise SystemExit(f"--relay {spec}: its points config differs from the oracle's (the env fuses the "
                         f"oracle's): {reader.config.points} vs {points}")
    if isinstance(reader, AuxInComPolicy):
        return lambda batch: reader.aux_prediction(batch).detach()
    if isinstance(reader, InComPolicy) and reader.config.keypoint_target:
        return KeypointReader(reader)
    raise SystemExit(f"--relay {spec}: {reader.name!r} is neither an incom_aux run nor an incom run with "
                     "a keypoint_target")


class KeypointReader:
    """An InCoM run's soft keypoint of the batch's points; ``spec`` is the run's: the env renders what it
    reads."""

    def __init__(self, policy):
        self.policy, self.spec = policy, policy.config.batch_spec()

    def __call__(self, batch) -> torch.Tensor:
        return self.policy.keypoint_position(self.policy.prepare_batch(batch)).detach()


class RelayConfig:
    """The oracle's config, whose batch spec is its reader's (the env renders the reader's inputs)."""

    def __init__(self, config, spec):
        self._config, self._spec = config, spec

    def __getattr__(self, name):
        return getattr(self._config, name)

    def batch_spec(self):
        return self._spec


class Wrapped:
    """A loaded policy seen through a wrapper that changes what its ``predict_action_chunk`` reads."""

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def eval(self):
        self.policy.eval()
        return self

    def reset(self):
        self.policy.reset()


class Relay(Wrapped):
    """An oracle policy whose proprio ends with KEY's xyz, fed ``read(batch)`` there instead (evaluation)."""

    def __init__(self, policy, read):
        self.policy, self.read = policy, read
        spec = getattr(read, "spec", None)  # a reader with its own inputs: the env makes those
        self.config = policy.config if spec is None else RelayConfig(policy.config, spec)

    def reset(self):
        super().reset()
        if isinstance(self.read, ColourReader):
            self.read.last = None  # a new episode, a new disc

    def predict_action_chunk(self, batch, generator=None):
        with torch.no_grad():
            pos = self.read(batch).to(batch["proprio"])
        return self.policy.predict_action_chunk({**batch, "proprio": torch.cat((batch["proprio"], pos), -1)},
                                                generator=generator)


class GivenKeypoint(Wrapped):
    """An InCoM keypoint run whose head reads the true xyz (the env's proprio's last entries, which the run
    itself never sees) in place of its own keypoint (evaluation)."""

    def __init__(self, policy):
        if not (isinstance(policy, InComPolicy) and policy.config.keypoint_target):
            raise SystemExit(f"--given-keypoint: {policy.name!r} is not an incom run with a keypoint_target")
        self.policy, self.config = policy, policy.config

    def predict_action_chunk(self, batch, generator=None):
        n = KEYS[KEY]
        given = torch.as_tensor(batch["proprio"][:, -n:], dtype=torch.float32, device=self.policy.device)
        self.policy._keypoint_and_weights = lambda _batch: (given, [])  # weights feed only the training loss
        try:
            return self.policy.predict_action_chunk({**batch, "proprio": batch["proprio"][:, :-n]},
                                                    generator=generator)
        finally:
            del self.policy._keypoint_and_weights


def install_given() -> None:
    """``Policy.load`` returns the run wrapped in a :class:`GivenKeypoint`."""
    from incom.policies.base import Policy
    load = Policy.load
    Policy.load = lambda *args, **kwargs: GivenKeypoint(load(*args, **kwargs))


def install_relay(spec: str) -> None:
    """``Policy.load`` (what ``incom eval`` calls) returns the oracle wrapped in a :class:`Relay`."""
    from incom.policies.base import Policy
    load = Policy.load

    def relay(*args, **kwargs):
        oracle = load(*args, **kwargs)
        return Relay(oracle, make_reader(spec, load, oracle))
    Policy.load = relay


def make_dataset(paths, config, **kwargs):
    return OracleDataset(incom.data.find_h5_files(paths), **incom.data.dataset_kwargs(config, **kwargs))


def make_env(task: str, *, n_points: int = 1024, sampling=None, render: bool = True, **_):
    """The oracle env as ``incom.envs.make`` builds its own: state-only unless the policy reads a camera."""
    from incom.envs import MAX_EPISODE_STEPS, make_raw, resolve_task
    return OracleEnv(make_raw(resolve_task(task), render=render), render=render, n_points=n_points,
                     sampling=sampling, max_episode_steps=MAX_EPISODE_STEPS)


def to_base(world_xy: np.ndarray, qpos: np.ndarray) -> np.ndarray:
    """``probe_position.on_table``'s inverse: world xy -> the base frame of Fetch's base pose (x, y, yaw)."""
    c, s = np.cos(qpos[:, 2]), np.sin(qpos[:, 2])
    dx, dy = world_xy[:, 0] - qpos[:, 0], world_xy[:, 1] - qpos[:, 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], 1)


def score(argv: list[str]) -> int:
    """Print the aux readout's error on ``--data``'s frames while the position matters (pick: before the
    grasp; place: before the release) beside what a blind policy can know at best: the scenes' mean place on
    the table, put in the base frame through the base pose in the proprio (the scored scenes' own mean, so a
    bound the blind cannot beat)."""
    p = argparse.ArgumentParser(prog="oracle.py score")
    p.add_argument("--run", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--reader", choices=("aux", "colour", "keypoint"), default="aux",
                   help="score the run's aux readout, the colour detector on the run's point path, or an "
                        "incom run's keypoint (its keypoint_target is the key)")
    a = p.parse_args(argv)
    if a.reader == "aux" and AUX_WEIGHT is None:
        raise SystemExit("score reads an incom_aux run's readout: give --aux W before it, or --reader colour")
    from probe_position import object_xy, trained_policy
    policy = trained_policy(a.run)
    read, key, ds = _reader(a.reader, policy, a.data)
    xyz, _, grasped = object_xy(ds, key)
    pred, rows, qpos = read_frames(read, ds, scored_frames(ds, key, grasped, a.stride),
                                   fresh=a.reader == "colour")
    readout = {"colour": "colour detector", "keypoint": f"keypoint_target={key}"}.get(
        a.reader, "aux keypoint (points)" if AUX_POINTS else "aux head (voxel tokens)")
    print_scores(f"{a.run} on {a.data}", key, xyz, pred, rows, qpos, readout)
    return 0


def scored_frames(ds, key: str, grasped: dict, stride: int) -> list[int]:
    """Every ``stride``-th frame while the position matters: place's goal while held, pick's object before
    the grasp."""
    held = key == "goal_pos_wrt_base"
    frames = [(i, *ds.index.locate(i)) for i in range(len(ds))]
    return [i for i, e, t in frames if t % stride == 0 and grasped[e][t] == held]


def read_frames(read, ds, index: list[int], fresh: bool = False):
    """``read``'s xy estimate of ``ds``'s frames ``index``, their (episode, step) and base pose (qpos x, y,
    yaw); ``fresh``: a colour reader's last estimate is dropped between batches (several episodes)."""
    from torch.utils.data import DataLoader, Subset
    pred, rows, qpos = [], [], []
    with torch.no_grad():
        for batch in DataLoader(Subset(ds, index), batch_size=32):
            if fresh:
                read.last = None  # NaN where none is found: no estimate carries over
            pred.append(read(batch)[:, :2].numpy())
            rows += list(zip(batch["episode_index"].tolist(), batch["step"].tolist()))
            qpos.append(batch["proprio"][:, :3].numpy())  # Fetch's proprio starts with qpos: base x, y, yaw
    return np.concatenate(pred).astype(np.float64), rows, np.concatenate(qpos).astype(np.float64)


def print_scores(title: str, key: str, xyz: dict, pred, rows, qpos, readout: str) -> None:
    """The readout's error beside the blind bound (the scored scenes' mean place on the table, put in the
    base frame through each frame's base pose), overall and by the position's distance from the base."""
    from probe_position import on_table, r2
    y = np.stack([xyz[e][t][:2] for e, t in rows]).astype(np.float64)
    world = on_table(y, qpos)
    blind = to_base(np.broadcast_to(world.mean(0), world.shape), qpos)
    missing = np.isnan(pred).any(1)
    if missing.any():
        print(f"{missing.mean():.1%} of frames show no point of the disc's colour: scored at the blind guess")
        pred[missing] = blind[missing]
    print(f"{title}: {len({e for e, _ in rows})} episodes, {len(y)} frames, {key}; on the "
          f"table it spreads {world.std(0)[0] * 100:.1f} / {world.std(0)[1] * 100:.1f} cm (x / y std)")
    print("| readout | R² x, base frame | R² y | R² on the table (world xy) | xy error, median cm | 90th % |")
    print("|---|---|---|---|---|---|")
    errors = {}
    for name, guess in ((readout, pred), ("blind: the mean place on the table", blind)):
        errors[name] = err = np.linalg.norm(guess - y, axis=1) * 100
        rx, ry = r2(y, guess)
        print(f"| {name} | {rx:.3f} | {ry:.3f} | {r2(world, on_table(guess, qpos)).mean():.3f} "
              f"| {np.median(err):.1f} | {np.percentile(err, 90):.1f} |")
    far = np.linalg.norm(y, axis=1)
    print("\n| distance from the base | frames | " + " | ".join(f"{n}: median cm" for n in errors) + " |")
    print("|---|---|" + "---|" * len(errors))
    for lo, hi in ((0.0, 1.0), (1.0, 1.6), (1.6, 99.0)):
        band = (far >= lo) & (far < hi)
        cells = " | ".join(f"{np.median(e[band]):.1f}" if band.any() else "" for e in errors.values())
        print(f"| {lo:g}-{hi:g} m | {band.sum()} | {cells} |")


def _reader(kind: str, policy, data: str):
    """(batch -> (B, 3) estimate, the key it estimates, the run's dataset on ``data``) for ``score``."""
    if kind == "keypoint":
        key = policy.config.keypoint_target
        if key is None:
            raise SystemExit("--reader keypoint scores an incom run trained with --set keypoint_target=KEY")
        ds = ManiSkillH5Dataset(incom.data.find_h5_files([data]), **incom.data.dataset_kwargs(policy.config))
        return lambda batch: policy.keypoint_position(policy.prepare_batch(batch)), key, ds
    read = policy.aux_prediction if kind == "aux" else ColourReader(torch.full((3,), float("nan")))
    return read, KEY, make_dataset([data], policy.config)


def zero_history() -> None:
    """The `mlp`'s history features, zeroed (same shape: the network is unchanged)."""
    from incom.policies import mlp
    features = mlp.history_features
    mlp.history_features = lambda policy, batch: torch.zeros_like(features(policy, batch))


def main() -> int:
    global KEY, AUX_WEIGHT, AUX_FEED, AUX_TF, AUX_POINTS, RELAY, ZERO_HISTORY
    argv = sys.argv[1:]
    if argv[:1] == ["--zero-history"]:
        ZERO_HISTORY, argv = True, argv[1:]
        zero_history()
    if argv[:1] == ["--key"]:
        if len(argv) < 2:
            raise SystemExit(f"--key needs a value, one of {sorted(KEYS)}")
        KEY, argv = argv[1], argv[2:]
        if KEY not in KEYS:
            raise SystemExit(f"--key must be one of {sorted(KEYS)}, got {KEY!r}")
    if argv[:1] in (["--aux"], ["--aux-feed"], ["--aux-tf"]):
        AUX_FEED, AUX_TF = argv[0] == "--aux-feed", argv[0] == "--aux-tf"
        try:
            AUX_WEIGHT, argv = float(argv[1]), argv[2:]
        except (IndexError, ValueError):
            raise SystemExit(f"{argv[0]} needs a loss weight (a number)") from None
        if not 0 <= AUX_WEIGHT < float("inf"):
            raise SystemExit(f"the aux loss weight must be finite and >= 0, got {AUX_WEIGHT}")
        if argv[:1] == ["--aux-points"]:
            AUX_POINTS, argv = True, argv[1:]
    if argv[:1] == ["--relay"]:
        if len(argv) < 3 or argv[2] != "eval":
            raise SystemExit("--relay READER goes before eval: --relay colour|RUN eval --run ORACLE_RUN ...")
        if KEYS[KEY] != 3:
            raise SystemExit(f"--relay fills a position (xyz); --key {KEY} is a pose")
        RELAY, argv = argv[1], argv[2:]
    if argv[:1] == ["--given-keypoint"]:
        if argv[1:2] != ["eval"] or KEYS[KEY] != 3:
            raise SystemExit("--given-keypoint goes before eval, with --key obj_pos_wrt_base (an xyz)")
        argv = argv[1:]
        install_given()
    incom.data.make_dataset = make_dataset
    if RELAY is not None:
        install_relay(RELAY)
    elif AUX_WEIGHT is None:
        incom.envs.make = make_env
    if argv[:1] == ["score"]:
        return score(argv[1:])
    return cli_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
