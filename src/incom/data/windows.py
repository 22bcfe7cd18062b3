"""Pure index/window logic for episodic action data: (episode, step) flat index and padded, masked windows.

An episode with T actions has T+1 observations; sample (e, t) for t in 0..T-1 pairs observation t with the
history actions t-H..t-1 and the target actions t..t+Tp-1.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

PAD_MODES = ("last", "zero")


class EpisodeIndex:
    """Maps a flat sample index to (episode, step) over episodes with the given action counts."""

    def __init__(self, lengths: Sequence[int]):
        self.lengths = np.asarray(lengths, dtype=np.int64).reshape(-1)
        if (self.lengths < 1).any():
            bad = np.nonzero(self.lengths < 1)[0].tolist()
            raise ValueError(f"episodes {bad} have no actions; every episode needs at least 1 step")
        self.starts = np.concatenate([[0], np.cumsum(self.lengths)])

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """Flat index (negative counts from the end) -> (episode, step)."""
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"sample index {index} out of range for {n} samples")
        index %= n
        episode = int(np.searchsorted(self.starts, index, side="right") - 1)
        return episode, int(index - self.starts[episode])


def window_bounds(t: int, length: int, history: int, horizon: int) -> tuple[int, int]:
    """The rows [lo, hi) of an episode's (length, A) actions that the window at step t touches."""
    if not 0 <= t < length:
        raise ValueError(f"step {t} out of range for an episode with {length} actions")
    return max(0, t - history), min(length, t + horizon)


def split_window(chunk: np.ndarray, t: int, length: int, history: int, horizon: int, *,
                 pad: str = "last") -> dict[str, np.ndarray]:
    """Rows ``window_bounds(t, ...)`` of the actions -> history (H, A) + mask and target (Tp, A) + mask.

    History before the episode start is zero with mask False; targets past the end repeat the last
    action (pad="last", Diffusion-Policy style, keeps the absolute gripper command) or are zero
    (pad="zero"), mask False.
    """
    if pad not in PAD_MODES:
        raise ValueError(f"pad must be one of {PAD_MODES}, got {pad!r}")
    lo, hi = window_bounds(t, length, history, horizon)
    if chunk.ndim != 2 or chunk.shape[0] != hi - lo:
        raise ValueError(f"action chunk has shape {chunk.shape}, expected ({hi - lo}, A) rows {lo}:{hi}")
    A = chunk.shape[1]
    past, future = chunk[: t - lo], chunk[t - lo:]
    hist = np.zeros((history, A), dtype=np.float32)
    hist_mask = np.zeros(history, dtype=bool)
    if len(past):
        hist[history - len(past):] = past
        hist_mask[history - len(past):] = True
    fill = future[-1] if pad == "last" else np.zeros(A, dtype=np.float32)
    act = np.broadcast_to(fill, (horizon, A)).astype(np.float32)
    act[: len(future)] = future
    act_mask = np.arange(horizon) < len(future)
    return {"action_history": hist, "history_mask": hist_mask, "actions": act, "action_mask": act_mask}


def split_item(item) -> tuple[int, int | None]:
    """A dataset item key -> (sample index, epoch): ``index`` alone, or ``(index, epoch)`` for a sample whose
    point subset is drawn afresh each epoch (``ResumableBatchSampler(epochs=True)``)."""
    if isinstance(item, (tuple, list)):
        index, epoch = item
        return int(index), int(epoch)
    return int(item), None
