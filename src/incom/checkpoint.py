"""Training checkpoints: atomic ``RUN/checkpoints/step_{step:07d}/`` dirs, keep-last-k, RNG state capture.

A checkpoint dir holds ``policy/`` (a ``Policy.save`` dir: the weights to evaluate, EMA ones when EMA is on)
and ``trainer_state.pt`` (optimiser, scheduler, EMA, RNG, data position). ``RUN/checkpoints/last`` is a text
file naming the newest complete checkpoint; it is rewritten (write, then rename) only after that dir exists.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch

from incom.policies.base import CONFIG_FILE

CKPT_DIR, LAST_FILE, POLICY_DIR, STATE_FILE = "checkpoints", "last", "policy", "trainer_state.pt"
_STEP_RE = re.compile(r"^step_(\d{7,})$")


def checkpoint_name(step: int) -> str:
    return f"step_{step:07d}"


def rng_state() -> dict:
    """Python, numpy, torch CPU (and CUDA, when present) generator states."""
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _fsync_tree(root: Path) -> None:
    # Data must be on disk before the rename makes the checkpoint visible, or a crash leaves a torn one.
    for path in sorted(root.rglob("*")):
        if path.is_file():
            with open(path, "rb") as f:
                os.fsync(f.fileno())


def _write_text_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(run_dir: str | os.PathLike, step: int, policy, trainer_state: dict, keep: int = 3) -> Path:
    """Write ``step_{step}`` atomically (temp dir, then rename), point ``last`` at it, keep the newest ``keep``."""
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    root = Path(run_dir) / CKPT_DIR
    root.mkdir(parents=True, exist_ok=True)
    final = root / checkpoint_name(step)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=root))
    try:
        policy.save(tmp / POLICY_DIR)
        torch.save(trainer_state, tmp / STATE_FILE)
        _fsync_tree(tmp)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _write_text_atomic(root / LAST_FILE, final.name + "\n")
    for old in list_checkpoints(run_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def list_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """Complete checkpoint dirs, oldest first (temp dirs of an interrupted write are ignored)."""
    root = Path(run_dir) / CKPT_DIR
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir() if (m := _STEP_RE.match(p.name)) and p.is_dir()
             and (p / STATE_FILE).is_file() and (p / POLICY_DIR / CONFIG_FILE).is_file()]
    return [p for _, p in sorted(found)]


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The checkpoint ``last`` names, or the newest complete one if ``last`` is missing or stale."""
    root = Path(run_dir) / CKPT_DIR
    last = root / LAST_FILE
    if last.is_file():
        named = root / last.read_text().strip()
        if (named / STATE_FILE).is_file() and (named / POLICY_DIR / CONFIG_FILE).is_file():
            return named
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


def latest_policy_dir(run_or_policy_dir: str | os.PathLike) -> Path:
    """A loadable ``Policy.save`` dir from a policy dir, a checkpoint dir or a run dir (newest checkpoint)."""
    path = Path(run_or_policy_dir)
    if (path / CONFIG_FILE).is_file():
        return path
    if (path / POLICY_DIR / CONFIG_FILE).is_file():
        return path / POLICY_DIR
    ckpt = latest_checkpoint(path)
    if ckpt is None:
        raise ValueError(f"{path} is neither a saved policy, a checkpoint nor a run dir with checkpoints")
    return ckpt / POLICY_DIR


def load_trainer_state(checkpoint_dir: str | os.PathLike) -> dict:
    path = Path(checkpoint_dir) / STATE_FILE
    try:
        # Our own file holds RNG states (numpy arrays, tuples), so the full unpickler is needed.
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch.load raises several types for truncated files
        raise ValueError(f"cannot read trainer state {path}: {e}") from e


__all__ = ["checkpoint_name", "latest_checkpoint", "latest_policy_dir", "list_checkpoints",
           "load_trainer_state", "rng_state", "save_checkpoint", "set_rng_state"]
