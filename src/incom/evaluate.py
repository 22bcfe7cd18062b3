"""``incom eval``: the paper's protocol (App. "Evaluation Protocol") — 3 seeds x 189 episodes per task,
success rate per seed, mean ± std over seeds (population std, ddof=0) — with receding-horizon execution of
the Tp-step chunk (``--execute`` actions run before re-planning; default: the whole chunk).

Both of MS-HAB's subtask metrics: "success once" (``info["success"]`` true at any step; ``success``, ``mean``
and ``seeds`` hold it) and "success at end" (true at the last step; ``*_at_end``). Episodes run to the env's
length, as MS-HAB's evaluation ignores terminations; ``stop_at_success`` ends them at the first success
(faster, success at end then not measured: None). ``stationary_head`` zeroes the head's actions (MS-HAB's
``FetchActionWrapper(stationary_head=True)``, which its evaluation configs use): the head stays at its rest
pose. Episode ``i`` of seed ``s`` resets the env with seed ``s * 100000 + i`` (``first_env_seed`` N: with
N + i, e.g. the demos' own scenes, to tell a policy that memorised its training scenes from one that cannot
replay them either); the policy's sampling generator uses the same seed. Control ticks between re-plans
step the physics without rendering the cameras (nothing reads those observations).

Each episode also records what went wrong (``outcome``, ``failure``: :func:`episode_outcome`, from the success
terms the env reports in every step's ``info``, blind steps included) and the result counts the failure labels
(``failures``, ``failures_seeds``).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

from incom.envs import GYM_IDS, SUBTASKS
from incom.history import ActionHistory
from incom.observation import observation_to_batch
from incom.threads import add_threads_argument, set_threads

SEED_STRIDE = 100_000
NEAR_M = 0.05  # tcp this close to the object (handle) centre could grasp it; the close expert gets to 0.039
DRAWER_SUBTASKS = ("open", "close")
# Each success term's info names: HabLite's first, then MS-HAB's where it differs (it reports no distances).
TERMS = {"tcp_obj_dist": ("tcp_obj_dist",), "obj_goal_dist": ("obj_goal_dist",), "grasped": ("is_grasped",),
         "lifted": ("lifted",), "at_goal": ("at_goal", "obj_at_goal"), "ee_rest": ("ee_rest",),
         "static": ("is_robot_static", "is_static"), "drawer_fraction": ("drawer_fraction",),
         "travel": ("articulation_open", "articulation_closed")}
INFO_KEYS = ("success", *(name for names in TERMS.values() for name in names))
# Per subtask, the stages its success needs in order: (failure label, outcome field, the value that fails).
STAGES = {
    "pick": (("never_near", "near_ever", False), ("no_grasp", "grasped_ever", False),
             ("no_lift", "lifted_ever", False), ("dropped", "grasped_at_end", False),
             ("not_at_rest", "ee_rest_at_end", False), ("not_static", "static_at_end", False)),
    "place": (("not_at_goal", "at_goal_at_end", False), ("still_grasped", "grasped_at_end", True),
              ("not_at_rest", "ee_rest_at_end", False), ("not_static", "static_at_end", False)),
    "drawer": (("never_near", "near_ever", False), ("not_enough_travel", "enough_travel_at_end", False),
               ("not_at_rest", "ee_rest_at_end", False), ("not_static", "static_at_end", False)),
}
_W: dict = {}  # per-worker-process policy + env, set by _init_worker


def env_seed(seed: int, episode: int, first: int | None = None) -> int:
    return seed * SEED_STRIDE + episode if first is None else first + episode


def _round(x, nd: int = 4) -> list:
    return np.round(np.asarray(x, dtype=np.float64), nd).tolist()


def subtask_of(task: str) -> str:
    """"pick", "HabLitePick-v0", "mshab:set_table/pick@val" -> "pick", "place_wide" -> "place"; any other name
    is returned as it is."""
    by_id = {v: k for k, v in GYM_IDS.items()}
    lite = task if task in GYM_IDS else by_id.get(task)
    return SUBTASKS[lite] if lite else task.removeprefix("mshab:").partition("@")[0].rpartition("/")[2]


def info_terms(info: dict) -> dict:
    """The success terms of one step's ``info`` as plain scalars (what an episode keeps of it)."""
    return {k: _scalar(info[k]) for k in INFO_KEYS if k in info}


def _scalar(v):
    if isinstance(v, torch.Tensor):  # a (CUDA) tensor from an env not wrapped by IncomEnv
        return v.reshape(-1)[0].item()
    return np.asarray(v).reshape(-1)[0].item()


def _term(info: dict, term: str):
    """The term under its first name present in ``info``; None where the env does not report it."""
    return next((info[name] for name in TERMS[term] if name in info), None)


def _at_end(infos: list[dict], term: str) -> bool | None:
    value = _term(infos[-1], term)
    return None if value is None else bool(value)


def _ever(infos: list[dict], term: str) -> bool | None:
    values = [v for v in (_term(i, term) for i in infos) if v is not None]
    return any(bool(v) for v in values) if values else None


def dropped(infos: list[dict]) -> bool | None:
    """Whether the object left the gripper (grasped at the step before, not now) at a step that was neither a
    success nor, where reported, at the goal; None where grasping is not reported."""
    grasped = [_term(i, "grasped") for i in infos]
    if any(g is None for g in grasped):
        return None
    return any(before and not now and not i.get("success") and not _term(i, "at_goal")
               for before, now, i in zip(grasped, grasped[1:], infos[1:]))


def episode_outcome(infos: list[dict], subtask: str, *, ran_to_length: bool) -> dict:
    """What an episode reached, from its infos (the reset's, then every step's; a term the env does not report
    gives None): ``closest_tcp_obj_dist`` (m, to the object or handle), ``timed_out`` (ran to the episode
    length, no success at the end), ``ee_rest_at_end``, ``static_at_end``; for pick/place ``grasped_ever``,
    ``grasped_at_end``, ``dropped`` (:func:`dropped`), ``lifted_ever``, ``at_goal_at_end``,
    ``obj_goal_dist_at_end`` (m, the object from its goal where the env reports it: place); for open/close the
    final ``drawer_fraction`` and ``enough_travel_at_end``. ``failure``: :func:`failure_label`."""
    if not infos:
        raise ValueError("episode_outcome needs at least the reset's info")
    success = [bool(i.get("success", False)) for i in infos]
    dists = [float(d) for d in (_term(i, "tcp_obj_dist") for i in infos) if d is not None]
    out = {"closest_tcp_obj_dist": round(min(dists), 4) if dists else None,
           "timed_out": ran_to_length and not success[-1],
           "ee_rest_at_end": _at_end(infos, "ee_rest"), "static_at_end": _at_end(infos, "static")}
    if subtask in DRAWER_SUBTASKS:  # HabLite's is_grasped there is the table object's: not read
        fraction = _term(infos[-1], "drawer_fraction")
        out |= {"drawer_fraction": None if fraction is None else round(float(fraction), 4),
                "enough_travel_at_end": _at_end(infos, "travel")}
    else:
        out |= {"grasped_ever": _ever(infos, "grasped"), "grasped_at_end": _at_end(infos, "grasped"),
                "dropped": dropped(infos), "lifted_ever": _ever(infos, "lifted"),
                "at_goal_at_end": _at_end(infos, "at_goal"), "obj_goal_dist_at_end": _goal_dist(infos[-1])}
    out["failure"] = failure_label(out, subtask, success_once=any(success), success_at_end=success[-1])
    return out


def _goal_dist(info: dict) -> float | None:
    d = _term(info, "obj_goal_dist")
    return None if d is None else round(float(d), 4)


def failure_label(outcome: dict, subtask: str, *, success_once: bool, success_at_end: bool) -> str | None:
    """Why the last step is not a success (None: it is; the label explains success at the end, MS-HAB's second
    metric): the subtask's first stage (``STAGES``) that failed, skipping terms the env does not report, or
    ``unexplained`` when every reported one holds (an unreported term failed: MS-HAB's robot_rest, force
    limit). An episode that succeeded once (MS-HAB's main metric) but not at the end gets ``lost:<label>``."""
    if success_at_end:
        return None
    d = outcome.get("closest_tcp_obj_dist")
    fields = {**outcome, "near_ever": None if d is None else d <= NEAR_M}
    stages = STAGES.get("drawer" if subtask in DRAWER_SUBTASKS else subtask, ())
    failed = (name for name, field, bad in stages if fields.get(field) is not None and fields[field] == bad)
    label = next(failed, "unexplained")
    return f"lost:{label}" if success_once else label


def run_episode(policy, env, seed: int, episode: int, *, execute: int, max_steps: int | None = None,
                temporal_ensemble: bool = False, video_dir: Path | None = None, task: str = "task",
                stop_at_success: bool = False, stationary_head: bool = False,
                first_env_seed: int | None = None) -> dict:
    """Roll one episode (``max_steps`` None: the env's length); returns its record (success once / at end, the
    first success step, executed actions, per-step scale weights of the chunk each action came from, a
    keypoint policy's keypoint at each re-plan, and its ``outcome`` and ``failure`` label from every step's
    info: :func:`episode_outcome`)."""
    cfg, spec = policy.config, policy.config.batch_spec()
    max_steps = max_steps or env.max_episode_steps
    s = env_seed(seed, episode, first_env_seed)
    obs, info = env.reset(seed=s)
    policy.reset()
    history = ActionHistory(cfg.history, cfg.action_dim)
    gen = torch.Generator(policy.device).manual_seed(s)
    queue: list[np.ndarray] = []
    actions, weights, replans, frames, keypoints = [], [], [], [], []
    head = list(env.cameras).index("fetch_head") if "fetch_head" in env.cameras else 0
    success = bool(info.get("success", False))
    first = 0 if success else None
    step, w_chunk, truncated, terms = 0, None, False, [info_terms(info)]
    while step < max_steps and not (stop_at_success and first is not None):
        if video_dir is not None:
            frames.append(np.asarray(obs["images"])[head].transpose(1, 2, 0))
        if temporal_ensemble:
            batch = observation_to_batch(obs, history, spec, device=policy.device)
            action = policy.select_action(batch)[0].cpu().numpy()
            w_chunk = getattr(policy, "last_scale_weights", None)
        else:
            if not queue:
                batch = observation_to_batch(obs, history, spec, device=policy.device)
                chunk = policy.predict_action_chunk(batch, generator=gen)[0].cpu().numpy()
                queue, w_chunk = list(chunk[:execute]), getattr(policy, "last_scale_weights", None)
                replans.append(step)
                if getattr(policy, "last_keypoint", None) is not None:
                    keypoints.append(_round(policy.last_keypoint[0].float().cpu()))
            action = queue.pop(0)
        if stationary_head:
            action = hold_head(action, policy.layout)
        # Between re-plans no one reads the observation: the cameras are not rendered (physics still steps).
        observe = temporal_ensemble or video_dir is not None or not queue
        obs, _, terminated, truncated, info = step_env(env, action, observe)
        history.extend(action)
        actions.append(action)
        terms.append(info_terms(info))  # blind steps have info too: physics and task state are stepped
        if w_chunk is not None:
            weights.append(_round(w_chunk[0].float().cpu()))
        success, step = bool(info.get("success", False)), step + 1
        first = step if first is None and success else first
        if truncated or (terminated and not success):  # a failure ends it; success terminations are ignored
            break
    record = {"seed": seed, "episode": episode, "env_seed": s, "success": first is not None,
              "success_once": first is not None, "success_at_end": None if stop_at_success else success,
              "success_step": first, "steps": step, "replan_steps": replans, "actions": _round(actions)}
    outcome = episode_outcome(terms, subtask_of(task), ran_to_length=step >= max_steps or truncated)
    record["failure"], record["outcome"] = outcome.pop("failure"), outcome
    if weights:
        record["scale_weights"] = weights
    if keypoints:
        record["keypoints"] = keypoints  # base-frame metres, one per entry of replan_steps
    if video_dir is not None and frames:
        record["video"] = str(write_video(frames, Path(video_dir) / f"{task}_s{seed}_e{episode:04d}.mp4"))
    return record


def hold_head(action: np.ndarray, layout) -> np.ndarray:
    """The action, head dims zeroed (delta control: the head holds its pose); headless layouts pass."""
    dims = [i for i, n in enumerate(layout.names) if n.startswith("head_")]
    if not dims:
        return action
    out = np.array(action, copy=True)
    out[dims] = 0.0
    return out


def step_env(env, action, observe: bool):
    """``env.step``; blind (no observation) only where the env offers it (``IncomEnv``; others observe)."""
    if observe or not getattr(env, "blind_steps", False):
        return env.step(action)
    return env.step(action, observe=False)


def write_video(frames: list[np.ndarray], path: Path, fps: int = 20) -> Path:
    """(H, W, 3) uint8 frames -> an H.264 mp4 (even sizes are padded in)."""
    import av
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    H, W = h + h % 2, w + w % 2
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for f in frames:
            padded = np.zeros((H, W, 3), np.uint8)
            padded[:h, :w] = f
            container.mux(stream.encode(av.VideoFrame.from_ndarray(padded, format="rgb24")))
        container.mux(stream.encode())
    return path


def _default_make_env():
    from incom import envs
    if not hasattr(envs, "make"):
        raise ValueError("incom.envs.make is not available in this install")
    return envs.make


def _init_worker(policy_dir: str, task: str, env_kw: dict, make_env, device: str, threads: int,
                 overrides: dict | None) -> None:
    from incom.policies.base import Policy
    torch.set_num_threads(threads)
    _W["env"] = make_env(task, **env_kw)  # first: a plugin env factory may register policies
    _W["policy"] = Policy.load(policy_dir, map_location=device, overrides=overrides)


def _worker_episode(seed: int, episode: int, opts: dict) -> dict:
    return run_episode(_W["policy"], _W["env"], seed, episode, **opts)


def _episodes(jobs, policy, policy_dir, task, env_kw, make_env, opts, workers: int, overrides: dict | None,
              threads: int):
    """Yield episode records, in one process (reusing one env) or ``workers`` spawned processes."""
    if workers <= 1:
        env = make_env(task, **env_kw)  # one env for all episodes: creating one costs seconds
        try:
            for seed, i in jobs:
                yield run_episode(policy, env, seed, i, **opts)
        finally:
            getattr(env, "close", lambda: None)()
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    threads = max(1, threads // workers)  # the workers share the cores this process was given
    # spawn: a forked SAPIEN/Vulkan context is not safe to reuse in the child.
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                             initargs=(str(policy_dir), task, env_kw, make_env, str(policy.device), threads,
                                       overrides)) as ex:
        futures = [ex.submit(_worker_episode, s, i, opts) for s, i in jobs]
        for f in as_completed(futures):
            yield f.result()


def evaluate(policy, task: str, *, seeds=(0, 1, 2), episodes: int = 189, execute: int | None = None,
             max_steps: int | None = None, temporal_ensemble: bool = False, video_dir: Path | None = None,
             n_points: int | None = None, workers: int = 1, make_env=None, policy_dir: Path | None = None,
             overrides: dict | None = None, stop_at_success: bool = False, stationary_head: bool = False,
             threads: int | None = None, first_env_seed: int | None = None) -> dict:
    """Run the protocol; returns the result dict (without ``command``/``run``). ``workers > 1`` needs
    ``policy_dir`` (each process loads its own copy, with ``overrides`` — the ones ``policy`` was loaded with)
    and a picklable ``make_env``."""
    from tqdm import tqdm
    make_env = make_env or _default_make_env()
    execute = execute or policy.config.horizon
    if not 1 <= execute <= policy.config.horizon:
        raise ValueError(f"--execute {execute} must be in [1, Tp={policy.config.horizon}]")
    if temporal_ensemble and not hasattr(policy, "select_action"):
        raise ValueError(f"--temporal-ensemble: policy {policy.name!r} has no select_action")
    if workers > 1 and policy_dir is None:
        raise ValueError("workers > 1 needs policy_dir")
    if first_env_seed is not None and (first_env_seed < 0 or len(seeds) != 1):
        raise ValueError(f"--first-env-seed {first_env_seed}: needs one --seeds (got {list(seeds)}) and a "
                         "value >= 0 (every seed would replay the same scenes)")
    spec = policy.config.batch_spec()
    # The env fuses its points as the policy's datasets did (make_env gets n_points=, sampling= and render=);
    # a policy that reads no camera field gets a state-only env unless a video is asked for.
    env_kw = {"n_points": spec.cloud_points if n_points is None else n_points, "sampling": spec.sampling,
              "render": spec.needs_cameras or video_dir is not None}
    t0 = time.perf_counter()
    opts = {"execute": execute, "max_steps": max_steps, "temporal_ensemble": temporal_ensemble,
            "video_dir": video_dir, "task": task, "stop_at_success": stop_at_success,
            "stationary_head": stationary_head, "first_env_seed": first_env_seed}
    jobs = [(s, i) for s in seeds for i in range(episodes)]
    records = []
    bar = tqdm(total=len(jobs), desc=f"eval {task}", dynamic_ncols=True)
    threads = threads or torch.get_num_threads()
    for rec in _episodes(jobs, policy.eval(), policy_dir, task, env_kw, make_env, opts, workers, overrides,
                         threads):
        records.append(rec)
        bar.update(1)
        bar.set_postfix(success=f"{np.mean([r['success'] for r in records]):.3f}")
    bar.close()
    records.sort(key=lambda r: (r["seed"], r["episode"]))
    once, at_end = _rates(records, seeds, "success_once"), _rates(records, seeds, "success_at_end")
    return {"task": task, "policy": policy.name, "episodes_per_seed": episodes, **once,
            **{f"{k}_at_end": v for k, v in at_end.items()}, "execute": execute,
            "max_steps": opts["max_steps"], "temporal_ensemble": temporal_ensemble, "workers": workers,
            "stop_at_success": stop_at_success, "stationary_head": stationary_head,
            "first_env_seed": first_env_seed, "overrides": overrides or {}, **failure_counts(records, seeds),
            "episodes": records,
            "wall_s": time.perf_counter() - t0}


def failure_counts(records: list[dict], seeds) -> dict:
    """``failures``: how many episodes got each failure label (most frequent first; successes at the end are
    not counted), and ``failures_seeds``: the same per seed."""
    def count(rs):
        labels = [r["failure"] for r in rs if r.get("failure") is not None]
        return {k: labels.count(k) for k in sorted(set(labels), key=lambda k: (-labels.count(k), k))}
    return {"failures": count(records),
            "failures_seeds": {str(s): count([r for r in records if r["seed"] == s]) for s in seeds}}


def closest_text(records: list[dict]) -> str | None:
    """The episodes' closest gripper-target distances, "median M cm (min m)"; None where none is recorded.
    Where an episode reports the object's distance from its goal at the end (place, whose gripper holds the
    object all along), that distance instead: how far from the goal the object was left."""
    d = [x for x in (target_distance(r.get("outcome") or {}) for r in records) if x is not None]
    return f"median {100 * float(np.median(d)):.1f} cm (min {100 * min(d):.1f})" if d else None


def reach_text(records: list[dict]) -> str | None:
    """:func:`closest_text` with what it measures in front (None where nothing is recorded)."""
    text = closest_text(records)
    goal = any((r.get("outcome") or {}).get("obj_goal_dist_at_end") is not None for r in records)
    name = "object-goal distance at the end" if goal else "closest gripper-target distance"
    return None if text is None else f"{name} {text}"


def target_distance(outcome: dict) -> float | None:
    goal = outcome.get("obj_goal_dist_at_end")
    return goal if goal is not None else outcome.get("closest_tcp_obj_dist")


def _rates(records: list[dict], seeds, key: str) -> dict:
    """{"seeds": {seed: rate}, "mean", "std"} of ``key`` (all None where it was not measured)."""
    if any(r[key] is None for r in records):
        return {"seeds": None, "mean": None, "std": None}
    rates = {str(s): float(np.mean([r[key] for r in records if r["seed"] == s])) for s in seeds}
    values = np.array(list(rates.values()))
    return {"seeds": rates, "mean": float(values.mean()), "std": float(values.std())}


def markdown_table(result: dict) -> str:
    seeds = list(result["seeds"])
    head = ("| task | policy | metric | " + " | ".join(f"seed {s}" for s in seeds)
            + " | mean ± std | episodes/seed |")
    sep = "|" + "---|" * (len(seeds) + 5)
    rows = [head, sep]
    for metric, suffix in (("success once", ""), ("success at end", "_at_end")):
        if result.get(f"seeds{suffix}") is None:
            continue
        cells = " | ".join(f"{100 * result[f'seeds{suffix}'][s]:.1f}" for s in seeds)
        rows.append(f"| {result['task']} | {result['policy']} | {metric} | {cells} | "
                    f"{100 * result[f'mean{suffix}']:.1f} ± {100 * result[f'std{suffix}']:.1f} | "
                    f"{result['episodes_per_seed']} |")
    table = f"Success rate (%), `{result.get('command', '')}`\n\n" + "\n".join(rows) + "\n"
    return table + failures_line(result)


def failures_line(result: dict) -> str:
    """A line under the table: the failure labels' counts over all episodes ("" for results without them)."""
    failures = result.get("failures")
    if failures is None:
        return ""
    n = len(result["episodes"])
    counts = ", ".join(f"`{k}` {v}" for k, v in failures.items()) or "none"
    reach = reach_text(result["episodes"])
    reach = "" if reach is None else f"; {reach}"
    why = f"Why episodes were not a success at the end ({sum(failures.values())} of {n})"
    return f"\n{why}: {counts}{reach}\n"


def _heldout_dataset(folders: list[str], config):
    """The --heldout demos as a dataset, read before any rollout so a bad folder fails in seconds."""
    from incom.data import make_dataset
    data = make_dataset([Path(d) for d in folders], config)
    if len(data) == 0:
        raise ValueError(f"--heldout {' '.join(folders)}: these demos hold no samples")
    return data


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run dir (newest checkpoint), checkpoint dir or policy dir")
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=189, help="episodes per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--first-env-seed", type=int, default=None, metavar="N",
                   help="episode i resets with env seed N + i instead of SEED * 100000 + i (one --seeds): "
                        "e.g. the demos' first seed, to roll the scenes the policy trained on")
    p.add_argument("--out", help="result JSON (default RUN/eval/TASK.json, for a checkpoint of a run "
                   "RUN/eval/TASK_step_NNNNNNN.json); the .md table goes next to it")
    p.add_argument("--video", help="write head-camera mp4s here")
    p.add_argument("--execute", type=int, default=None,
                   help="actions run per chunk before re-planning (default Tp)")
    p.add_argument("--max-steps", type=int, default=None, help="override the env's episode length")
    p.add_argument("--temporal-ensemble", action="store_true", help="use the policy's select_action (ACT)")
    p.add_argument("--stop-at-success", action="store_true",
                   help="end an episode at its first success (faster; success at end is then not measured)")
    p.add_argument("--stationary-head", action="store_true",
                   help="ignore the policy's head actions, holding the head at its rest pose "
                        "(MS-HAB's protocol)")
    p.add_argument("--n-points", type=int, default=None, help="default: the policy config's")
    # 1 by default: one process is the simplest to debug; with blind steps 2 pay off on 2 cores (fast_loop.md)
    p.add_argument("--workers", type=int, default=1,
                   help="parallel env processes, each its own policy copy (2 on 2 cores: 1.36x faster)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    add_threads_argument(p)
    p.add_argument("--heldout", nargs="+", help="demo folders the policy never trained on: also report the "
                   "held-out action MSE (incom.heldout)")
    p.add_argument("--heldout-samples", type=int, default=128)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="inference config override, e.g. flow_temperature=0 (repeatable)")


def default_out(run: str, policy_dir: Path, task: str) -> Path:
    """The result's path without ``--out``: ``RUN/eval/TASK.json`` for a run dir (its newest checkpoint),
    ``RUN/eval/TASK_step_NNNNNNN.json`` for one of its checkpoints named (or that checkpoint's ``policy/``),
    ``POLICY/eval/TASK.json`` for a policy outside a run.
    Inside ``RUN/eval/`` the learning curve finds them (``incom.curve.EVALS``) and checkpoint pruning does not
    delete them; the step in the name keeps one checkpoint's result from overwriting another's."""
    from incom.checkpoint import CKPT_DIR, POLICY_DIR
    ckpt = Path(policy_dir).parent
    step = ckpt.name.removeprefix("step_")
    if Path(policy_dir).name != POLICY_DIR or not step.isdigit() or ckpt.parent.name != CKPT_DIR:
        return Path(run) / "eval" / f"{task}.json"
    run_dir = ckpt.parent.parent
    name = f"{task}.json" if Path(run).resolve() == run_dir.resolve() else f"{task}_{ckpt.name}.json"
    return run_dir / "eval" / name


def main(args: argparse.Namespace) -> int:
    from incom.checkpoint import latest_policy_dir
    from incom.config import parse_overrides
    from incom.policies.base import Policy
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.heldout_samples < 1:
        raise ValueError(f"--heldout-samples must be >= 1, got {args.heldout_samples}")
    threads = set_threads(args.threads)
    policy_dir = latest_policy_dir(args.run)
    overrides = parse_overrides(args.set)
    policy = Policy.load(policy_dir, map_location=args.device, overrides=overrides)
    heldout = _heldout_dataset(args.heldout, policy.config) if args.heldout else None  # before the rollouts
    result = evaluate(policy, args.task, seeds=args.seeds, episodes=args.episodes, execute=args.execute,
                      max_steps=args.max_steps, temporal_ensemble=args.temporal_ensemble,
                      video_dir=Path(args.video) if args.video else None, n_points=args.n_points,
                      workers=args.workers, policy_dir=policy_dir, overrides=overrides,
                      stop_at_success=args.stop_at_success, stationary_head=args.stationary_head,
                      threads=threads, first_env_seed=args.first_env_seed)
    result.update(run=str(args.run), policy_dir=str(policy_dir), command=shlex.join(sys.argv))
    if heldout is not None:
        from incom.heldout import heldout_error
        mse = heldout_error(policy, heldout, samples=args.heldout_samples)
        result["heldout"] = mse | {"data": args.heldout}
        print(f"held-out action MSE {result['heldout']['mse']:.4f} "
              f"(base {result['heldout']['mse_base']:.4f}, arm {result['heldout']['mse_arm']:.4f})")
    out = Path(args.out) if args.out else default_out(args.run, policy_dir, args.task)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    out.with_suffix(".md").write_text(markdown_table(result))
    at_end = "" if result["mean_at_end"] is None else f", at end {100 * result['mean_at_end']:.1f} %"
    reach = reach_text(result["episodes"])
    reach = "" if reach is None else f"; {reach}"
    print(f"{args.task}: success once {100 * result['mean']:.1f} ± {100 * result['std']:.1f} %{at_end} "
          f"over seeds {args.seeds} ({args.episodes} episodes each){reach} -> {out}")
    return 0
