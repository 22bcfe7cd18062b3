"""Training checkpoints: atomic ``RUN/checkpoints/step_{step:07d}/`` dirs, keep-last-k, RNG state capture.

A checkpoint dir holds ``policy/`` (a ``Policy.save`` dir: the weights to evaluate, EMA ones when EMA is on),
``trainer_state.safetensors`` (optimiser, scheduler, EMA, RNG, data position; tensors as safetensors, the rest
as JSON in its metadata, so loading runs no pickle code) and ``manifest.json`` (each file's size and sha256,
written last). ``RUN/checkpoints/last`` is a text file naming the newest complete checkpoint; it is rewritten
(write, then rename) only after that dir exists. Readers take the newest checkpoint that verifies and log each
one they skip; an explicitly named checkpoint that fails is an error. Dirs are renamed out of the ``step_*``
names before deletion, and each save (and ``incom train`` at start) clears what killed writes and prunes left.
A policy config in a format this incom cannot load with its meaning (``incom.config.read_saved``; when to bump
``CONFIG_FORMAT``: beside it) is a ConfigFormatError naming its file, never a fallback to an older checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import re
import shutil
import tempfile
import uuid
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from incom.config import ConfigFormatError, read_saved
from incom.policies.base import CONFIG_FILE, WEIGHTS_FILE, policy_class, read_policy_meta

CKPT_DIR, LAST_FILE, POLICY_DIR, MANIFEST_FILE = "checkpoints", "last", "policy", "manifest.json"
STATE_FILE, LEGACY_STATE_FILE = "trainer_state.safetensors", "trainer_state.pt"
_STEP_RE = re.compile(r"^step_(\d{7,})$")
# Temp dirs of a write or delete that a kill interrupted, and the temp file of a ``last`` rewrite.
_LEFTOVER_RE = re.compile(r"^\.(step_\d{7,}\.(tmp|del)-.+|last\..+)$")
_STATE_KEY = "incom_trainer_state"
_TAGS = frozenset({"__tensor__", "__ndarray__", "__tuple__", "__items__"})
# A legacy state's numpy RNG array needs these reconstructors; they build arrays, never call arbitrary code.
_NUMPY_GLOBALS = [np._core.multiarray._reconstruct, np.ndarray, np.dtype, np.dtypes.UInt32DType]
log = logging.getLogger("incom.checkpoint")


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


# --- trainer state without pickle ------------------------------------------------------------------------
def _stash(tensors: dict, tensor: torch.Tensor) -> str:
    key = str(len(tensors))
    tensors[key] = tensor.detach().cpu().contiguous()
    return key


def _encode(obj, tensors: dict):
    """A JSON tree for ``obj``: tensors and arrays move to ``tensors`` and leave a tag, as do tuples and dicts
    with non-string keys (optimiser state), so decoding gives back the types ``load_state_dict`` wants."""
    if isinstance(obj, torch.Tensor):
        return {"__tensor__": _stash(tensors, obj)}
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": _stash(tensors, torch.from_numpy(np.ascontiguousarray(obj)))}
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(v, tensors) for v in obj]}
    if isinstance(obj, list):
        return [_encode(v, tensors) for v in obj]
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj) and not _TAGS & obj.keys():
            return {k: _encode(v, tensors) for k, v in obj.items()}
        return {"__items__": [[_encode(k, tensors), _encode(v, tensors)] for k, v in obj.items()]}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise ValueError(f"trainer state holds a {type(obj).__name__}, which has no pickle-free form")


def _decode(obj, tensors: dict):
    if isinstance(obj, list):
        return [_decode(v, tensors) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "__tensor__" in obj:
        return tensors[obj["__tensor__"]]
    if "__ndarray__" in obj:
        return tensors[obj["__ndarray__"]].numpy()
    if "__tuple__" in obj:
        return tuple(_decode(v, tensors) for v in obj["__tuple__"])
    if "__items__" in obj:
        return {_decode(k, tensors): _decode(v, tensors) for k, v in obj["__items__"]}
    return {k: _decode(v, tensors) for k, v in obj.items()}


def save_trainer_state(state: dict, path: str | os.PathLike) -> None:
    tensors: dict[str, torch.Tensor] = {}
    tree = _encode(state, tensors)
    save_file(tensors, str(path), metadata={_STATE_KEY: json.dumps(tree)})


def _state_file(checkpoint_dir: Path) -> Path:
    path = checkpoint_dir / STATE_FILE
    return path if path.is_file() else checkpoint_dir / LEGACY_STATE_FILE


def _load_legacy_state(path: Path) -> dict:
    try:
        with torch.serialization.safe_globals(_NUMPY_GLOBALS):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch.load raises several types for truncated files and refused globals
        reason = str(e).split("WeightsUnpickler error: ")[-1].splitlines()[0]
        raise ValueError(f"cannot read trainer state {path} with torch.load(weights_only=True): "
                         f"{reason}") from e


def load_trainer_state(checkpoint_dir: str | os.PathLike) -> dict:
    """The state ``save_trainer_state`` wrote; an older ``trainer_state.pt`` is read without pickle code."""
    path = _state_file(Path(checkpoint_dir))
    if path.name == LEGACY_STATE_FILE:
        return _load_legacy_state(path)
    try:
        with safe_open(str(path), "pt") as f:
            tree = json.loads(f.metadata()[_STATE_KEY])
            tensors = {key: f.get_tensor(key) for key in f.keys()}  # noqa: SIM118 (safe_open is not iterable)
        return _decode(tree, tensors)
    except Exception as e:  # safetensors, json and a malformed tree raise several types
        raise ValueError(f"cannot read trainer state {path}: {e!r}") from e


# --- verification ----------------------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _write_manifest(checkpoint_dir: Path) -> None:
    files = {p.relative_to(checkpoint_dir).as_posix(): {"size": p.stat().st_size, "sha256": _sha256(p)}
             for p in sorted(checkpoint_dir.rglob("*")) if p.is_file()}
    (checkpoint_dir / MANIFEST_FILE).write_text(json.dumps({"files": files}, indent=1))


def _read_manifest(checkpoint_dir: Path) -> dict[str, tuple[int, str]] | None:
    path = checkpoint_dir / MANIFEST_FILE
    if not path.is_file():
        return None
    try:
        files = json.loads(path.read_text())["files"]
        return {str(rel): (int(entry["size"]), str(entry["sha256"])) for rel, entry in files.items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"corrupt checkpoint manifest {path}: {e!r}") from e


def _check_file(path: Path, size: int, sha256: str) -> None:
    if not path.is_file():
        raise ValueError(f"{path} is missing (the checkpoint manifest lists it)")
    if path.stat().st_size != size:
        raise ValueError(f"{path} has {path.stat().st_size} bytes, the checkpoint manifest says {size}")
    if _sha256(path) != sha256:
        raise ValueError(f"{path} does not match its sha256 in the checkpoint manifest")


def _check_header(path: Path) -> None:
    try:
        with safe_open(str(path), "pt"):
            pass
    except Exception as e:  # safetensors raises several types for truncated/corrupt files
        raise ValueError(f"cannot read weights {path}: {e}") from e


def _check_format(policy_dir: Path) -> None:
    """A ConfigFormatError naming ``policy_dir``'s config file when its format cannot be loaded as meant."""
    meta = read_policy_meta(policy_dir)
    read_saved(policy_class(meta["policy"]).config_class, meta["config"], str(policy_dir / CONFIG_FILE))


def verify_checkpoint(checkpoint_dir: str | os.PathLike, policy_only: bool = False) -> None:
    """Raise ValueError naming the first bad file: one not matching its manifest size and sha256, or a policy
    config that does not parse or is in a format this incom cannot load (ConfigFormatError). ``policy_only``
    checks just ``policy/`` (all that serving needs). A checkpoint written before manifests is accepted
    unverified, after its config and weights header parse."""
    ckpt = Path(checkpoint_dir)
    files = _read_manifest(ckpt)
    if files is None:
        _check_header(ckpt / POLICY_DIR / WEIGHTS_FILE)
    for rel, (size, sha256) in (files or {}).items():
        if not policy_only or rel.startswith(f"{POLICY_DIR}/"):
            _check_file(ckpt / rel, size, sha256)
    _check_format(ckpt / POLICY_DIR)


def _verified_state(checkpoint_dir: Path) -> dict:
    verify_checkpoint(checkpoint_dir)
    return load_trainer_state(checkpoint_dir)


# --- writing, listing, cleaning --------------------------------------------------------------------------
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


def _trash(path: Path) -> Path:
    """Move ``path`` out of the ``step_*`` names: a kill while deleting leaves a dot dir, not a torn step."""
    trash = path.with_name(f".{path.name}.del-{uuid.uuid4().hex[:8]}")
    os.replace(path, trash)
    return trash


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def save_checkpoint(run_dir: str | os.PathLike, step: int, policy, trainer_state: dict,
                    keep: int = 3) -> Path:
    """Write ``step_{step}`` atomically (temp dir + rename), point ``last`` at it, keep ``keep`` newest."""
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    root = Path(run_dir) / CKPT_DIR
    root.mkdir(parents=True, exist_ok=True)
    final = root / checkpoint_name(step)
    tmp, old = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=root)), None
    try:
        policy.save(tmp / POLICY_DIR)
        save_trainer_state(trainer_state, tmp / STATE_FILE)
        _write_manifest(tmp)
        _fsync_tree(tmp)
        old = _trash(final) if final.exists() else None
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _write_text_atomic(root / LAST_FILE, final.name + "\n")
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    clean_checkpoints(run_dir, keep, protect=final)
    return final


def _is_complete(checkpoint_dir: Path) -> bool:
    policy = checkpoint_dir / POLICY_DIR
    return ((policy / CONFIG_FILE).is_file() and (policy / WEIGHTS_FILE).is_file()
            and _state_file(checkpoint_dir).is_file())


def list_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """Complete checkpoint dirs (every file present; not verified), oldest first; temp dirs are ignored."""
    root = Path(run_dir) / CKPT_DIR
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir()
             if (m := _STEP_RE.match(p.name)) and p.is_dir() and _is_complete(p)]
    return [p for _, p in sorted(found)]


def _last_named(root: Path) -> Path | None:
    last = root / LAST_FILE
    return root / last.read_text(errors="replace").strip() if last.is_file() else None


def clean_checkpoints(run_dir: str | os.PathLike, keep: int, protect: Path | None = None) -> None:
    """Delete leftover temp dirs, incomplete step dirs and all but the newest ``keep`` complete checkpoints;
    the one ``last`` names and ``protect`` (the one being resumed or just written) always stay."""
    if keep < 1:
        raise ValueError(f"--keep must be >= 1, got {keep}")
    root = Path(run_dir) / CKPT_DIR
    if not root.is_dir():
        return
    kept = {*list_checkpoints(run_dir)[-keep:], _last_named(root), protect}
    for path in root.iterdir():
        if _LEFTOVER_RE.match(path.name):
            _remove(path)
        elif _STEP_RE.match(path.name) and path not in kept:
            _remove(_trash(path))


# --- choosing a checkpoint -------------------------------------------------------------------------------
def _candidates(run_dir: str | os.PathLike) -> list[Path]:
    """The complete checkpoint ``last`` names first (a kill between a rename and ``last`` leaves it one
    behind, a correct resume point), then the other complete ones, newest first."""
    found = list_checkpoints(run_dir)[::-1]
    named = _last_named(Path(run_dir) / CKPT_DIR)
    return ([named] if named in found else []) + [p for p in found if p != named]


def _first_good(run_dir: str | os.PathLike, check) -> tuple[Path, object] | None:
    """``(ckpt, check(ckpt))`` for the first candidate ``check`` accepts; each one it rejects is logged."""
    for ckpt in _candidates(run_dir):
        try:
            return ckpt, check(ckpt)
        except ConfigFormatError:
            raise  # the run's format, not one checkpoint's damage: an older checkpoint is no better
        except (ValueError, OSError) as e:  # OSError: a file went away while being read
            log.warning("skipping checkpoint %s: %s", ckpt, e)
    return None


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The checkpoint ``last`` names, else the newest complete one, skipping (logged) any failing checks."""
    found = _first_good(run_dir, verify_checkpoint)
    return found[0] if found else None


def resume_point(run_dir: str | os.PathLike) -> tuple[Path, dict] | None:
    """``(checkpoint, trainer state)`` of the newest checkpoint that verifies and whose state loads; None when
    there is no complete checkpoint, a ValueError when there are some but none of them is intact."""
    found = _first_good(run_dir, _verified_state)
    if found is None and list_checkpoints(run_dir):
        raise ValueError(f"no intact checkpoint in {Path(run_dir) / CKPT_DIR} (each one's fault is logged "
                         f"above); move the broken ones away or choose a new --out")
    return found


def _policy_in_checkpoint(path: Path) -> bool:
    return path.name == POLICY_DIR and bool(_STEP_RE.match(path.parent.name))


def latest_policy_dir(run_or_policy_dir: str | os.PathLike) -> Path:
    """A loadable ``Policy.save`` dir from a policy dir, a checkpoint dir or a run dir (its newest checkpoint
    whose ``policy/`` verifies); a named checkpoint or policy in one that fails is a ValueError, with no
    fallback."""
    path = Path(run_or_policy_dir)
    if (path / CONFIG_FILE).is_file() or (path / WEIGHTS_FILE).is_file():
        if _policy_in_checkpoint(path):
            verify_checkpoint(path.parent, policy_only=True)
        else:
            _check_format(path)
        return path
    if _STEP_RE.match(path.name) or (path / POLICY_DIR).is_dir():
        verify_checkpoint(path, policy_only=True)
        return path / POLICY_DIR
    found = _first_good(path, lambda ckpt: verify_checkpoint(ckpt, policy_only=True))
    if found is not None:
        return found[0] / POLICY_DIR
    if list_checkpoints(path):
        raise ValueError(f"no checkpoint in {path / CKPT_DIR} has an intact policy "
                         "(each one's fault is logged)")
    raise ValueError(f"{path} is neither a saved policy, a checkpoint nor a run dir with checkpoints")


__all__ = ["checkpoint_name", "clean_checkpoints", "latest_checkpoint", "latest_policy_dir",
           "list_checkpoints", "load_trainer_state", "resume_point", "rng_state", "save_checkpoint",
           "save_trainer_state", "set_rng_state", "verify_checkpoint"]
