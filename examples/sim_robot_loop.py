"""A simulated robot driven through the policy server: HAB-lite task <-> broker <-> client <-> server.

    # terminal 1
    incom serve --run runs/tiny --port 8000
    # terminal 2
    python examples/sim_robot_loop.py --port 8000 --task pick

Without ``--port`` the script starts its own server in-process from ``--run`` (or, with neither, an untrained
incom tiny policy, which checks the plumbing only). The robot side only ever sees
numpy observations and (A,) actions; the broker executes each chunk at ``--control-hz`` and fetches the next
one early (see ``incom.broker``). Needs the ManiSkill3 renderer (Vulkan), like ``incom eval``.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time

import numpy as np
from tqdm import tqdm

from incom.broker import ActionChunkBroker
from incom.client import PolicyClient


class SimRobot:
    """The env as a robot: ``act(a)`` steps the physics without rendering; ``observe()`` renders the cameras
    of the current state, only when the broker asks for a new chunk."""

    def __init__(self, task: str, seed: int, n_points: int):
        from incom.envs import make
        self.env = make(task, seed=None, n_points=n_points)
        self.obs, _ = self.env.reset(seed=seed)
        self.done, self.success, self.steps = False, False, 0

    def observe(self) -> dict:
        if self.obs is None:
            self.obs = self.env.observe()
        return self.obs

    def act(self, action: np.ndarray) -> None:
        if self.done:
            return
        self.obs, _, terminated, truncated, info = self.env.step(action, observe=False)
        self.steps += 1
        self.success |= info["success"]
        self.done = terminated or truncated or self.success


@contextlib.contextmanager
def server_for(args, proprio_dim: int):
    """Yield (host, port): the given server, or one started here from --run."""
    if args.port is not None:
        yield args.host, args.port
        return
    from incom.policies import make_policy
    from incom.policies.base import Policy
    from incom.serve.server import PolicyServer, ServerThread, resolve_policy_dir
    if args.run:
        policy = Policy.load(resolve_policy_dir(args.run), map_location=args.device)
    else:
        print("no --run: serving an UNTRAINED incom tiny policy (checks the plumbing only)", file=sys.stderr)
        policy = make_policy("incom", "tiny", proprio_dim=proprio_dim).to(args.device).eval()
    server = PolicyServer(policy)
    print(f"warm-up inference {server.warmup(1):.0f} ms", file=sys.stderr)
    with ServerThread(server) as t:
        yield "127.0.0.1", t.port


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", help="run or policy dir, served in-process when no --port is given")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=None, help="an `incom serve` already listening")
    p.add_argument("--device", default="cpu")
    p.add_argument("--task", default="pick")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--points", type=int, default=1024, help="points per observation (the tiny preset's 1024)")
    p.add_argument("--control-hz", type=float, default=20.0, help="Fetch's default control rate in ManiSkill")
    args = p.parse_args()
    robot = SimRobot(args.task, args.seed, args.points)
    with server_for(args, robot.obs["proprio"].shape[0]) as (host, port), PolicyClient(host, port) as client:
        client.reset()
        broker = ActionChunkBroker(lambda obs, ex: client.infer(obs, executed_actions=ex)["actions"],
                                   client.metadata["action_dim"], control_hz=args.control_hz)
        bar = tqdm(total=args.steps, desc=args.task)
        t0 = time.monotonic()

        def act(a):
            robot.act(a)
            bar.update()

        broker.run(robot.observe, act, args.steps, stop=lambda: robot.done)
        broker.close()
        bar.close()
        print(f"steps {robot.steps}, success {robot.success}, stalls {broker.stalls}, "
              f"latency estimate {broker.latency_s * 1e3:.0f} ms, wall {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
