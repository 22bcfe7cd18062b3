"""``incom collect``: scripted-expert demos on the HAB-lite suite, written by ManiSkill's ``RecordEpisode``.

Layout: one ``<GymId>_seed<S>.h5`` + ``.json`` per kept episode (trajectory ``traj_0``, MS-HAB/ManiSkill keys,
gzip images, int16 depth), so an interrupted run never leaves a half-written file: each episode is written
under a temporary name and renamed when complete. ``.collect_progress.json`` records every attempted seed
(kept or not); a rerun with the same arguments skips those seeds, so nothing is duplicated or lost.
Seeds are tried in order from ``--seed``; the kept demos are the first N successful seeds, whatever
``--workers``. ``--perturb S`` collects DART-style demos (``incom.envs.perturb``): executed actions carry
base-velocity bursts, the recorded ``actions`` are the expert's, ``executed_actions`` what ran; the
perturbation is stored in the h5 attrs and the progress file. ``--hold N`` records N more expert steps past
the first success (the expert holds still at rest), so the demos show what to do once the task is done:
MS-HAB's episodes run to their length and its success wants the robot static at the end. ``--stop-spread M``
has the expert stop its base up to M m sideways and M/2 along off its mark (``incom.envs.perturb.StopSpread``,
one offset per episode seed, kept in the h5 attrs) and reach from there.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from incom.envs import TASKS
from incom.envs.perturb import BaseBursts, StopSpread

PROGRESS = ".collect_progress.json"


def episode_name(gym_id: str, seed: int) -> str:
    return f"{gym_id}_seed{seed:06d}"


def run_episode(env, out: Path, gym_id: str, seed: int, keep_all: bool,
                perturb: BaseBursts | None = None, hold: int = 0, spread: StopSpread | None = None) -> bool:
    """Roll the expert out once on the raw ManiSkill env; write the episode if kept; return success.

    With ``hold`` > 0 the episode goes on for up to ``hold`` steps after the first success (fewer if the env
    ends first); it is kept when it succeeded once, as MS-HAB's success-once metric counts it."""
    import h5py
    import numpy as np
    from mani_skill.utils.wrappers.record import RecordEpisode

    from incom.envs import EXPERT_VERSION
    from incom.envs.experts import Expert

    tmp = f".tmp_{episode_name(gym_id, seed)}"
    rec = RecordEpisode(env, str(out), trajectory_name=tmp, save_video=False, save_on_reset=False,
                        record_reward=True, source_type="motionplanning",
                        source_desc=f"incom scripted expert v{EXPERT_VERSION} "
                                    "(privileged state + pinocchio IK)")
    try:
        rec.reset(seed=seed)
        offset = spread.offset(seed) if spread is not None else np.zeros(2)
        expert = Expert(rec.unwrapped, stop_offset=offset)
        if perturb is not None:
            perturb.reset(seed)
        success, clean, executed, after = False, [], [], 0
        while True:
            clean.append(expert.act())
            executed.append(perturb(clean[-1]) if perturb is not None and expert.recoverable() else clean[-1])
            _, _, term, trunc, info = rec.step(executed[-1])
            success = success or bool(info["success"])
            after += success
            # ManiSkill terminates on success: with ``hold`` only a failure or the time limit ends it early
            if (success and after > hold) or (bool(term) and not success) or bool(trunc):
                break
        keep = success or keep_all
        rec.flush_trajectory(save=keep)
    finally:
        rec._h5_file.close()  # not rec.close(): that would close the shared env too
    if keep and perturb is not None:  # the demo's label is the expert's action; what ran is kept beside it
        with h5py.File(out / f"{tmp}.h5", "r+") as f:
            f["traj_0/actions"][...] = np.asarray(clean, dtype=np.float32)
            f["traj_0/executed_actions"] = np.asarray(executed, dtype=np.float32)
            f["traj_0"].attrs["incom_perturbation"] = json.dumps(perturb.describe())
    if keep and spread is not None:
        with h5py.File(out / f"{tmp}.h5", "r+") as f:
            f["traj_0"].attrs["incom_stop_offset"] = json.dumps(
                {**spread.describe(), "offset_along_lateral": np.round(offset, 5).tolist()})
    for ext in (".h5", ".json"):
        src = out / f"{tmp}{ext}"
        if keep:
            os.replace(src, out / f"{episode_name(gym_id, seed)}{ext}")
        else:
            src.unlink(missing_ok=True)
    return success


# What a folder's demos were collected with (progress file keys), each one's value before it was written,
# and its name in the error that refuses a resume with another value.
RECIPE = {"perturbation": (None, "perturbation"), "hold": (0, "--hold"), "stop_spread": (None, "stop spread")}


def _load_progress(out: Path, gym_id: str, recipe: dict) -> dict[int, bool]:
    """The folder's attempted seeds; an error when it holds another task, expert version or ``recipe``."""
    from incom.envs import EXPERT_VERSION
    path = out / PROGRESS
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt progress file ({e}); "
                         "delete it to restart the collection") from None
    if data.get("env_id") not in (None, gym_id):
        raise ValueError(f"{path}: folder holds a {data['env_id']} collection, not {gym_id}; "
                         "use another --out")
    if data.get("expert", 1) != EXPERT_VERSION:  # progress files before the version was written: 1
        raise ValueError(f"{path}: folder holds demos of expert version {data.get('expert', 1)}, this "
                         f"incom's is {EXPERT_VERSION} (another behaviour); use another --out")
    for key, (default, name) in RECIPE.items():
        if data.get(key, default) != recipe[key]:
            raise ValueError(f"{path}: folder was collected with {name} {data.get(key, default)}, now "
                             f"{recipe[key]}; use another --out")
    return {int(k): bool(v) for k, v in data.get("attempted", {}).items()}


def _save_progress(out: Path, gym_id: str, attempted: dict[int, bool], recipe: dict) -> None:
    from incom.envs import EXPERT_VERSION
    tmp = out / f"{PROGRESS}.tmp"
    tmp.write_text(json.dumps({"env_id": gym_id, **recipe, "expert": EXPERT_VERSION,
                               "attempted": {str(k): v for k, v in sorted(attempted.items())}}))
    os.replace(tmp, out / PROGRESS)


_WORKER = {}


def _worker_init(task: str, out: str, keep_all: bool, perturb: BaseBursts | None, hold: int,
                 spread: StopSpread | None):
    from incom.envs import GYM_IDS, make_raw

    _WORKER.update(env=make_raw(task), out=Path(out), gym_id=GYM_IDS[task], keep_all=keep_all,
                   perturb=perturb, hold=hold, spread=spread)


def _worker_run(seed: int) -> tuple[int, bool]:
    w = _WORKER
    return seed, run_episode(w["env"], w["out"], w["gym_id"], seed, w["keep_all"], w["perturb"], w["hold"],
                             w["spread"])


def _needed(attempted: dict[int, bool], start: int, n: int, keep_all: bool) -> bool:
    """True while the first ``n`` kept seeds (in seed order from ``start``) are not yet all known."""
    kept = 0
    for s in range(start, start + len(attempted) + 1):
        if s not in attempted:
            return True
        kept += attempted[s] or keep_all
        if kept >= n:
            return False
    return True


def collect_demos(task: str, episodes: int, out: str | Path, *, seed: int = 0, workers: int = 1,
                  keep_all: bool = False, env=None, max_attempts: int | None = None,
                  perturb: float = 0.0, hold: int = 0, stop_spread: float = 0.0) -> dict:
    """Collect ``episodes`` kept demos into ``out``; returns counts. ``env`` reuses an open raw env
    (1 worker). ``perturb`` > 0: DART-style base bursts of that std (``incom.envs.perturb.BaseBursts``);
    ``hold``: steps recorded past the first success (``run_episode``); ``stop_spread`` > 0: the expert's base
    goal moves up to that many metres sideways and half as many along, per episode (``StopSpread``)."""
    from incom.envs import GYM_IDS, make_raw, resolve_task

    task = resolve_task(task)
    if episodes < 1 or workers < 1:
        raise ValueError(f"--episodes ({episodes}) and --workers ({workers}) must be >= 1")
    if hold < 0:
        raise ValueError(f"--hold must be >= 0, got {hold}")
    gym_id, out = GYM_IDS[task], Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".tmp_*"):  # leftovers of an interrupted episode: that seed is simply redone
        stale.unlink()
    bursts = BaseBursts(perturb) if perturb else None
    spread = StopSpread(stop_spread, stop_spread / 2) if stop_spread else None
    recipe = {"perturbation": bursts.describe() if bursts else None, "hold": hold,
              "stop_spread": spread.describe() if spread else None}
    attempted = _load_progress(out, gym_id, recipe)
    max_attempts = max_attempts or 5 * episodes + 10
    kept = lambda: sum(attempted[s] or keep_all for s in attempted if s >= seed)
    bar = tqdm(total=episodes, initial=min(kept(), episodes), desc=f"collect {task}", unit="demo")
    todo = (s for s in range(seed, seed + max_attempts) if s not in attempted)

    def record(s: int, ok: bool):
        attempted[s] = ok
        _save_progress(out, gym_id, attempted, recipe)
        bar.n = min(kept(), episodes)
        bar.set_postfix(tried=len(attempted), ok=sum(attempted.values()))

    if workers == 1:
        env = env or make_raw(task)
        for s in todo:
            if not _needed(attempted, seed, episodes, keep_all):
                break
            record(s, run_episode(env, out, gym_id, s, keep_all, bursts, hold, spread))
    else:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_worker_init,
                                 initargs=(task, str(out), keep_all, bursts, hold, spread)) as pool:
            running = set()
            while True:
                while len(running) < workers and _needed(attempted, seed, episodes, keep_all):
                    s = next(todo, None)
                    if s is None:
                        break
                    running.add(pool.submit(_worker_run, s))
                if not running:
                    break
                done, running = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    record(*f.result())
    bar.close()
    _trim(out, gym_id, attempted, seed, episodes, keep_all, recipe)
    return {"kept": min(kept(), episodes), "attempted": len(attempted),
            "successes": sum(attempted.values()), "out": str(out)}


def _trim(out: Path, gym_id: str, attempted: dict[int, bool], start: int, n: int, keep_all: bool,
          recipe: dict) -> None:
    """Parallel workers may finish a few episodes past the N-th kept seed; drop those so the result is the
    same as a single-worker run."""
    kept = sorted(s for s in attempted if s >= start and (attempted[s] or keep_all))
    for s in kept[n:]:
        for ext in (".h5", ".json"):
            (out / f"{episode_name(gym_id, s)}{ext}").unlink(missing_ok=True)
        del attempted[s]
    _save_progress(out, gym_id, attempted, recipe)


def add_arguments(parser) -> None:
    parser.add_argument("--task", required=True, choices=TASKS)
    parser.add_argument("--episodes", type=int, required=True, help="number of demos to keep")
    parser.add_argument("--out", required=True, help="output folder (rerun with the same folder to resume)")
    # incom eval uses env seeds s*100000 + episode (0.. for seed 0): demos from 1000 stay out of those scenes.
    parser.add_argument("--seed", type=int, default=1000, help="first episode seed; seeds are tried in order")
    parser.add_argument("--workers", type=int, default=1, help="parallel processes (one simulator each)")
    parser.add_argument("--keep-all", action="store_true", help="also keep failed episodes")
    parser.add_argument("--perturb", type=float, default=0.0, metavar="STD",
                        help="DART-style demos: execute base-velocity bursts of this std (normalised units), "
                             "record the expert's action (incom.envs.perturb); 0 = off")
    parser.add_argument("--hold", type=int, default=0, metavar="STEPS",
                        help="record this many expert steps past the first success (the robot holding still "
                             "at rest), so policies learn to stop; 0 = end at the first success")
    parser.add_argument("--stop-spread", type=float, default=0.0, metavar="M",
                        help="the expert stops its base up to M metres sideways (M/2 along) off its mark, "
                             "one random offset per episode, and reaches from there (incom.envs.perturb); "
                             "0 = off")


def main(args) -> int:
    stats = collect_demos(args.task, args.episodes, args.out, seed=args.seed, workers=args.workers,
                          keep_all=args.keep_all, perturb=args.perturb, hold=args.hold,
                          stop_spread=args.stop_spread)
    print(f"kept {stats['kept']} demos ({stats['successes']} successes in {stats['attempted']} attempts) "
          f"in {stats['out']}")
    return 0 if stats["kept"] >= args.episodes else 1
