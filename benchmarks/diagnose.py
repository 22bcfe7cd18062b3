"""Diagnostics behind benchmarks/results/quickstart.md (session 3): failing policy: pipeline bug or under-fit?

  replay   POLICY-free: replay a demo's actions in the live env; max |env - h5 reader obs| per key, some steps
  teacher  teacher-forced along a demo: the policy's first base action (v, w) vs the expert's, every 6 steps
  heldout  held-out action MSE (incom.heldout) on a demo folder
  rollouts closed-loop episodes on given env seeds (e.g. the policy's own demo seeds), success, base summary
  ood      closed loop on one env seed: at each re-plan the largest |normalised proprio|, head/torso actions
  drift    from eval JSONs (untrimmed) and demos: per episode, the largest sum of |head/torso action| in it

Commands used (1 thread each; ood and drift in session 5):
  python benchmarks/diagnose.py replay --demo /work/exp/demos/close/HabLiteClose-v0_seed001000.h5
  python benchmarks/diagnose.py teacher --policy RUN/checkpoints/step_0001500/policy --demo <same h5>
  python benchmarks/diagnose.py heldout --policy <policy dir> --data /work/exp/tables/demos/close_heldout
  python benchmarks/diagnose.py rollouts --policy <policy dir> --env-seeds 1000 1001 1002 1003 1004 1005
  python benchmarks/diagnose.py ood --policy <policy dir> --env-seed 1 --steps 24
  python benchmarks/diagnose.py drift --evals /work/exp/s4/eval_*.json --demos runs/quickstart/demos
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from incom.batch import OBS_KEYS
from incom.data.maniskill_h5 import ManiSkillH5Dataset
from incom.policies.base import Policy

POINT_KEYS = ("point_cloud", "point_rgb", "point_mask")  # subsampled at random: compared by their mean only


def replay(args) -> None:
    from pathlib import Path

    import h5py

    from incom import envs
    ds = ManiSkillH5Dataset([args.demo], horizon=8, history=8)
    with h5py.File(args.demo) as f:
        actions = f["traj_0/actions"][:]
    meta = json.loads(Path(args.demo).with_suffix(".json").read_text())
    env = envs.make(meta["env_info"]["env_id"], n_points=1024)
    obs, _ = env.reset(seed=meta["episodes"][0]["episode_seed"])
    for t in range(max(args.steps) + 1):
        if t in args.steps:
            ref = ds[t]
            for k in sorted(obs):
                a, b = np.asarray(obs[k], np.float64), ref[k].numpy().astype(np.float64)
                what = (f"mean {a.mean():.4f} vs {b.mean():.4f}" if k in POINT_KEYS
                        else f"max diff {np.abs(a - b).max():.5f}")
                print(f"step {t:3d} {k:12s} {what}")
        obs, *_ = env.step(actions[t])


def teacher(args) -> None:
    policy = Policy.load(args.policy, overrides=args.overrides)
    ds = ManiSkillH5Dataset([args.demo], horizon=policy.config.horizon, history=policy.config.history)
    g = torch.Generator().manual_seed(0)
    base = list(policy.layout.base)
    print("step  expert (v, w)   policy (v, w)   arm mean |error|")
    for t in range(0, len(ds), 6):
        d = ds[t]
        obs = {k: v[None] for k, v in d.items() if k in OBS_KEYS or k in ("action_history", "history_mask")}
        pred, exp = policy.predict_action_chunk(obs, generator=g)[0].numpy(), d["actions"].numpy()
        arm = np.abs(pred[:, list(policy.layout.arm)] - exp[:, list(policy.layout.arm)]).mean()
        print(f"{t:4d}  {np.round(exp[0, base], 2)}  {np.round(pred[0, base], 2)}  {arm:.3f}")


def heldout(args) -> None:
    from incom.heldout import heldout_error
    policy = Policy.load(args.policy, overrides=args.overrides)
    ds = ManiSkillH5Dataset([args.data], horizon=policy.config.horizon, history=policy.config.history)
    print(json.dumps(heldout_error(policy, ds, samples=256, batch_size=32, seed=0)))


def rollouts(args) -> None:
    from incom import envs
    from incom.evaluate import run_episode
    policy = Policy.load(args.policy, overrides=args.overrides)
    env = envs.make(args.task, n_points=1024)
    wins = 0
    for s in args.env_seeds:
        r = run_episode(policy, env, 0, s, execute=args.execute)  # seed 0, episode s = env seed s
        a = np.array(r["actions"])[:, list(policy.layout.base)]
        wins += r["success"]
        print(f"env seed {s}: success {r['success']} steps {r['steps']} mean v {a[:, 0].mean():.2f} "
              f"mean |w| {np.abs(a[:, 1]).mean():.2f}", flush=True)
    print(f"success {wins}/{len(args.env_seeds)}")


def ood(args) -> None:
    from incom import envs
    from incom.history import ActionHistory
    from incom.observation import observation_to_batch
    policy = Policy.load(args.policy, overrides=args.overrides).eval()
    env = envs.make(args.task, n_points=1024)
    obs, _ = env.reset(seed=args.env_seed)
    history, queue = ActionHistory(policy.config.history, policy.config.action_dim), []
    names = policy.layout.names
    print("step  max|z| (proprio dim, raw value)  first action of the chunk: " + " ".join(names[7:]))
    for step in range(args.steps):
        batch = observation_to_batch(obs, history, policy.config.batch_spec())
        if not queue:
            z = policy.normalizer.normalize_proprio(batch["proprio"].float())[0]
            chunk = policy.predict_action_chunk(batch)[0].numpy()
            queue, i = list(chunk[:args.execute]), int(z.abs().argmax())
            print(f"{step:4d}  {z[i].abs():8.1f} ({i:2d}, {batch['proprio'][0, i]:.4f})  "
                  f"{np.round(chunk[0, 7:], 3)}")
        action = queue.pop(0)
        obs, *_ = env.step(action)
        history.extend(action)


def drift(args) -> None:
    import glob
    from pathlib import Path

    import h5py
    body = slice(8, 11)  # Fetch head pan, head tilt, torso
    for path in args.evals:
        eps = json.loads(Path(path).read_text())["episodes"]
        s = [np.abs(np.array(e["actions"])[:, body]).sum(0).max() for e in eps]
        print(f"{path}: {len(s)} episodes, min {min(s):.1f}, median {np.median(s):.1f}")
    demos = []
    for f in sorted(glob.glob(f"{args.demos}/*.h5")):
        with h5py.File(f) as h:
            demos.append(np.abs(h["traj_0/actions"][:, body]).sum(0).max())
    print(f"{args.demos}: {len(demos)} demos, max {max(demos):.2f}")


def main() -> None:
    from incom.config import parse_overrides
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("replay")
    r.add_argument("--demo", required=True)
    r.add_argument("--steps", type=int, nargs="+", default=[0, 1, 20, 59])
    d = sub.add_parser("drift")
    d.add_argument("--evals", nargs="+", required=True)
    d.add_argument("--demos", required=True)
    for name in ("teacher", "heldout", "rollouts", "ood"):
        q = sub.add_parser(name)
        q.add_argument("--policy", required=True)
        q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
        if name == "teacher":
            q.add_argument("--demo", required=True)
        if name == "heldout":
            q.add_argument("--data", required=True)
        if name == "rollouts":
            q.add_argument("--env-seeds", type=int, nargs="+", required=True)
        if name == "ood":
            q.add_argument("--env-seed", type=int, default=1)
            q.add_argument("--steps", type=int, default=24)
        if name in ("rollouts", "ood"):
            q.add_argument("--task", default="close")
            q.add_argument("--execute", type=int, default=4)
    args = p.parse_args()
    args.overrides = parse_overrides(getattr(args, "set", []))
    torch.set_num_threads(1)
    {"replay": replay, "teacher": teacher, "heldout": heldout, "rollouts": rollouts, "ood": ood,
     "drift": drift}[args.cmd](args)


if __name__ == "__main__":
    main()
