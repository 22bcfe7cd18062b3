"""A ring buffer of the last H executed actions, shared by the policy server and the eval loop."""

from __future__ import annotations

import numpy as np


class ActionHistory:
    """The last ``H`` actions of dimension ``A``, oldest first.

    Before H actions exist the front is zero-padded with ``history_mask`` False (the episode-start convention
    the dataset windows use: padding is zeros, masked out).
    """

    def __init__(self, history: int, action_dim: int):
        if history < 0 or action_dim < 1:
            raise ValueError("ActionHistory needs history >= 0 and action_dim >= 1, "
                             f"got {history}, {action_dim}")
        self.history, self.action_dim = history, action_dim
        self._buf = np.zeros((history, action_dim), dtype=np.float32)
        self._count = 0

    def __len__(self) -> int:
        return min(self._count, self.history)

    def reset(self) -> None:
        self._buf[:] = 0
        self._count = 0

    def extend(self, actions) -> None:
        """Append ``(k, A)`` (or one ``(A,)``) executed actions; raises ValueError on bad shape or NaN."""
        a = np.asarray(actions, dtype=np.float32)
        a = a[None] if a.ndim == 1 else a
        if a.ndim != 2 or a.shape[1] != self.action_dim:
            raise ValueError(f"executed actions have shape {a.shape}, expected (k, {self.action_dim})")
        if not np.isfinite(a).all():
            raise ValueError("executed actions contain NaN or Inf")
        if self.history == 0 or len(a) == 0:
            self._count += len(a)
            return
        a = a[-self.history:]
        self._buf = np.concatenate([self._buf[len(a):], a])
        self._count += len(a)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(action_history (H, A) float32, history_mask (H,) bool)`` copies."""
        mask = np.zeros(self.history, dtype=bool)
        mask[self.history - len(self):] = True
        return self._buf.copy(), mask
