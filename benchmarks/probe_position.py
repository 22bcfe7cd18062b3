"""Linear probe: how well does c (InCoM's conditioning tokens) say where the object is?

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/probe_position.py --data runs/demos/pick [--stride 3]

One random-init tiny InCoM (fixed seed) encodes demo frames twice, with ``token_positions`` off and on (same
weights); with ``--run``, a trained InCoM (its last checkpoint, its own config) encodes them once instead
(``trained``): probe it on demos it was not trained on (held-out seeds) to ask whether training taught c where
the object is. Ridge regression from c's voxel tokens to the object's base-frame xy
(obs/extra/obj_pose_wrt_base: privileged, never in the policy's input) is scored by out-of-fold R² over
episode-grouped folds (frames of one episode never straddle train and test); the ridge strength is chosen by
inner grouped CV on the training folds. Features: ``mean`` = each level's voxel tokens mean-pooled (3 x D),
``concat`` = every voxel token slot (3 x max_tokens x D, Morton order, zero-padded). ``proprio`` (what the
``mlp`` floor sees) is the reference.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import time

import h5py
import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from incom.batch import OBS_KEYS
from incom.config import replace
from incom.data import make_dataset
from incom.policies import make_policy, policy_class

ALPHAS = np.logspace(-3, 5, 17)
TARGET_KEYS = {"object": "obj_pose_wrt_base", "goal": "goal_pos_wrt_base"}  # privileged, probe targets only


def build_policies(seed: int, proprio_dim: int, max_tokens: int | None):
    """The same random-init tiny InCoM with token positions on and off."""
    torch.manual_seed(seed)
    on = make_policy("incom", "tiny", proprio_dim=proprio_dim, token_positions=True,
                     **{"points.max_tokens": max_tokens}).eval()
    off = type(on)(replace(on.config, token_positions=False)).eval()
    off.load_state_dict(on.state_dict())
    return on, off


def voxel_features(policy, obs: dict, obj: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean-pooled per level, concatenated slots) of c's voxel tokens for one batch, and per level whether
    a token of c lies within one voxel (that level's size) of the object's centre ``obj`` (B, 3)."""
    levels, placed = [], policy._placed
    policy._placed = lambda level, origin=None: levels.append(level) or placed(level, origin)
    try:
        enc = policy.encode(obs, policy._normalized(obs), with_losses=False)
    finally:
        del policy._placed
    cond, mask = enc["cond"], enc["cond_mask"].float()
    means, slots, near, start = [], [], [], 0
    cap = policy.config.points.max_tokens  # None: slot counts vary between batches, so no concat features
    for k, level in enumerate(levels):
        n = level.mask.shape[1]
        dist = (level.pos - obj[:, None]).norm(dim=-1).masked_fill(~level.mask, float("inf"))
        near.append(dist.min(1).values <= policy.config.points.voxel_size * 2**k)
        tok, m = cond[:, start:start + n], mask[:, start:start + n, None]
        means.append((tok * m).sum(1) / m.sum(1).clamp_min(1))
        if cap is not None:
            slots.append(torch.nn.functional.pad(tok * m, (0, 0, 0, cap - n)).flatten(1))
        start += n
    concat = torch.cat(slots, 1).numpy() if slots else np.zeros((len(cond), 0))
    return torch.cat(means, 1).numpy(), concat, torch.stack(near, 1).numpy()


def on_table(base_xyz: np.ndarray, qpos: np.ndarray) -> np.ndarray:
    """Base-frame points -> world xy (the table is fixed there); Fetch's qpos starts with base x, y, yaw."""
    c, s = np.cos(qpos[:, 2]), np.sin(qpos[:, 2])
    x, y = base_xyz[:, 0], base_xyz[:, 1]
    return np.stack([c * x - s * y + qpos[:, 0], s * x + c * y + qpos[:, 1]], 1)


def object_xy(dataset, key: str = "obj_pose_wrt_base") -> tuple[dict, dict, dict]:
    """(episode, step) -> the object's (``key="goal_pos_wrt_base"``: place's goal's) xyz in the base frame,
    its xy on the table (world frame: what the proprio's base pose cannot tell), and whether the object is
    grasped, from the demo files."""
    xyz, world, grasped = {}, {}, {}
    for e, ep in enumerate(dataset.episodes):
        with h5py.File(dataset.files[ep.file], "r") as f:
            extra = f[ep.key]["obs/extra"]
            xyz[e], grasped[e] = extra[key][:, :3], extra["is_grasped"][:, 0] > 0.5
            world[e] = on_table(xyz[e], f[ep.key]["obs/agent/qpos"][:len(xyz[e]), :3])
    return xyz, world, grasped


def trained_policy(run: str):
    """A trained run's last checkpoint, for evaluation (its own config, points path included)."""
    from incom.checkpoint import latest_policy_dir
    from incom.policies.base import Policy
    return Policy.load(latest_policy_dir(run)).eval()


def collect(args):
    trained = trained_policy(args.run) if args.run else None
    config = trained.config if trained else policy_class("incom").preset_config("tiny")
    dataset = make_dataset([args.data], config)
    if trained:
        policies = {"trained": trained}
    else:
        on, off = build_policies(args.seed, dataset.proprio_dim, args.max_tokens)
        policies = {"off": off, "on": on}
    xy, world, grasped = object_xy(dataset, TARGET_KEYS[args.object])
    target = xy if args.target == "base" else world
    index = [i for i in range(len(dataset)) if dataset.index.locate(i)[1] % args.stride == 0]
    loader = DataLoader(Subset(dataset, index), batch_size=args.batch_size, num_workers=0)
    feats = {f"{n}_{kind}": [] for n in policies for kind in ("mean", "concat")} | {"proprio": []}
    rows, near = [], []
    with torch.no_grad():
        for batch in loader:
            obs = {k: v for k, v in batch.items() if k in OBS_KEYS}
            pairs = list(zip(batch["episode_index"].tolist(), batch["step"].tolist()))
            obj = torch.as_tensor(np.stack([xy[e][t] for e, t in pairs]), dtype=torch.float32)
            for name, policy in policies.items():
                mean, concat, close = voxel_features(policy, obs, obj)
                feats[f"{name}_mean"].append(mean)
                feats[f"{name}_concat"].append(concat)
            feats["proprio"].append(batch["proprio"].numpy())
            rows, near = rows + pairs, near + [close]
    X = {k: np.concatenate(v).astype(np.float64) for k, v in feats.items()}
    y = np.stack([target[e][t][:2] for e, t in rows]).astype(np.float64)
    held = np.array([grasped[e][t] for e, t in rows])
    return X, y, np.array([e for e, _ in rows]), held, np.concatenate(near)


def ridge_predictions(Xtr, ytr, Xte, alphas) -> np.ndarray:
    """(len(alphas), n_test, 2) ridge predictions (standardised features, centred targets) in dual form: one
    eigendecomposition of the n x n Gram matrix serves every alpha, and n (frames) << dims (concat)."""
    mu, sd = Xtr.mean(0), Xtr.std(0) + 1e-8
    A, B = (Xtr - mu) / sd, (Xte - mu) / sd
    ym = ytr.mean(0)
    lam, U = np.linalg.eigh(A @ A.T)
    UTy, BU = U.T @ (ytr - ym), (B @ A.T) @ U
    return np.stack([BU @ (UTy / (lam.clip(0) + a)[:, None]) + ym for a in alphas])


def r2(y: np.ndarray, pred: np.ndarray) -> np.ndarray:
    return 1 - ((y - pred) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)


def grouped_folds(groups: np.ndarray, k: int) -> list[np.ndarray]:
    episodes = np.unique(groups)
    return [np.isin(groups, episodes[i::k]) for i in range(k)]


def out_of_fold(X, y, groups, folds: int) -> np.ndarray:
    """Out-of-fold predictions; each outer fold picks its alpha by inner grouped CV on its training part."""
    pred = np.zeros_like(y)
    for test in grouped_folds(groups, folds):
        tr = ~test
        inner = np.zeros((len(ALPHAS), tr.sum(), 2))
        for val in grouped_folds(groups[tr], folds - 1):
            inner[:, val] = ridge_predictions(X[tr][~val], y[tr][~val], X[tr][val], ALPHAS)
        best = int(np.argmax([r2(y[tr], p).mean() for p in inner]))
        pred[test] = ridge_predictions(X[tr], y[tr], X[test], ALPHAS[best:best + 1])[0]
    return pred


def features(a):
    """``collect``'s arrays, from ``--cache`` when it exists (written there otherwise)."""
    if a.cache and os.path.exists(a.cache):
        z = np.load(a.cache)
        return ({k[2:]: z[k] for k in z.files if k.startswith("X_")}, z["y"], z["groups"], z["grasped"],
                z["near"])
    X, y, groups, grasped, near = collect(a)
    if a.cache:
        os.makedirs(os.path.dirname(a.cache) or ".", exist_ok=True)
        np.savez(a.cache, y=y, groups=groups, grasped=grasped, near=near,
                 **{f"X_{k}": v for k, v in X.items()})
    return X, y, groups, grasped, near


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="pick (or place, with --object goal) demo folder")
    p.add_argument("--stride", type=int, default=3, help="every k-th frame of each episode")
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="policy init seed")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--cache", help="save the encoded features here (.npz), or reuse them if it exists")
    p.add_argument("--max-tokens", type=lambda v: None if v == "none" else int(v), default=32,
                   help="voxel tokens kept a level (the tiny preset's 32; 'none' = all)")
    p.add_argument("--target", choices=("base", "world"), default="base",
                   help="the object's xy in the base frame, or on the table (world frame)")
    p.add_argument("--object", choices=tuple(TARGET_KEYS), default="object",
                   help="probe the object's position, or place's goal (the red disc)")
    p.add_argument("--before-grasp", action="store_true",
                   help="fit and score on the frames before the grasp (--object goal: before the release)")
    p.add_argument("--run", help="probe this trained InCoM run's last checkpoint instead (its own config)")
    a = p.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    X, y, groups, grasped, near = features(a)
    # Pick's object matters before the grasp, place's goal before the release (while the object is held).
    early, phrase = (grasped, "before the release") if a.object == "goal" else (~grasped, "before the grasp")
    if a.before_grasp:  # fit and score on those frames only (the carried object's positions span far more)
        X, y, groups, early, near = ({k: v[early] for k, v in X.items()}, y[early], groups[early],
                                     early[early], near[early])
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], check=False, capture_output=True,
                            text=True).stdout
    print(f"commit {commit.strip()}, {len(np.unique(groups))} episodes, {len(y)} frames (stride {a.stride}), "
          f"{early.sum()} {phrase}; encode {time.perf_counter() - t0:.0f} s; "
          f"load avg {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; "
          + (f"trained run {a.run}" if a.run else f"max_tokens {a.max_tokens}"))
    print("frames with a token of c within one voxel of the object, levels S/M/D: "
          + " / ".join(f"{f:.0%}" for f in near.mean(0)))
    print(f"| features | dims | R² x | R² y | R² xy | R² xy, frames {phrase} |")
    print("|---|---|---|---|---|---|")
    # With the proprio beside c: what c adds to what the mlp floor already knows (the base pose tells a lot).
    rows = {n: f for n, f in X.items() if f.shape[1]}
    rows |= {f"{n} + proprio": np.concatenate([f, X["proprio"]], 1)
             for n, f in rows.items() if n != "proprio"}
    for name, feats in rows.items():
        pred = out_of_fold(feats, y, groups, a.folds)
        rx, ry = r2(y, pred)
        pre = r2(y[early], pred[early]).mean()
        print(f"| {name} | {feats.shape[1]} | {rx:.3f} | {ry:.3f} | {(rx + ry) / 2:.3f} | {pre:.3f} |")


if __name__ == "__main__":
    main()
