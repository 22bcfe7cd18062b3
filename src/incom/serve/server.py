"""``incom serve``: a trained policy behind a WebSocket + msgpack endpoint (openpi-style wire format).

Protocol (details in docs/serving.md): on connect the server sends a metadata map; each request is an obs map
(numpy arrays, schema of ``incom.batch`` without the batch dim) plus optional ``executed_actions (k, A)``;
each reply is ``{"actions": (Tp, A) float32, "server_timing": {...}}`` or ``{"error": "..."}``.
``{"reset": true}`` clears the connection's action history. One model serves all connections: requests are
processed on one worker thread (the event loop only does I/O) and model calls are serialised with a lock (on
one CPU/GPU, batching small requests buys little and couples clients' latencies).

Hardening: frames above ``max_frame_bytes`` are refused from their header (close 1009); frames are decoded
on a thread of their own, never on the event loop; handshakes carrying an ``Origin`` header (browsers) are
refused unless allowed; with a token set, handshakes must carry it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hmac
import ipaddress
import logging
import os
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http import HTTPStatus
from pathlib import Path
from typing import Self

import numpy as np
import torch
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from incom.batch import DEFAULT_IMAGE_SIZE, example_batch
from incom.history import ActionHistory
from incom.observation import observation_to_batch
from incom.policies.base import Policy
from incom.serve.obs import largest_obs_bytes, request_observation
from incom.serve.wire import TOKEN_ENV, packb, unpack_request
from incom.threads import add_threads_argument, set_threads

log = logging.getLogger("incom.serve")
MIN_IMAGE_SIDE = 1280  # a 720p camera frame: clients may send their cameras' size, the policy resizes


def resolve_policy_dir(run: str | Path) -> Path:
    """``--run`` may be a policy dir (has config.json), a checkpoint dir, or a run dir (newest checkpoint)."""
    from incom.checkpoint import latest_policy_dir
    return latest_policy_dir(run)


class PolicyServer:
    """Holds one policy; ``process(history, msg)`` turns a decoded message into a reply (no I/O).

    ``image_size`` in the metadata is the model's input size (the policy resizes other sizes itself).
    ``max_frame_bytes`` / ``max_image_side`` bound a request (None: derived, see the properties).
    """

    def __init__(self, policy: Policy, *, seed: int = 0, max_frame_bytes: int | None = None,
                 max_image_side: int | None = None):
        self.policy = policy.eval()
        self.spec = policy.config.batch_spec()
        # Sizes of the warm-up obs and the request caps; the metadata states the spec's own (maybe None).
        self.image_size = DEFAULT_IMAGE_SIZE if self.spec.image_size is None else self.spec.image_size
        self.n_points = self.spec.cloud_points
        self._lock = threading.Lock()  # one model: inference calls are serialised
        # One worker thread: torch ops from one thread use one OpenMP team (each calling thread gets its own).
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="incom-infer")
        # Decoding has its own thread: a big frame neither blocks the event loop nor queues behind inference.
        self._decoder = ThreadPoolExecutor(1, thread_name_prefix="incom-decode")
        self._max_frame_bytes, self._max_image_side = max_frame_bytes, max_image_side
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
            # The input contract exactly as the policy declares it (incom.batch.BatchSpec).
            "image_size": None if self.spec.image_size is None else [self.spec.image_size] * 2,
            "n_points": self.spec.n_points,
            # How the server fuses depth into points; a client sending its own cloud should select the same.
            "point_sampling": dataclasses.asdict(self.spec.sampling),
            **{f"needs_{k}": getattr(self.spec, f"needs_{k}")
               for k in ("points", "point_rgb", "images", "depth", "camera_geometry")},
            "normalizer": policy.normalizer.stats(),
            "history_rule": "server-side per connection; append with 'executed_actions', clear with 'reset'",
        }

    @property
    def max_image_side(self) -> int:
        """Largest image / depth side accepted: 4x the model's input or MIN_IMAGE_SIDE, whichever is more."""
        return self._max_image_side or max(4 * self.image_size, MIN_IMAGE_SIDE)

    @property
    def max_points(self) -> int:
        """Points accepted per cloud: 4x what the policy reads (clients need not subsample exactly)."""
        return 4 * self.n_points

    @property
    def max_frame_bytes(self) -> int:
        """Frame cap unless set: the largest valid observation x2 (float64 depth, framing) + 1 MiB."""
        if self._max_frame_bytes:
            return self._max_frame_bytes
        s = self.spec
        need = largest_obs_bytes(max(len(s.cameras), 1), self.max_image_side, self.max_points,
                                 s.proprio_dim or 1024, s.action_dim)
        return 2 * need + 2**20

    def limits(self) -> dict:
        """The request bounds, sent with the metadata so that clients can check before sending."""
        return {"max_frame_bytes": self.max_frame_bytes, "max_image_side": self.max_image_side,
                "max_points": self.max_points}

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
        return actions, infer_ms  # finite: Policy.predict_action_chunk raises NonFiniteActionError otherwise

    def prepare(self, history: ActionHistory, msg) -> tuple[dict | None, dict | None]:
        """Apply control fields; return (batch, None) to infer, or (None, reply) to answer at once."""
        if not isinstance(msg, dict):
            raise ValueError(f"request must be a map, got {type(msg).__name__}")  # noqa: TRY004
        if msg.get("reset"):
            history.reset()
            if set(msg) <= {"reset"}:
                return None, {"reset": True}
        if "executed_actions" in msg:
            history.extend(msg["executed_actions"])  # before the obs: the robot executed them already
        t0 = time.perf_counter()
        obs = request_observation(msg, max_side=self.max_image_side, max_points=self.max_points)
        batch = observation_to_batch(obs, history, self.spec)
        self.policy.validate(batch)
        return batch, {"prep_ms": (time.perf_counter() - t0) * 1e3}

    def warmup(self, n: int = 2) -> float:
        """Run the model on a dummy obs ``n`` times (allocations, kernels, compile); return the last ms."""
        b = example_batch(self.spec, image_size=self.image_size, n_points=self.n_points)
        self.policy.validate(b)
        ms = 0.0
        for _ in range(n):
            ms = self.infer(b)[1]
        return ms

    # --- asyncio side --------------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        history = self.new_history()
        await ws.send(packb({**self.metadata, **self.limits()}))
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
        loop = asyncio.get_running_loop()
        try:
            msg = await loop.run_in_executor(self._decoder, unpack_request, frame)
        except ValueError as e:
            return {"error": str(e)}
        # All torch work (batch building too) runs in the worker: the event loop stays responsive, and one
        # thread doing torch ops avoids two OpenMP pools spinning against each other on small CPUs.
        return await loop.run_in_executor(self._executor, self.process, history, msg)

    async def serve_forever(self, host: str, port: int, stop: asyncio.Future, ready=None, *,
                            token: str | None = None, allow_origins: tuple[str, ...] = ()) -> None:
        """Serve until ``stop`` resolves; ``ready(port)`` is called once the socket is bound.

        ``token``: handshakes must carry it (``_authorised``). ``allow_origins``: ``Origin`` header values
        accepted besides none at all (every browser sends one; robot-side clients send none).
        """
        if not token and not _is_loopback(host):
            log.warning("serving on %s without a token: anyone who can reach the port can drive the robot "
                        "(set --token or $%s)", host, TOKEN_ENV)
        # max_queue 2: a request/reply client needs one queued frame, and each may hold max_size bytes.
        async with serve(self._handler, host, port, process_request=_gate(token), compression=None,
                         origins=[None, *allow_origins], max_size=self.max_frame_bytes,
                         max_queue=2) as server:
            bound = server.sockets[0].getsockname()[1]
            log.info("serving %s on ws://%s:%d", self.metadata["policy"], host, bound)
            if ready is not None:
                ready(bound)
            await stop


def _is_loopback(host: str | None) -> bool:
    try:
        return ipaddress.ip_address(host or "").is_loopback
    except ValueError:
        return host == "localhost"


def _authorised(header: str | None, token: str) -> bool:
    """``Authorization: Bearer <token>`` (incom's client) or ``Api-Key <token>`` (openpi's ``api_key``)."""
    scheme, _, value = (header or "").partition(" ")
    ok = hmac.compare_digest(value.strip().encode(), token.encode())
    return ok and scheme.lower() in ("bearer", "api-key")


def _gate(token: str | None):
    """process_request: ``/healthz`` answers anyone; with a token, other handshakes without it get 401."""
    def gate(connection, request):
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "ok\n")
        if token and not _authorised(request.headers.get("Authorization"), token):
            return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")
        return None
    return gate


class ServerThread:
    """Run a PolicyServer on a background event loop (tests, examples, benchmarks).

    ``with ServerThread(s) as t``; ``options`` go to ``serve_forever`` (token, allow_origins).
    """

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0, **options):
        self.server, self.host, self.port, self._options = server, host, None, options
        self._bound = threading.Event()
        self._error: BaseException | None = None
        self._loop = asyncio.new_event_loop()
        self._stop = self._loop.create_future()
        self._thread = threading.Thread(target=self._run, args=(host, port), daemon=True)

    def _run(self, host: str, port: int) -> None:
        try:
            self._loop.run_until_complete(self.server.serve_forever(host, port, self._stop, self._ready,
                                                                    **self._options))
        except BaseException as e:  # noqa: BLE001 - reported by __enter__
            self._error = e
            self._bound.set()

    def _ready(self, port: int) -> None:
        self.port = port
        self._bound.set()

    def __enter__(self) -> Self:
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
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                   choices=("cuda", "cpu"))
    p.add_argument("--seed", type=int, default=0, help="seed of the policy's sampling noise")
    add_threads_argument(p)
    p.add_argument("--token", default=os.environ.get(TOKEN_ENV) or None,
                   help=f"shared secret clients must send (default ${TOKEN_ENV}, which keeps it out of `ps`)")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="accept WebSocket handshakes from this browser Origin (repeatable; default: none)")
    p.add_argument("--max-frame-mib", type=float, default=None,
                   help="largest request frame (default: the largest valid observation x2 + 1 MiB)")
    p.add_argument("--max-image-side", type=int, default=None,
                   help=f"largest image side accepted (default: 4x the model's input or {MIN_IMAGE_SIDE})")


def main(args) -> int:
    if not 0 <= args.port <= 65535:  # checked before the model loads, not at bind time
        raise ValueError(f"--port must be 0-65535 (0: any free port), got {args.port}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    log.info("torch threads: %d", set_threads(args.threads))
    policy_dir = resolve_policy_dir(args.run)
    max_frame = int(args.max_frame_mib * 2**20) if args.max_frame_mib else None
    server = PolicyServer(Policy.load(policy_dir, map_location=args.device), seed=args.seed,
                          max_frame_bytes=max_frame, max_image_side=args.max_image_side)
    log.info("loaded %s from %s; warm-up inference %.1f ms; frames up to %.1f MiB", server.metadata["policy"],
             policy_dir, server.warmup(), server.max_frame_bytes / 2**20)
    options = {"token": args.token, "allow_origins": tuple(args.allow_origin)}
    asyncio.run(_serve_until_signal(server, args.host, args.port, options))
    log.info("server stopped")
    return 0


async def _serve_until_signal(server: PolicyServer, host: str, port: int, options: dict) -> None:
    loop = asyncio.get_running_loop()
    stop = loop.create_future()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
    await server.serve_forever(host, port, stop, ready=lambda p: print(f"ready ws://{host}:{p}", flush=True),
                               **options)
