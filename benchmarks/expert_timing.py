"""How much of the 200-step episode the scripted experts use: success and steps to the first success on the
evaluation scenes (env seeds 100000-100019 and 200000-200019, incom eval's seeds 1 and 2), today's expert
beside version 1 (the drawer reach waited for the base to come within 0.3 m of its goal). State-only env, no
rendering: ~1 min a task on one core.

  python benchmarks/expert_timing.py --tasks open close pick place
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

from incom.envs import MAX_EPISODE_STEPS, make_raw
from incom.envs.experts import Expert, rollout


class ExpertV1(Expert):
    """EXPERT_VERSION 1: every drive stage waits until the base is near its goal before the reach."""

    def _drive(self, target_xy, standoff, wait: bool = True):
        return super()._drive(target_xy, standoff, wait=True)


def first_success(env, cls, seed: int) -> int | None:
    success, steps = rollout(env, cls, seed=seed, max_steps=MAX_EPISODE_STEPS)
    return steps if success else None


def row(task: str, name: str, steps: list[int | None], seeds: list[int]) -> str:
    ok = [s for s in steps if s is not None]
    failed = [seed for seed, s in zip(seeds, steps) if s is None]
    return (f"| {task} | {name} | {len(ok)}/{len(steps)} | {np.median(ok):.1f} | {max(ok)} | "
            f"{MAX_EPISODE_STEPS - max(ok)} | {failed or '-'} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["open", "close", "pick", "place"])
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[1, 2])
    p.add_argument("--episodes", type=int, default=20)
    a = p.parse_args()
    seeds = [s * 100_000 + e for s in a.eval_seeds for e in range(a.episodes)]
    lines = ["| task | expert | success | median steps | max | least slack | failed seeds |",
             "|---|---|---|---|---|---|---|"]
    for task in a.tasks:
        env = make_raw(task, render=False)
        for name, cls in (("version 1", ExpertV1), ("today's", Expert)):
            steps = [first_success(env, cls, s) for s in tqdm(seeds, desc=f"{task} {name}", leave=False)]
            lines.append(row(task, name, steps, seeds))
        env.close()
    print("\n".join(lines))


if __name__ == "__main__":
    main()
