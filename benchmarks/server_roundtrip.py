"""Policy-server round-trip overhead on loopback: median (client round trip - server infer_ms).

Obs sizes follow the tiny preset: 2 x 3x128x128 uint8 images, 2 x 128x128 depth, 1024 points (+rgb, mask),
proprio, cameras' K and pose; the reply is a (Tp, A) chunk. The policy is a stand-in that returns zeros, so
the number isolates serialisation + socket + server bookkeeping (what the goal, <= 5 ms, is about). The server
runs in a child process, as for a real robot; a bare websockets echo of the same bytes is printed as the
floor, since on a small shared CPU scheduling delays from other jobs dominate both.

    .venv/bin/python benchmarks/server_roundtrip.py [--n 300] [--policy incom]   # --policy: a real one too
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import trange

from incom.client import PolicyClient
from incom.config import PolicyConfig
from incom.policies.base import Policy, register_policy
from incom.serve.server import PolicyServer
from incom.serve.wire import packb
from incom.testing import random_batch


@register_policy("bench_zeros")
class ZerosPolicy(Policy):
    """Returns zeros instantly (after validating the batch like any policy)."""

    def __init__(self, config):
        super().__init__(config)
        self.dummy = torch.nn.Parameter(torch.zeros(1))

    def forward(self, batch):
        raise NotImplementedError("benchmark stand-in: inference only")

    def _predict_chunk(self, obs, generator=None):
        return torch.zeros(len(obs["proprio"]), self.config.horizon, self.config.action_dim)


def make_obs(img: int, n_points: int, S: int) -> dict:
    b = random_batch(1, N=n_points, V=2, img=img, S=S, with_targets=False)
    return {k: b[k][0].numpy() for k in ("images", "depth", "intrinsics", "cam_to_base", "point_cloud",
                                         "point_rgb", "point_mask", "proprio")}


def _serve_in_child(policy_dir: str, img: int, n_points: int, threads: int, conn) -> None:
    """Child process: server as `incom serve` runs it (own interpreter, GIL, event loop; reads the dir)."""
    import asyncio
    torch.set_num_threads(threads)
    server = PolicyServer(Policy.load(policy_dir))
    server.image_size, server.n_points = img, n_points
    server.warmup(1)

    async def run():
        stop = asyncio.get_running_loop().create_future()
        asyncio.get_running_loop().add_reader(conn.fileno(), lambda: stop.done() or stop.set_result(None))
        await server.serve_forever("127.0.0.1", 0, stop, ready=conn.send)
    asyncio.run(run())


def _echo_in_child(conn) -> None:
    """Child process: a bare websockets server that answers every frame from a worker thread (the floor)."""
    import asyncio

    from websockets.asyncio.server import serve
    reply = packb({"actions": np.zeros((8, 13), np.float32)})

    async def handler(ws):
        async for _ in ws:
            await ws.send(await asyncio.to_thread(lambda: reply))

    async def run():
        stop = asyncio.get_running_loop().create_future()
        asyncio.get_running_loop().add_reader(conn.fileno(), lambda: stop.done() or stop.set_result(None))
        async with serve(handler, "127.0.0.1", 0, max_size=None, compression=None) as server:
            conn.send(server.sockets[0].getsockname()[1])
            await stop
    asyncio.run(run())


def echo_floor(n: int, img: int, n_points: int) -> float:
    """Median round trip (ms) of the same request bytes through a bare websockets + thread-hop echo."""
    from websockets.sync.client import connect
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_echo_in_child, args=(child,), daemon=True)
    proc.start()
    frame = packb(make_obs(img, n_points, 30))
    try:
        port = parent.recv()
        with connect(f"ws://127.0.0.1:{port}", max_size=None, compression=None) as ws:
            times = []
            for _ in range(n + 10):
                t0 = time.perf_counter()
                ws.send(frame)
                ws.recv()
                times.append((time.perf_counter() - t0) * 1e3)
        return statistics.median(times[10:])
    finally:
        parent.send("stop")
        proc.join(30)


def measure(policy: Policy, n: int, img: int, n_points: int, threads: int) -> dict:
    """Client here, server in a child process (a robot client is never in the server's process)."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    tmp = tempfile.TemporaryDirectory(prefix="incom-bench-")
    policy.save(Path(tmp.name) / "policy")
    proc = ctx.Process(target=_serve_in_child,
                       args=(str(Path(tmp.name) / "policy"), img, n_points, threads, child), daemon=True)
    proc.start()
    try:
        while not parent.poll(1):
            if not proc.is_alive():
                raise RuntimeError(f"benchmark server for {policy.name} exited with code {proc.exitcode}")
        port = parent.recv()
        return _time_requests(policy, port, n, img, n_points, threads)
    finally:
        if proc.is_alive():
            parent.send("stop")
        proc.join(30)
        tmp.cleanup()


def _time_requests(policy: Policy, port: int, n: int, img: int, n_points: int, threads: int) -> dict:
    obs = make_obs(img, n_points, policy.config.proprio_dim)
    executed = np.zeros((1, policy.config.action_dim), np.float32)
    rtt, infer, prep = [], [], []
    with PolicyClient("127.0.0.1", port) as c:
        for i in trange(n + 10, desc=policy.name, file=sys.stderr):
            t0 = time.perf_counter()
            reply = c.infer(obs, executed_actions=executed)
            dt = (time.perf_counter() - t0) * 1e3
            if i >= 10:  # first calls warm the socket and allocator
                rtt.append(dt)
                infer.append(reply["server_timing"]["infer_ms"])
                prep.append(reply["server_timing"]["prep_ms"])
    over = [r - i for r, i in zip(rtt, infer)]
    nbytes = sum(v.nbytes for v in obs.values())
    return {"policy": policy.name, "threads": threads, "request_kb": nbytes / 1024,
            "rtt_ms": statistics.median(rtt), "infer_ms": statistics.median(infer),
            "prep_ms": statistics.median(prep),
            "overhead_ms": statistics.median(over), "overhead_p90_ms": float(np.percentile(over, 90))}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=200)
    p.add_argument("--img", type=int, default=128)
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--policy", default=None, help="also measure this registered policy's tiny preset")
    args = p.parse_args()
    # Both torch thread settings: on a small busy CPU, OpenMP threads spinning after each op starve the event
    # loop and the (in-process) client, which shows as socket overhead; `incom serve --threads 1` avoids it.
    thread_counts = sorted({torch.get_num_threads(), 1}, reverse=True)
    cfg = PolicyConfig(proprio_dim=30)
    results = [measure(ZerosPolicy(cfg).eval(), args.n, args.img, args.points, t) for t in thread_counts]
    if args.policy:
        from incom.policies import make_policy
        results.append(measure(make_policy(args.policy, "tiny").eval(), max(args.n // 10, 5), args.img,
                               args.points, thread_counts[-1]))
    floor = echo_floor(args.n, args.img, args.points)
    with open("/proc/loadavg") as f:
        print(f"load average {f.read().split()[0]}, {os.cpu_count()} CPUs; bare websockets echo of the same "
              f"request with a thread hop (the floor on this machine now): {floor:.2f} ms")
    for r in results:
        verdict = "met" if r["overhead_ms"] <= 5.0 else "NOT met"
        print(f"{r['policy']:>12} threads={r['threads']}: request {r['request_kb']:.0f} KiB  "
              f"rtt {r['rtt_ms']:.2f} ms"
              f"  infer {r['infer_ms']:.2f} ms  prep {r['prep_ms']:.2f} ms  overhead (rtt - infer) median "
              f"{r['overhead_ms']:.2f} ms, p90 {r['overhead_p90_ms']:.2f} ms  [goal <= 5 ms: {verdict}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
