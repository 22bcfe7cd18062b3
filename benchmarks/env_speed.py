"""HAB-lite benchmarks: env steps/s with both cameras, expert success over N seeds, seconds per demo.

    python benchmarks/env_speed.py speed   [--steps 200]          -> benchmarks/results/env_speed.md
    python benchmarks/env_speed.py rollout [--execute 4] [--camera-size 84]   -> appended to env_speed.md
    python benchmarks/env_speed.py experts [--seeds 50]            -> benchmarks/results/experts.md
    python benchmarks/env_speed.py collect [--episodes 3]          -> appended to env_speed.md
    python benchmarks/env_speed.py views                           -> docs/<task>_head.png
Timings depend on machine load: the result files record os.cpu_count() and the load average.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

RESULTS = Path(__file__).parent / "results"


def commit() -> str:
    import subprocess
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=RESULTS,
                         check=False)
    return out.stdout.strip() or "unknown"


def machine() -> str:
    return f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}"


def speed(args) -> str:
    import incom.envs as E

    t0 = time.perf_counter()
    env = E.make("pick", render=not args.state_only)
    env.reset(seed=0)
    start = time.perf_counter() - t0
    n, dt, cpu = expert_steps(env, args.steps, "steps", every=1)
    env.close()
    mode = "state only" if args.state_only else "head+hand RGB-D 128x128 + fused point cloud (1024)"
    # CPU time (all threads) per step is less sensitive than wall time to other jobs sharing the cores
    return (f"| {mode} | {n / dt:.1f} steps/s | {1000 * dt / n:.0f} ms/step wall, "
            f"{1000 * cpu / n:.0f} ms/step CPU | create+first reset {start:.1f} s | {machine()} |")


def expert_steps(env, steps: int, desc: str, every: int) -> tuple[int, float, float]:
    """Expert steps, observing every ``every``-th, resetting at episode ends: (n, wall s, CPU s)."""
    from incom.envs.experts import Expert

    expert, n, t0, c0 = Expert(env.unwrapped), 0, time.perf_counter(), time.process_time()
    for _ in tqdm(range(steps), desc=desc):
        _, _, term, trunc, _ = env.step(expert.act(), observe=(n + 1) % every == 0)
        n += 1
        if term or trunc:
            env.reset(seed=n)
            expert = Expert(env.unwrapped)
    return n, time.perf_counter() - t0, time.process_time() - c0


def rollout_speed(args) -> str:
    """Policy-steps/s of an evaluation-style rollout: an observation (both cameras + fusion) every
    ``--execute`` steps, blind physics steps in between (``IncomEnv.step(observe=False)``); the expert stands
    in for a policy."""
    import incom.envs as E

    env = E.make("pick", camera_size=args.camera_size)
    env.reset(seed=0)
    n, dt, cpu = expert_steps(env, args.steps, f"execute {args.execute}", every=args.execute)
    env.close()
    size = args.camera_size or 128
    return (f"| rollout, observe every {args.execute} steps, head+hand RGB-D {size}x{size} + fused points | "
            f"{n / dt:.1f} policy-steps/s | {1000 * dt / n:.0f} ms/step wall, "
            f"{1000 * cpu / n:.0f} ms/step CPU "
            f"| LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'default')} | {machine()} |")


def experts(args) -> str:
    import incom.envs as E
    from incom.envs.experts import rollout

    rows = ["| task | success | mean steps (successes) | seeds |", "|---|---|---|---|"]
    for task in args.tasks:
        env = E.make_raw(task, render=False)
        results = [rollout(env, seed=s) for s in tqdm(range(args.seeds), desc=task)]
        env.close()
        ok = [steps for success, steps in results if success]
        failed = [s for s, (success, _) in enumerate(results) if not success]
        rows.append(f"| {task} | {len(ok)}/{args.seeds} ({100 * len(ok) / args.seeds:.0f} %) | "
                    f"{np.mean(ok) if ok else float('nan'):.0f} | 0..{args.seeds - 1} (failed: {failed}) |")
        print(rows[-1], flush=True)
    return "\n".join(rows)


def collect(args) -> str:
    from incom.envs.collect import collect_demos

    rows = []
    for task in args.tasks:
        with tempfile.TemporaryDirectory() as out:
            t0, c0 = time.perf_counter(), time.process_time()
            stats = collect_demos(task, args.episodes, out, seed=0)
            dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        n = max(stats["attempted"], 1)
        rows.append(f"| collect {task} | {dt / n:.1f} s wall, {cpu / n:.1f} s CPU per attempted demo "
                    f"({stats['kept']}/{stats['attempted']} kept, incl. start-up) | {machine()} |")
        print(rows[-1], flush=True)
    return "\n".join(rows)


def views(args) -> str:
    """Head (and hand) camera at the start and once the expert's base has arrived, one PNG per task."""
    from PIL import Image

    import incom.envs as E
    from incom.envs.experts import Expert

    docs = Path(__file__).parent.parent / "docs"
    docs.mkdir(exist_ok=True)
    lines = []
    for task in args.tasks:
        env = E.make(task)
        obs, _ = env.reset(seed=0)
        frames, expert = [obs["images"][0]], Expert(env.unwrapped)
        for _ in tqdm(range(200), desc=task):
            obs, _, term, trunc, _ = env.step(expert.act())
            if expert.stage >= 2 or term or trunc:
                break
        frames += [obs["images"][0], obs["images"][1]]
        tile = np.concatenate([f.transpose(1, 2, 0) for f in frames], axis=1)
        path = docs / f"{task}_head.png"
        Image.fromarray(tile).resize((tile.shape[1] * 2, tile.shape[0] * 2), Image.NEAREST).save(path)
        env.close()
        lines.append(f"{task}: {path} (head at reset | head at the pre-manipulation pose | hand there)")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["speed", "rollout", "experts", "collect", "views"])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--state-only", action="store_true")
    p.add_argument("--execute", type=int, default=4, help="rollout: observe every N steps")
    p.add_argument("--camera-size", type=int, default=None, help="rollout: render cameras at S x S")
    p.add_argument("--tasks", nargs="+", default=["pick", "place", "open", "close"])
    args = p.parse_args()
    text = {"speed": speed, "rollout": rollout_speed, "experts": experts, "collect": collect,
            "views": views}[args.what](args)
    print(text)
    if args.what == "views":
        return 0
    name = "experts.md" if args.what == "experts" else "env_speed.md"
    with open(RESULTS / name, "a") as f:
        f.write(f"\n<!-- {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {commit()}: "
                f"python {' '.join(sys.argv)} -->\n"
                f"{text}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
