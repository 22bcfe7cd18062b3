"""Normalisation statistics (action min/max, proprio mean/std), streamed per episode, and their JSON files."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from incom.normalize import STAT_KEYS


def check_finite(values: np.ndarray, name: str, where: str, first_step: int = 0) -> None:
    """ValueError naming ``where``, the field and its first bad step (rows are steps ``first_step``, ...):
    NaN in demos would otherwise surface later as stats (or a loss) containing NaN, with no file named."""
    bad = ~np.isfinite(np.asarray(values, np.float64).reshape(len(values), -1)).all(axis=1)
    if bad.any():
        step = first_step + int(np.argmax(bad))
        raise ValueError(f"{where}: {name} contains NaN or Inf (first at step {step})")


class RunningStats:
    """Streaming min/max of actions and mean/std of proprio (float64 sums, one episode at a time)."""

    def __init__(self):
        self.low = self.high = None
        self.n, self.sum, self.sumsq = 0, None, None

    def update(self, actions: np.ndarray, proprio: np.ndarray) -> None:
        actions, proprio = np.asarray(actions, np.float64), np.asarray(proprio, np.float64)
        lo, hi = actions.min(0), actions.max(0)
        self.low = lo if self.low is None else np.minimum(self.low, lo)
        self.high = hi if self.high is None else np.maximum(self.high, hi)
        s, sq = proprio.sum(0), (proprio ** 2).sum(0)
        self.sum = s if self.sum is None else self.sum + s
        self.sumsq = sq if self.sumsq is None else self.sumsq + sq
        self.n += len(proprio)

    def result(self) -> dict[str, np.ndarray]:
        if self.n == 0:
            raise ValueError("no data seen: cannot compute normalisation stats from zero episodes")
        mean = self.sum / self.n
        var = np.maximum(self.sumsq / self.n - mean ** 2, 0.0)
        return {"action_low": self.low.astype(np.float32), "action_high": self.high.astype(np.float32),
                "proprio_mean": mean.astype(np.float32), "proprio_std": np.sqrt(var).astype(np.float32)}


def save_stats(stats: dict, path: str | Path) -> None:
    """Write the four stat arrays as JSON lists (atomic replace, so a crash never leaves half a file)."""
    path = Path(path)
    missing = [k for k in STAT_KEYS if k not in stats]
    if missing:
        raise ValueError(f"stats are missing {missing}")
    payload = {k: np.asarray(stats[k], dtype=np.float64).tolist() for k in STAT_KEYS}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(payload, f, indent=1)
    os.replace(tmp, path)


def load_stats(path: str | Path) -> dict[str, np.ndarray]:
    """Read stats written by ``save_stats``; ValueError naming the file for a bad or incomplete one."""
    try:
        payload = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read normalisation stats ({e})") from e
    missing = [k for k in STAT_KEYS if k not in payload]
    if missing:
        raise ValueError(f"{path}: normalisation stats are missing {missing}")
    return {k: np.asarray(payload[k], dtype=np.float32) for k in STAT_KEYS}
