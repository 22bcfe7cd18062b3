"""Diagnostics behind benchmarks/results/quickstart.md (session 3): failing policy: pipeline bug or under-fit?

  replay   POLICY-free: replay a demo's actions in the live env; max |env - h5 reader obs| per key, some steps
  teacher  teacher-forced along a demo: the policy's first base action (v, w) vs the expert's, every 6 steps
  heldout  held-out action MSE (incom.heldout) on a demo folder
  rollouts closed-loop episodes on given env seeds (e.g. the policy's own demo seeds), success, base summary
  ood      closed loop on one env seed: at each re-plan the largest |normalised proprio|, head/torso actions
  drift    from eval JSONs (untrimmed) and demos: per episode, the largest sum of |head/torso action| in it
  onset    teacher-forced around each held-out demo's arm onset: predicted vs expert |arm|, with the true
           action history and with its arm joints zeroed (as if the arm had not started); issue 20's proxy
  onset-eval  from eval JSONs: per episode the closed-loop arm onset step (and its place in the executed
           chunk) and success, against the demos' onset steps; with --expert also the scripted expert's onset
           and success step on the same env seed (state-only env, seconds per episode)
  release-eval  place, from eval JSONs: replays each episode's recorded actions on its env seed (state-only
           env) and reports where the object was let go: step, object-goal offset in the base frame (ahead,
           left), base-goal distance, height above its rest; with --expert the scripted expert's on the same
           seed; the replay's end distance beside the one eval recorded checks that the replay is faithful;
           --pool also summarises all the files' episodes together (one run's evaluation seeds); --plot
           PNG draws each run's release against the disc across the table (a panel per run: the files of
           one folder, RUN/eval/ counting as RUN)

|arm| is the mean over the 7 arm joints (Fetch arm_0..arm_6, not the gripper, head or torso) of |action| in
the env's action units (what the h5 demos hold and env.step takes, before the policy's normaliser); the onset
is the first step where it exceeds --threshold (0.3).

Commands used (1 thread each; ood and drift in session 5):
  python benchmarks/diagnose.py replay --demo /work/exp/demos/close/HabLiteClose-v0_seed001000.h5
  python benchmarks/diagnose.py teacher --policy RUN/checkpoints/step_0001500/policy --demo <same h5>
  python benchmarks/diagnose.py heldout --policy <policy dir> --data /work/exp/tables/demos/close_heldout
  python benchmarks/diagnose.py rollouts --policy <policy dir> --env-seeds 1000 1001 1002 1003 1004 1005
  python benchmarks/diagnose.py ood --policy <policy dir> --env-seed 1 --steps 24
  python benchmarks/diagnose.py drift --evals /work/exp/s4/eval_*.json --demos runs/quickstart/demos
  python benchmarks/diagnose.py onset --policy RUN/checkpoints/step_0001200/policy \
      --data runs/demos/close_heldout
  python benchmarks/diagnose.py onset-eval --evals RUN/eval/close_seed1.json --demos runs/demos/close_heldout
  python benchmarks/diagnose.py onset-eval --evals RUN/eval/close_seed1.json --demos runs/demos/close --expert
  python benchmarks/diagnose.py release-eval --evals RUN/eval/place_seed1.json --expert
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
# Mean |arm joint action|: the scripted `close` expert's small pre-reach adjustments peak at 0.12 (at step 1
# and a few steps before the reach), its reach starts at ~0.99: 0.3 finds the reach, 0.1 the blips.
ARM_THRESHOLD = 0.3
OFFSETS = range(-2, 13)  # steps around the demo's arm onset the probe predicts at
SUMMARY_OFFSETS = range(7)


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


def arm_joints(names) -> list[int]:
    """The arm joints' dims (Fetch: 0:7); ``layout.arm`` would add the gripper, head and torso."""
    dims = [i for i, n in enumerate(names) if n.startswith("arm_")]
    if not dims:
        raise ValueError(f"action layout {list(names)} has no arm_* joints (the onset probe is for Fetch)")
    return dims


def arm_magnitude(actions, dims) -> np.ndarray:
    """(T,) mean |action| over the arm joints at each step of a (T, A) action array."""
    return np.abs(np.asarray(actions, np.float64)[:, dims]).mean(1)


def onset_step(actions, dims, threshold: float = ARM_THRESHOLD) -> int | None:
    """The first step whose mean |arm joint action| exceeds ``threshold``; None when the arm never does."""
    above = np.flatnonzero(arm_magnitude(actions, dims) > threshold)
    return int(above[0]) if above.size else None


def chunk_position(step: int, replans) -> int:
    """1-based place of ``step``'s action in the chunk it was executed from (re-plans at ``replans``)."""
    return step - max(r for r in replans if r <= step) + 1


def _demo_actions(folder):
    """Every episode's (T, A) actions in a demo folder, in file order."""
    import h5py

    from incom.data.maniskill_h5 import find_h5_files
    for path in find_h5_files([folder]):
        with h5py.File(path) as f:
            keys = sorted((k for k in f if k.startswith("traj_")), key=lambda k: int(k[5:]))
            yield from (f[k]["actions"][:] for k in keys)


def _arm_zeroed(obs: dict, dims) -> dict:
    """The batch with its action history's arm joints at 0 in raw units, as if the arm had not moved."""
    hist = obs["action_history"].clone()
    hist[..., dims] = 0.0
    return dict(obs, action_history=hist)


def _predicted_arm(policy, obs: dict, dims, seed: int) -> np.ndarray:
    """Mean |arm| of the first action of each predicted chunk; the same noise for a given seed."""
    chunk = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(seed))
    return arm_magnitude(chunk[:, 0].numpy(), dims)


def _probe_demo(policy, ds, e: int, start: int, dims) -> dict[int, tuple[float, float, float]]:
    """{offset: (expert, pred true history, pred arm-zeroed history)} around one demo's arm onset."""
    from torch.utils.data import default_collate
    length = ds.episodes[e].length
    offsets = [k for k in OFFSETS if 0 <= start + k < length]
    samples = [ds[int(ds.index.starts[e]) + start + k] for k in offsets]
    obs = {k: v for k, v in default_collate(samples).items() if k in OBS_KEYS}
    expert = arm_magnitude(torch.stack([s["actions"][0] for s in samples]).numpy(), dims)
    true, zeroed = (_predicted_arm(policy, o, dims, seed=e) for o in (obs, _arm_zeroed(obs, dims)))
    return {k: (expert[i], true[i], zeroed[i]) for i, k in enumerate(offsets)}


def onset(args) -> None:
    import h5py

    from incom.data import make_dataset
    policy = Policy.load(args.policy, overrides=args.overrides).eval()
    dims = arm_joints(policy.layout.names)
    ds = make_dataset([args.data], policy.config)
    if not isinstance(ds, ManiSkillH5Dataset):  # the probe reads each demo's actions from its h5 file
        raise ValueError(f"{args.data}: the onset probe reads ManiSkill h5 demos")  # noqa: TRY004
    rows, starts = {k: [] for k in OFFSETS}, []
    for e, ep in enumerate(ds.episodes):
        with h5py.File(ds.files[ep.file]) as f:
            start = onset_step(f[ep.key]["actions"][:], dims, args.threshold)
        if start is None:
            continue  # the arm never moves in this demo: no onset to probe
        starts.append(start)
        for k, figures in _probe_demo(policy, ds, e, start, dims).items():
            rows[k].append(figures)
    if not starts:
        raise ValueError(f"{args.data}: no demo's arm exceeds |arm| {args.threshold}")
    _print_onset_table(args, rows, starts)


def _print_onset_table(args, rows: dict, starts: list[int]) -> None:
    mean = {k: np.mean(v, axis=0) for k, v in rows.items() if v}
    print(f"{args.policy} on {args.data}: {len(starts)} demos, expert arm onset (|arm| > {args.threshold}) "
          f"at steps {min(starts)}-{max(starts)}, median {np.median(starts):.0f}")
    print("offset  demos  expert  pred(true hist)  pred(arm-zeroed hist)")
    for k, (exp, true, zeroed) in mean.items():
        print(f"{k:+6d}  {len(rows[k]):5d}  {exp:6.3f}  {true:15.3f}  {zeroed:21.3f}")
    exp, true, zeroed = np.mean([mean[k] for k in SUMMARY_OFFSETS if k in mean], axis=0)
    half = next((k for k, m in mean.items() if k >= 0 and m[2] > m[0] / 2), None)
    print(f"summary: mean |arm| over offsets {SUMMARY_OFFSETS[0]}..{SUMMARY_OFFSETS[-1]}: expert {exp:.3f}, "
          f"true hist {true:.3f}, arm-zeroed hist {zeroed:.3f}; arm-zeroed > expert/2 first at offset "
          f"{'never' if half is None else f'{half:+d}'}")


def _episode_onset(e: dict, dims, threshold: float, expert: dict | None = None) -> int | None:
    """One eval episode's closed-loop arm onset, printed with its place in the executed chunk and success
    (and, given ``expert``, the scripted expert's onset and success step on the same env seed)."""
    o = onset_step(np.array(e["actions"]), dims, threshold)
    where = ("" if o is None or not e["replan_steps"]  # temporal ensembling re-plans every step: no chunks
             else f" (action {chunk_position(o, e['replan_steps'])} of its chunk)")
    done = "" if e.get("success_step") is None else f" at step {e['success_step']}"
    line = (f"  env seed {e['env_seed']}: arm onset {'never' if o is None else o}{where}, "
            f"success {e['success']}")
    if expert is not None:
        line += f"{done}; expert onset {expert['onset']}, success at step {expert['success_step']}"
    print(line)
    return o


def expert_onsets(task: str, env_seeds, dims, threshold: float) -> dict[int, dict]:
    """{env seed: {"onset", "success_step"}} of the scripted expert on a state-only env (no rendering)."""
    from tqdm import tqdm

    from incom.envs import make_raw
    from incom.envs.experts import Expert
    env, out = make_raw(task, render=False), {}
    try:
        for seed in tqdm(env_seeds, desc="expert", dynamic_ncols=True):
            out[seed] = _expert_episode(env, Expert, seed, dims, threshold)
    finally:
        env.close()
    return out


def _expert_run(env, expert_cls, seed: int, max_steps: int = 200) -> tuple[list, int | None]:
    """The scripted expert's actions on ``seed`` until its first success (or ``max_steps``), and that step."""
    env.reset(seed=seed)
    expert, actions = expert_cls(env.unwrapped), []
    for t in range(max_steps):
        actions.append(expert.act())
        if bool(env.step(actions[-1])[-1]["success"]):
            return actions, t + 1
    return actions, None


def _expert_episode(env, expert_cls, seed: int, dims, threshold: float, max_steps: int = 200) -> dict:
    actions, first = _expert_run(env, expert_cls, seed, max_steps)
    return {"onset": onset_step(np.array(actions), dims, threshold), "success_step": first}


def onset_eval(args) -> None:
    from pathlib import Path

    from incom.layout import FETCH
    dims = arm_joints(FETCH.names)  # eval JSONs do not name their layout; every HabLite task is Fetch
    demos = [onset_step(a, dims, args.threshold) for a in _demo_actions(args.demos)]
    demos = [s for s in demos if s is not None]
    if not demos:
        raise ValueError(f"{args.demos}: no demo's arm exceeds |arm| {args.threshold}")
    lo, hi = min(demos), max(demos)
    print(f"{args.demos}: {len(demos)} demos, arm onset (|arm| > {args.threshold}) at steps {lo}-{hi}, "
          f"median {np.median(demos):.0f}")
    for path in args.evals:
        result = json.loads(Path(path).read_text())
        eps = result["episodes"]
        experts = (expert_onsets(result["task"], [e["env_seed"] for e in eps], dims, args.threshold)
                   if args.expert else {})
        print(f"{path}:")
        onsets = [o for o in (_episode_onset(e, dims, args.threshold, experts.get(e["env_seed"]))
                              for e in eps) if o is not None]
        median = f"median onset {np.median(onsets):.0f}" if onsets else "no onset"
        print(f"  {median}, {sum(lo <= o <= hi for o in onsets)}/{len(eps)} within the demos' range, "
              f"success {sum(e['success'] for e in eps)}/{len(eps)}")
        if experts:
            _print_lag(eps, experts, dims, args.threshold)


def _print_lag(eps: list[dict], experts: dict, dims, threshold: float) -> None:
    """Policy onset minus the expert's on the same scene, split by the policy's success."""
    for ok in (True, False):
        pairs = [(onset_step(np.array(e["actions"]), dims, threshold), experts[e["env_seed"]]["onset"])
                 for e in eps if e["success"] == ok]
        lags = [p - x for p, x in pairs if p is not None and x is not None]
        if lags:
            print(f"  {'successes' if ok else 'failures'}: onset minus the expert's, median "
                  f"{np.median(lags):+.0f} steps (min {min(lags):+d}, max {max(lags):+d}, "
                  f"{len(lags)} episodes)")


def release_point(env, actions) -> dict:
    """Replay ``actions`` on a reset state-only place env: where the object left the gripper (the first
    step it is not grasped), in the base frame of that step, and the object-goal distance at the end."""
    if len(actions) == 0:
        raise ValueError("release_point needs the episode's actions; this episode recorded none")
    u, at = env.unwrapped, None
    for t, a in enumerate(actions):
        info = env.step(np.asarray(a, dtype=np.float32))[-1]
        if at is None and not bool(info["is_grasped"]):
            at = {"step": t + 1, **_release_geometry(u)}
    return {"release": at, "end_goal_dist": float(info["obj_goal_dist"])}


def _release_geometry(u) -> dict:
    """Object minus goal in the base frame (x ahead, y left), base-goal distance and the object's height above
    its resting height on the table, metres."""
    import sapien
    base_inv = u.base_pose().inv()
    obj = u.obj.pose.p[0].cpu().numpy()
    rel = (base_inv * sapien.Pose(obj)).p - (base_inv * sapien.Pose(u.goal_xyz)).p
    return {"ahead": float(rel[0]), "left": float(rel[1]),
            "base_goal": float(np.linalg.norm((base_inv * sapien.Pose(u.goal_xyz)).p[:2])),
            "height": float(obj[2] - u.goal_xyz[2] - u.obj_half[2]),
            "obj_world": [float(v) for v in obj[:2]]}


def _expert_release(env, seed: int, max_steps: int = 200) -> dict:
    """The scripted expert's release on ``seed``: its actions until success (or ``max_steps``), replayed."""
    from incom.envs.experts import Expert
    actions, _ = _expert_run(env, Expert, seed, max_steps)
    env.reset(seed=seed)
    return release_point(env, actions)


def _release_text(r: dict) -> str:
    at = r["release"]
    if at is None:
        return "never released"
    return (f"release step {at['step']:3d}, object-goal ahead {100 * at['ahead']:+5.1f} cm left "
            f"{100 * at['left']:+5.1f} cm, base-goal {100 * at['base_goal']:4.0f} cm, height "
            f"{100 * at['height']:4.1f} cm")


def release_eval(args) -> None:
    from pathlib import Path

    from tqdm import tqdm

    from incom.envs import SUBTASKS, make_raw
    envs, pooled, groups = {}, [], {}  # one simulator per place task among the evaluations
    try:
        for path in args.evals:
            result = json.loads(Path(path).read_text())
            if SUBTASKS.get(result["task"]) != "place":
                raise ValueError(f"{path}: release-eval reads place evaluations, not {result['task']!r}")
            if result["task"] not in envs:
                envs[result["task"]] = make_raw(result["task"], render=False)
            print(f"{path}:")
            rows = [_release_row(envs[result["task"]], e, args.expert)
                    for e in tqdm(result["episodes"], desc="replay")]
            _print_release_summary(rows)
            pooled += rows
            groups.setdefault(run_label(path), []).extend(rows)
        if args.plot:
            plot_releases(groups, args.plot)
        if args.pool and len(args.evals) > 1:
            print(f"all {len(args.evals)} files pooled ({len(pooled)} episodes):")
            _print_release_summary(pooled)
    finally:
        for env in envs.values():
            env.close()


def run_label(path: str) -> str:
    """An evaluation file's run: its folder, ``RUN/eval`` counting as ``RUN``."""
    from pathlib import Path
    folder = Path(path).parent
    return str(folder.parent if folder.name == "eval" else folder)


def plot_releases(groups: dict[str, list[dict]], out: str) -> None:
    """One panel per run: the release's y on the table against the disc's (world, from the runs' mean
    goal), successes filled; the diagonal is where the disc is, a flat line a blind release."""
    from incom.viz import _pyplot, _save
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.4), squeeze=False, sharey=True)
    centre = np.mean([r["goal_world"] for rows in groups.values() for r in rows], axis=0)
    for ax, (label, rows) in zip(axes[0], groups.items()):
        rel = [r for r in rows if r["policy"]["release"]]
        for ok, style in ((True, {"color": "C2"}), (False, {"facecolors": "none", "edgecolors": "C3"})):
            pts = [(r["goal_world"][1], r["policy"]["release"]["obj_world"][1])
                   for r in rel if r["success"] == ok]
            if pts:
                g, o = (np.array(pts) - centre[1]).T * 100
                ax.scatter(g, o, s=18, label="placed" if ok else "missed", **style)
        lim = [-45, 45]
        ax.plot(lim, lim, "k--", lw=0.8)
        follows = goal_following(rows)
        slope = "" if follows is None else f"; slope {follows[1]:.2f}"
        ax.set_title(f"{label}\n{sum(r['success'] for r in rows)}/{len(rows)} placed{slope}", fontsize=8)
        ax.set_xlabel("disc y (cm)")
        ax.set_xlim(lim)
    axes[0][0].set_ylabel("release y (cm)")
    axes[0][0].legend(fontsize=7, loc="upper left")
    _save(fig, out)


def _release_row(env, e: dict, expert: bool) -> dict:
    env.reset(seed=e["env_seed"])
    goal = [float(v) for v in np.asarray(env.unwrapped.goal_xyz, dtype=float)[:2]]
    row = {"policy": release_point(env, e["actions"]), "success": e["success"], "goal_world": goal,
           "recorded": (e.get("outcome") or {}).get("obj_goal_dist_at_end")}
    row["expert"] = _expert_release(env, e["env_seed"]) if expert else None
    rec = "?" if row["recorded"] is None else f"{100 * row['recorded']:.1f}"
    print(f"  env seed {e['env_seed']}: success {e['success']}; {_release_text(row['policy'])}; end "
          f"{100 * row['policy']['end_goal_dist']:.1f} cm (eval recorded {rec})")
    if row["expert"] is not None:
        print(f"    expert: {_release_text(row['expert'])}")
    return row


def _released(rows: list[dict], who: str, ok: bool | None) -> list[dict]:
    """The release points of ``who`` (policy or expert) in the rows of policy success ``ok`` (None: all)."""
    return [r[who]["release"] for r in rows if r[who] and r[who]["release"] and ok in (None, r["success"])]


GOAL_RADIUS = 0.15  # m: incom.envs.scene.GOAL_THRESH (a test keeps them equal; that module loads sapien)


def off_centre(rows: list[dict]) -> list[dict]:
    """The rows whose goal lies beyond ``GOAL_RADIUS`` of the rows' mean goal on the table: the scenes that
    only a policy which finds the disc can place (rows without ``goal_world`` are skipped)."""
    rows = [r for r in rows if r.get("goal_world") is not None]
    if not rows:
        return []
    goals = np.array([r["goal_world"] for r in rows])
    far = np.linalg.norm(goals - goals.mean(0), axis=1) > GOAL_RADIUS
    return [r for r, f in zip(rows, far) if f]


def goal_following(rows: list[dict]) -> tuple[float, float] | None:
    """Least-squares slope, per world axis, of the policy's release point on the row's goal across episodes:
    a blind policy lets go at one place on the table whatever the disc's (~0), one that sees follows the
    disc (~1). None with fewer than 3 releases."""
    rows = [r for r in rows if r["policy"]["release"] and r.get("goal_world") is not None]
    if len(rows) < 3:
        return None
    obj = np.array([r["policy"]["release"]["obj_world"] for r in rows])
    goal = np.array([r["goal_world"] for r in rows])
    g = goal - goal.mean(0)
    return tuple(float((g[:, i] @ (obj[:, i] - obj[:, i].mean())) / (g[:, i] @ g[:, i])) for i in range(2))


def release_spread(rows: list[dict]) -> dict | None:
    """Where the policy lets go on the table across episodes: the spread (std, m) of its release points,
    their median distance from the rows' mean goal and their mean offset from it. None with < 3 releases."""
    rows = [r for r in rows if r["policy"]["release"] and r.get("goal_world") is not None]
    if len(rows) < 3:
        return None
    obj = np.array([r["policy"]["release"]["obj_world"] for r in rows])
    centre = np.array([r["goal_world"] for r in rows]).mean(0)
    return {"std": obj.std(0), "from_mean_goal": float(np.median(np.linalg.norm(obj - centre, axis=1))),
            "offset": obj.mean(0) - centre}


def _print_release_summary(rows: list[dict]) -> None:
    """Medians over the episodes that released, split by the policy's success, beside the expert's."""
    for who, ok, label in (("policy", True, "policy successes"), ("policy", False, "policy failures"),
                           ("expert", None, "expert")):
        at = _released(rows, who, ok)
        if not at:
            print(f"  {label}: none released")
            continue
        med = {k: np.median([a[k] for a in at]) * (1 if k == "step" else 100)
               for k in ("step", "ahead", "left", "base_goal", "height")}
        side = sum(abs(a["left"]) > abs(a["ahead"]) for a in at)  # missed across the heading, not along
        print(f"  {label}: {len(at)} released; median step {med['step']:.0f}, object-goal ahead "
              f"{med['ahead']:+.1f} cm left {med['left']:+.1f} cm, base-goal {med['base_goal']:.0f} cm, "
              f"height {med['height']:.1f} cm; |ahead| {100 * np.median([abs(a['ahead']) for a in at]):.1f} "
              f"cm, |left| {100 * np.median([abs(a['left']) for a in at]):.1f} cm; sideways (|left| > "
              f"|ahead|) {side}")
    follows = goal_following(rows)
    if follows is not None:
        print(f"  release follows the goal across episodes (slope of the release's place on the table on the "
              f"goal's; 1 = where the disc is, 0 = one place whatever the disc): x {follows[0]:.2f}, "
              f"y {follows[1]:.2f}")
    spread = release_spread(rows)
    if spread is not None:
        sx, sy = 100 * spread["std"]
        print(f"  releases on the table: std x {sx:.1f} / y {sy:.1f} cm, "
              f"median {100 * spread['from_mean_goal']:.1f} cm from these scenes' mean goal (mean offset x "
              f"{100 * spread['offset'][0]:+.1f}, y {100 * spread['offset'][1]:+.1f} cm)")
    far = off_centre(rows)
    if far:
        print(f"  scenes whose goal lies over {100 * GOAL_RADIUS:.0f} cm from these scenes' mean goal (a "
              f"blind release at one place misses them): {sum(r['success'] for r in far)} of {len(far)} "
              "succeeded")
    gap = [abs(r["policy"]["end_goal_dist"] - r["recorded"]) for r in rows if r["recorded"] is not None]
    if gap:
        print(f"  replay vs eval end distance: max |difference| {100 * max(gap):.2f} cm")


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
    o = sub.add_parser("onset-eval")
    o.add_argument("--evals", nargs="+", required=True)
    o.add_argument("--demos", required=True)
    o.add_argument("--threshold", type=float, default=ARM_THRESHOLD)
    o.add_argument("--expert", action="store_true",
                   help="also run the scripted expert on each episode's env seed (its onset beside "
                        "the policy's)")
    rel = sub.add_parser("release-eval")
    rel.add_argument("--evals", nargs="+", required=True)
    rel.add_argument("--expert", action="store_true", help="also the scripted expert's release on each seed")
    rel.add_argument("--pool", action="store_true",
                     help="also summarise the files' episodes together (one run's evaluation seeds: a slope "
                          "over 20 episodes is noisy)")
    rel.add_argument("--plot", metavar="PNG",
                     help="draw each run's release against the disc across the table, a panel per run")
    for name in ("teacher", "heldout", "rollouts", "ood", "onset"):
        q = sub.add_parser(name)
        q.add_argument("--policy", required=True)
        q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
        if name == "teacher":
            q.add_argument("--demo", required=True)
        if name in ("heldout", "onset"):
            q.add_argument("--data", required=True)
        if name == "onset":
            q.add_argument("--threshold", type=float, default=ARM_THRESHOLD)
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
     "drift": drift, "onset": onset, "onset-eval": onset_eval, "release-eval": release_eval}[args.cmd](args)


if __name__ == "__main__":
    main()
