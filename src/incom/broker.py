"""Execute action chunks at the robot's control rate and fetch the next chunk early enough to hide latency.

Rule: with ``r`` actions of the current chunk left, a request for the next chunk is sent as soon as
``r <= ceil(latency * control_hz) + margin``, where ``latency`` is a running estimate (EMA of measured round
trips as seen at control ticks, seeded by ``latency_s``). The new chunk was computed from the observation at
request time, so when it arrives the ``k`` actions executed since then are skipped (chunk[k:] starts now). If
the current chunk runs out before the reply, the broker blocks (a counted stall). Requests carry the actions
executed since the previous request, for the server's history.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

RequestFn = Callable[[dict, np.ndarray], np.ndarray]  # (obs, executed_actions (k, A)) -> chunk (Tp, A)


class ActionChunkBroker:
    """Call ``step(obs)`` once per control tick; it returns the action to execute now.

    ``clock`` and ``submit`` are injectable so the timing logic can be tested with a fake clock;
    ``submit(fn, *args) -> Future`` defaults to a one-worker thread pool.
    """

    def __init__(self, request: RequestFn, action_dim: int, *, control_hz: float, latency_s: float = 0.05,
                 margin_steps: int = 1, ema: float = 0.3, clock: Callable[[], float] = time.monotonic,
                 submit: Callable[..., Future] | None = None):
        if control_hz <= 0:
            raise ValueError(f"control_hz must be > 0, got {control_hz}")
        self.request, self.action_dim, self.control_hz = request, action_dim, control_hz
        self.latency_s, self.margin_steps, self.ema, self.clock = latency_s, margin_steps, ema, clock
        self._pool = None if submit is not None else ThreadPoolExecutor(1, thread_name_prefix="broker")
        self._submit = submit or self._pool.submit
        self.stalls = 0
        self.reset()

    def reset(self) -> None:
        """New episode: drop the chunk in hand and any pending request."""
        self._chunk: np.ndarray | None = None
        self._idx = 0
        self._pending: Future | None = None
        self._sent_at = 0.0
        self._steps_since_request = 0
        self._executed: list[np.ndarray] = []

    @property
    def lead_steps(self) -> int:
        """Request the next chunk when this many (or fewer) actions of the current one are left."""
        return math.ceil(self.latency_s * self.control_hz - 1e-6) + self.margin_steps  # 1e-6: float round-off

    @property
    def remaining(self) -> int:
        return 0 if self._chunk is None else len(self._chunk) - self._idx

    def _send(self, obs: dict) -> None:
        executed = np.asarray(self._executed, dtype=np.float32).reshape(-1, self.action_dim)
        self._executed = []
        self._sent_at = self.clock()
        self._steps_since_request = 0
        self._pending = self._submit(self.request, obs, executed)

    def _receive(self) -> None:
        """Swap in the pending chunk (blocking if needed), skipping what was executed since the request."""
        chunk = np.asarray(self._pending.result(), dtype=np.float32)
        if chunk.ndim != 2 or chunk.shape[1] != self.action_dim or len(chunk) == 0:
            raise ValueError(f"policy returned a chunk of shape {chunk.shape}, "
                             f"expected (Tp, {self.action_dim})")
        rtt = self.clock() - self._sent_at
        self.latency_s = (1 - self.ema) * self.latency_s + self.ema * rtt
        self._pending = None
        self._chunk = chunk
        self._idx = min(self._steps_since_request, len(chunk) - 1)

    def step(self, obs: dict) -> np.ndarray:
        if self._chunk is None and self._pending is None:
            self._send(obs)  # first tick of an episode: nothing to execute yet, so wait for the chunk
        if self._pending is not None and self._pending.done():
            self._receive()
        if self._pending is None and self.remaining <= self.lead_steps:
            self._send(obs)
        if self.remaining == 0:
            if self._chunk is not None:
                self.stalls += 1
            self._receive()
        action = self._chunk[self._idx]
        self._idx += 1
        self._steps_since_request += 1
        self._executed.append(action)
        return action

    def run(self, get_obs: Callable[[], dict], send_action: Callable[[np.ndarray], None], n_steps: int,
            sleep: Callable[[float], None] = time.sleep, stop: Callable[[], bool] = lambda: False) -> int:
        """Drive the robot for up to ``n_steps`` ticks at ``control_hz`` (absolute deadlines, so jitter does
        not add up), ending early once ``stop()`` is true; returns the ticks run."""
        period, t_next = 1.0 / self.control_hz, self.clock()
        for step in range(n_steps):
            if stop():
                return step
            send_action(self.step(get_obs()))
            t_next += period
            delay = t_next - self.clock()
            if delay > 0:
                sleep(delay)
            else:
                t_next = self.clock()  # fell behind: restart the schedule instead of bursting
        return n_steps

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
