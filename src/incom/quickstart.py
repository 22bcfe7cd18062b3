"""``incom quickstart``: collect demos on the embedded default task, train the tiny preset, evaluate, plot.

Every stage is the public CLI command a user would type (printed before it runs), so the quick start is also a
worked example. Re-running resumes: collection and training pick up where they stopped.
Quick-start hyper-parameters differ from the paper's (lr 3e-4, 100 warm-up steps, batch 16, 2400 steps)
because a few thousand steps on a CPU cannot afford the paper's 1e-4 with 1000 warm-up steps; lr 1e-3 fitted
the demos better and did worse in closed loop (benchmarks/results/learning.md). The flow sampler's temperature
is the tiny preset's (``--flow-temperature`` overrides it). ``--perturb`` (DART demos) is off: it did worse.
Pick, where the policy must find the object, takes 50 demos and ``TASK_SETS``'s recipe (before ``--set``).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

from incom.envs import TASKS

HOLD = {"pick": 30, "place": 30, "place_wide": 30}  # MS-HAB's pick/place success: arm at rest, robot static
SAMPLE_CACHE_MB = 3000  # every sample of 50 demos (~0.26 MB each): later epochs skip decoding and fusion
DEMOS = {"pick": 50}
# Pick's recipe (benchmarks/results/pick.md sections 7-9): ground removed and FPS points, so the cube is in
# the cloud; the two-stage keypoint, supervised by the cube's privileged position in training; the dense head.
TASK_SETS = {"pick": ("decoder=dense", "points.min_z=0.05", "points.sampler=fps",
                      "keypoint_target=obj_pose_wrt_base", "keypoint_context=true", "keypoint_fourier=8",
                      "keypoint_lr_scale=10", "keypoint_stages=2", "keypoint_jitter=0.1,0.2")}


def cli(argv: list[str]) -> int:
    """One stage: the public command in its own process (its own threads, no import of the CLI here)."""
    return subprocess.run([sys.executable, "-m", "incom", *argv], check=False).returncode


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="close", choices=TASKS)
    p.add_argument("--demos", type=int, default=None, help="demos to collect (default 50 for pick, else 30)")
    p.add_argument("--steps", type=int, default=2400, help="training steps")
    p.add_argument("--hold", type=int, default=None,
                   help="collect --hold: steps recorded past the first success (default 30 for pick/place, "
                        "whose success wants the robot still at the end; 0 for open/close)")
    p.add_argument("--perturb", type=float, default=0.0,
                   help="collect --perturb: DART base bursts (0 = clean demos)")
    p.add_argument("--flow-temperature", type=float, default=None,
                   help="initial-noise scale of the flow sampler (default: the tiny preset's)")
    p.add_argument("--batch-size", type=int, default=16)
    # 20, not 10: at a ~20 % success rate, 10 episodes would show 0 successes about one run in nine.
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes (one seed)")
    p.add_argument("--execute", type=int, default=4, help="actions run per Tp=8 chunk before re-planning")
    p.add_argument("--out", default="runs/quickstart")
    p.add_argument("--workers", type=int, default=2, help="simulator processes for collection and evaluation")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="policy config override passed on to incom train (repeatable)")


def stage(name: str, argv: list[str], timings: dict) -> None:
    print(f"\n=== {name}: incom {shlex.join(argv)}", flush=True)
    t0 = time.time()
    code = cli(argv)
    timings[name] = round(time.time() - t0, 1)
    if code:
        raise SystemExit(f"quickstart: stage {name!r} failed (exit {code})")


def main(args) -> int:
    out = Path(args.out)
    demos, run, result = out / "demos", out / "run", out / "eval" / f"{args.task}.json"
    timings: dict[str, float] = {}
    hold = args.hold if args.hold is not None else HOLD.get(args.task, 0)
    n_demos = args.demos if args.demos is not None else DEMOS.get(args.task, 30)
    stage("collect", ["collect", "--task", args.task, "--episodes", str(n_demos), "--out", str(demos),
                      "--workers", str(args.workers), "--perturb", str(args.perturb), "--hold", str(hold)],
          timings)
    train = ["train", "--data", str(demos), "--preset", "tiny", "--out", str(run), "--steps", str(args.steps),
             "--batch-size", str(args.batch_size), "--lr", "3e-4", "--warmup", "100",
             "--save-every", str(max(1, args.steps // 4)), "--num-workers", "0",
             "--sample-cache-mb", str(SAMPLE_CACHE_MB)]
    if args.flow_temperature is not None:
        train += ["--set", f"flow_temperature={args.flow_temperature}"]
    for item in (*TASK_SETS.get(args.task, ()), *args.set):
        train += ["--set", item]
    if (run / "checkpoints").exists():
        train.append("--resume")
    stage("train", train, timings)
    stage("eval", ["eval", "--run", str(run), "--task", args.task, "--episodes", str(args.episodes),
                   "--seeds", "0", "--execute", str(args.execute), "--workers", str(args.workers),
                   "--out", str(result)], timings)
    plot = out / "scale_weights.png"
    stage("plot", ["plot", "scale-weights", "--eval", str(result), "--out", str(plot)], timings)
    rate = json.loads(result.read_text())["mean"]
    print(f"\nquickstart done in {sum(timings.values()):.0f} s ({timings})\n"
          f"  demos:        {demos}\n"
          f"  run:          {run}  (TensorBoard: tensorboard --logdir {run / 'tb'})\n"
          f"  evaluation:   {result}  success {rate:.0%} over {args.episodes} episodes\n"
          f"  scale weights plot: {plot}")
    return 0
