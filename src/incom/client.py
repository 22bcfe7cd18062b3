"""A small synchronous client for ``incom serve``: ``PolicyClient(host, port).infer(obs)``."""

from __future__ import annotations

import os
from typing import Self

import numpy as np
from websockets.sync.client import connect

from incom.serve.wire import TOKEN_ENV, packb, unpackb


class PolicyError(ValueError):
    """The server rejected a request (its message names the problem); the connection stays usable."""


class PolicyClient:
    """One connection = one action history on the server. Not thread-safe: use one client per thread.

    ``token``: the server's shared secret, sent as ``Authorization: Bearer <token>`` (default
    ``$INCOM_SERVE_TOKEN``; none when unset).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, *, timeout: float = 30.0,
                 token: str | None = None):
        token = token or os.environ.get(TOKEN_ENV)
        headers = {"Authorization": f"Bearer {token}"} if token else None
        # __enter__ gives the connection itself (websockets >= 16 warns when connect() is used bare).
        self._ws = connect(f"ws://{host}:{port}", max_size=None, compression=None, open_timeout=timeout,
                           additional_headers=headers).__enter__()
        self.timeout = timeout
        self.metadata: dict = unpackb(self._ws.recv(timeout))
        if self.metadata.get("type") != "metadata":
            raise RuntimeError(f"expected metadata from ws://{host}:{port}, got {sorted(self.metadata)}")

    def _call(self, msg: dict) -> dict:
        self._ws.send(packb(msg))
        reply = unpackb(self._ws.recv(self.timeout))
        if "error" in reply:
            raise PolicyError(reply["error"])
        return reply

    def infer(self, obs: dict, executed_actions: np.ndarray | None = None) -> dict:
        """obs (no batch dim) -> ``{"actions": (Tp, A), "server_timing": {...}}``.

        ``executed_actions (k, A)``: what the robot executed since the previous request; the server appends
        them to this connection's history before predicting.
        """
        msg = dict(obs)
        if executed_actions is not None:
            msg["executed_actions"] = np.asarray(executed_actions, dtype=np.float32)
        return self._call(msg)

    def reset(self) -> None:
        """Clear this connection's action history (new episode)."""
        self._call({"reset": True})

    def send_raw(self, frame: bytes | str) -> dict:
        """Send an arbitrary frame and return the decoded reply as is (debugging and tests)."""
        self._ws.send(frame)
        return unpackb(self._ws.recv(self.timeout))

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
