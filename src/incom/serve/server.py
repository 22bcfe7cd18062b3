"""``incom serve``: a trained policy behind a WebSocket + msgpack endpoint (openpi-style wire format).

Protocol (details in docs/serving.md): on connect the server sends a metadata map; each request is an obs map
(numpy arrays, schema of ``incom.batch`` without the batch dim) plus optional ``executed_actions (k, A)``; each
reply is ``{"actions": (Tp, A) float32, "server_timing": {...}}`` or ``{"error": "..."}``. ``{"reset": true}``
clears the connection's action history. One model serves all connections: requests are processed on one worker
thread (the event loop only does I/O) and model calls are serialised with a lock (on one CPU/GPU, batching
small requests buys little and couples clients' latencies).
"""

from __future__ import annotations

import asyncio
import logging
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http import HTTPStatus
from pathlib import Path

import numpy as np
import torch
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from incom.config import point_count
from incom.history import ActionHistory
from incom.policies.base import Policy
from incom.serve.obs import build_batch
from incom.serve.wire import packb, unpackb

log = logging.getLogger("incom.serve")
DEFAULT_IMAGE_SIZE, DEFAULT_POINTS = 128, 1024
MAX_FRAME = 256 * 2**20  # an observation is ~0.25 MiB at the tiny preset; larger frames are refused (close 1009)


def resolve_policy_dir(run: str | Path) -> Path:
    """``--run`` may be a policy dir (has config.json), a checkpoint dir, or a run dir (newest checkpoint)."""
    from incom.checkpoint import latest_policy_dir
    return latest_policy_dir(run)


def _config_value(config, names: tuple[str, ...], default):
    """First attribute found among dotted ``names`` in the (policy-specific) config, else ``default``."""
    for name in names:
        obj = config
        for part in name.split("."):
            obj = getattr(obj, part, None)
        if obj is not None:
            return obj
    return default


class PolicyServer:
    """Holds one policy; ``process(history, msg)`` turns a decoded message into a reply (no I/O).

    ``image_size`` in the metadata is the model's input size (the policy resizes other sizes itself).
    """

    def __init__(self, policy: Policy, *, seed: int = 0):
        self.policy = policy.eval()
        self.spec = policy.config.batch_spec()
        cfg = policy.config
        self.image_size = int(_config_value(cfg, ("image_size", "vision.image_size", "img_size"), DEFAULT_IMAGE_SIZE))
        self.n_points = point_count(cfg, DEFAULT_POINTS)
        self._lock = threading.Lock()  # one model: inference calls are serialised
        # One worker thread: torch ops from one thread use one OpenMP team (each calling thread gets its own).
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="incom-infer")
        self._generator = torch.Generator(device=policy.device).manual_seed(seed)
        self.metadata = {
            "type": "metadata",
            "policy": policy.name,
            "layout": policy.layout.to_dict(),
            "action_dim": self.spec.action_dim,
            "horizon": self.spec.horizon,
            "history": self.spec.history,
            "proprio_dim": self.spec.proprio_dim,
            "cameras": list(self.spec.cameras),
            "image_size": [self.image_size, self.image_size],
            "n_points": self.n_points,
            "needs_points": self.spec.needs_points,
            "needs_images": self.spec.needs_images,
            "normalizer": policy.normalizer.stats(),
            "history_rule": "server-side per connection; append with 'executed_actions', clear with 'reset'",
        }

    def new_history(self) -> ActionHistory:
        return ActionHistory(self.spec.history, self.spec.action_dim)

    def infer(self, batch) -> tuple[np.ndarray, float]:
        """Validated batch of one -> ((Tp, A) float32 actions, inference ms)."""
        device = self.policy.device
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        with self._lock, torch.inference_mode():
            t0 = time.perf_counter()
            actions = self.policy.predict_action_chunk(batch, generator=self._generator)
            actions = actions[0].float().cpu().numpy()
            infer_ms = (time.perf_counter() - t0) * 1e3
        if not np.isfinite(actions).all():
            raise RuntimeError("policy produced NaN/Inf actions")
        return actions, infer_ms

    def prepare(self, history: ActionHistory, msg) -> tuple[dict | None, dict | None]:
        """Apply control fields; return (batch, None) to infer, or (None, reply) to answer at once."""
        if not isinstance(msg, dict):
            raise ValueError(f"request must be a map, got {type(msg).__name__}")
        if msg.get("reset"):
            history.reset()
            if set(msg) <= {"reset"}:
                return None, {"reset": True}
        if "executed_actions" in msg:
            history.extend(msg["executed_actions"])  # before the obs: the robot executed them already
        t0 = time.perf_counter()
        batch = build_batch(msg, history, self.spec.cameras, n_points=self.n_points,
                            needs_points=self.spec.needs_points)
        self.policy.validate(batch)
        return batch, {"prep_ms": (time.perf_counter() - t0) * 1e3}

    def warmup(self, n: int = 2) -> float:
        """Run the model on a dummy obs ``n`` times (allocations, kernels, compile); return the last ms."""
        from incom.testing import random_batch
        s = self.spec
        b = random_batch(1, N=self.n_points, V=max(len(s.cameras), 1), img=self.image_size, A=s.action_dim,
                         S=s.proprio_dim or 32, H=s.history, Tp=s.horizon, with_targets=False)
        if not s.cameras:
            b = {k: v for k, v in b.items() if k not in ("images", "depth", "intrinsics", "cam_to_base")}
        self.policy.validate(b)
        ms = 0.0
        for _ in range(n):
            ms = self.infer(b)[1]
        return ms

    # --- asyncio side --------------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        history = self.new_history()
        await ws.send(packb(self.metadata))
        try:
            async for frame in ws:
                await ws.send(packb(await self._reply(history, frame)))
        except ConnectionClosed:
            pass

    def process(self, history: ActionHistory, msg) -> dict:
        """One decoded request -> its reply map; bad input becomes ``{"error": ...}``, never an exception."""
        try:
            batch, reply = self.prepare(history, msg)
            if batch is None:
                return reply
            actions, infer_ms = self.infer(batch)
            return {"actions": actions, "server_timing": {"infer_ms": infer_ms, **reply}}
        except ValueError as e:
            return {"error": str(e)}
        except Exception as e:  # a policy bug must not kill the connection or the server
            log.exception("inference failed")
            return {"error": f"inference failed: {type(e).__name__}: {e}"}

    async def _reply(self, history: ActionHistory, frame) -> dict:
        if isinstance(frame, str):
            return {"error": "expected a binary msgpack frame, got a text frame"}
        try:
            msg = unpackb(frame)
        except ValueError as e:
            return {"error": str(e)}
        # All torch work (batch building too) runs in the worker: the event loop stays responsive, and one
        # thread doing torch ops avoids two OpenMP pools spinning against each other on small CPUs.
        return await asyncio.get_running_loop().run_in_executor(self._executor, self.process, history, msg)

    @staticmethod
    def _healthz(connection, request):
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "ok\n")
        return None

    async def serve_forever(self, host: str, port: int, stop: asyncio.Future, ready=None) -> None:
        """Serve until ``stop`` resolves; ``ready(port)`` is called once the socket is bound."""
        async with serve(self._handler, host, port, process_request=self._healthz, max_size=MAX_FRAME,
                         compression=None) as server:
            bound = server.sockets[0].getsockname()[1]
            log.info("serving %s on ws://%s:%d", self.metadata["policy"], host, bound)
            if ready is not None:
                ready(bound)
            await stop


class ServerThread:
    """Run a PolicyServer on a background event loop (tests, examples, benchmarks): ``with ServerThread(s) as t``."""

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0):
        self.server, self.host, self.port = server, host, None
        self._bound = threading.Event()
        self._error: BaseException | None = None
        self._loop = asyncio.new_event_loop()
        self._stop = self._loop.create_future()
        self._thread = threading.Thread(target=self._run, args=(host, port), daemon=True)

    def _run(self, host: str, port: int) -> None:
        try:
            self._loop.run_until_complete(self.server.serve_forever(host, port, self._stop, self._ready))
        except BaseException as e:
            self._error = e
            self._bound.set()

    def _ready(self, port: int) -> None:
        self.port = port
        self._bound.set()

    def __enter__(self) -> ServerThread:
        self._thread.start()
        self._bound.wait(30)
        if self._error is not None or self.port is None:
            raise RuntimeError(f"server failed to start: {self._error!r}")
        return self

    def __exit__(self, *exc) -> None:
        self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
        self._thread.join(10)
        self._loop.close()


def add_arguments(p) -> None:
    p.add_argument("--run", required=True, help="run dir (uses checkpoints/last) or a saved policy dir")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", choices=("cuda", "cpu"))
    p.add_argument("--seed", type=int, default=0, help="seed of the policy's sampling noise")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's); 1 is often fastest for small models on busy CPUs")


def main(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    policy_dir = resolve_policy_dir(args.run)
    server = PolicyServer(Policy.load(policy_dir, map_location=args.device), seed=args.seed)
    log.info("loaded %s from %s; warm-up inference %.1f ms", server.metadata["policy"], policy_dir,
             server.warmup())
    asyncio.run(_serve_until_signal(server, args.host, args.port))
    log.info("server stopped")
    return 0


async def _serve_until_signal(server: PolicyServer, host: str, port: int) -> None:
    loop = asyncio.get_running_loop()
    stop = loop.create_future()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
    await server.serve_forever(host, port, stop, ready=lambda p: print(f"ready ws://{host}:{p}", flush=True))
