"""The policy's own frames as demos: an ``incom eval`` JSON's episodes replayed on the rendering env (the CPU
physics is deterministic for the same env seed and actions) and written in the demos' format by ManiSkill's
``RecordEpisode``, as ``incom collect`` writes the expert's; their actions are the policy's.

A perception readout scored on the expert's frames (``oracle.py score``) says how well it finds the object
where the expert drove; on these it is scored where the policy drove, where its failures happen:

  python benchmarks/rollout_demos.py --eval RUN/eval/pick_seed1.json --out runs/rollouts/RUN
  python benchmarks/oracle.py score --reader keypoint --run OTHER_RUN --data runs/rollouts/RUN
  python benchmarks/keypoint_probe.py ... --heldout runs/rollouts/RUN
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from incom.envs import GYM_IDS, resolve_task
from incom.envs.collect import episode_name

WHICH = ("all", "failures", "successes")


def chosen(eval_json: Path, which: str) -> tuple[str, list[dict]]:
    """(task, the JSON's episodes with actions that ``which`` names)."""
    result = json.loads(eval_json.read_text())
    eps = [e for e in result.get("episodes", []) if e.get("actions")]
    if which != "all":
        eps = [e for e in eps if (e.get("failure") is None) == (which == "successes")]
    if not eps:
        raise ValueError(f"{eval_json}: no episode with recorded actions among the {which}")
    return result["task"], eps


def write_episode(env, out: Path, gym_id: str, record: dict, source: str) -> Path:
    """Replay ``record``'s actions from its env seed on ``env`` (raw, rendering) into ``out``'s h5 + json."""
    from mani_skill.utils.wrappers.record import RecordEpisode

    name = episode_name(gym_id, record["env_seed"])
    tmp = f".tmp_{name}"
    rec = RecordEpisode(env, str(out), trajectory_name=tmp, save_video=False, save_on_reset=False,
                        record_reward=True, source_type="rollout", source_desc=source)
    try:
        rec.reset(seed=record["env_seed"])
        for action in record["actions"]:
            rec.step(np.asarray(action, dtype=np.float32))
        rec.flush_trajectory(save=True)
    finally:
        rec._h5_file.close()  # not rec.close(): that would close the shared env too
    for ext in (".h5", ".json"):
        os.replace(out / f"{tmp}{ext}", out / f"{name}{ext}")
    return out / f"{name}.h5"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--eval", required=True, type=Path, help="an incom eval JSON (its episodes' actions)")
    p.add_argument("--out", required=True, type=Path, help="folder for the episodes' h5 + json")
    p.add_argument("--which", choices=WHICH, default="all", help="which episodes to write")
    args = p.parse_args(argv)
    from incom.envs import make_raw

    task, eps = chosen(args.eval, args.which)
    args.out.mkdir(parents=True, exist_ok=True)
    env = make_raw(task, render=True)
    source = f"incom eval rollout replayed from {args.eval}"
    for e in tqdm(eps, desc="replay", unit="episode"):
        write_episode(env, args.out, GYM_IDS[resolve_task(task)], e, source)
    env.close()
    print(f"{len(eps)} episodes ({args.which}) of {args.eval} -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
