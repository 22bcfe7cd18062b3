"""ManiSkill3 / MS-HAB ``RecordEpisode`` h5 demos -> samples in the batch schema, streamed from disk.

File layout read (one ``<name>.h5`` + optional ``<name>.json`` sidecar, as ``RecordEpisode`` writes)::

    traj_<k>/actions                                 (T, A) float
    traj_<k>/obs/agent/{qpos, qvel}                  (T+1, D)
    traj_<k>/obs/extra/<key>                         (T+1, ...)   privileged keys are never read
    traj_<k>/obs/sensor_data/<cam>/rgb               (T+1, H, W, 3) uint8
    traj_<k>/obs/sensor_data/<cam>/depth             (T+1, H, W, 1) int16/uint16 mm (or float metres)
    traj_<k>/obs/sensor_param/<cam>/{intrinsic_cv (T+1, 3, 3), extrinsic_cv (T+1, 3, 4)}
    traj_<k>/env_states/articulations/fetch          (T+1, 13+2D) optional: its [:7] is the robot root pose
    traj_<k>/success (T,) optional; rewards, other env_states, ... ignored
    <name>.json: {"episodes": [{"episode_id": k, "elapsed_steps": T, "success": bool, ...}, ...]}
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from incom.batch import TARGET_PREFIX, SamplePlanner
from incom.data.obs import DEFAULT_CAMERAS, convert_obs, is_privileged, resample_points, subset_generator
from incom.data.stats import RunningStats, check_finite, load_stats, save_stats
from incom.data.windows import PAD_MODES, EpisodeIndex, split_item, split_window, window_bounds
from incom.geometry import PointSampling

# RecordEpisode's robot state row: root p, q, vel, ang vel, qpos, qvel
ROOT_STATE = "env_states/articulations/fetch"
# ManiSkill's ReplicaCAD scene builder (used by MS-HAB) sets Fetch's root here; MS-HAB data omit env_states.
REPLICACAD_FETCH_ROOT = (-1.0, 0.0, 0.02, 1.0, 0.0, 0.0, 0.0)
MAX_OPEN_FILES = 128  # per process; least recently opened is closed first
# h5py raises these for truncated/corrupt files and missing members.
_H5_ERRORS = (OSError, RuntimeError, KeyError, TypeError)


@dataclass(frozen=True)
class _Episode:
    file: int  # index into ``ManiSkillH5Dataset.files``
    key: str  # "traj_<k>"
    length: int  # number of actions T


def find_h5_files(paths: Sequence[str | Path]) -> list[Path]:
    """Files and folders (searched recursively, hidden names skipped) -> a sorted list of ``.h5`` files."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():  # hidden names are skipped: incom collect writes ".tmp_*" files until they're complete
            found = sorted(f for f in p.rglob("*.h5")
                           if not any(s.startswith(".") for s in f.relative_to(p).parts))
            if not found:
                raise ValueError(_no_h5_message(p))
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise ValueError(f"{p}: no such file or folder")
    return files


def _no_h5_message(folder: Path) -> str:
    """Why a folder holds no demos (make_dataset sends a LeRobot folder here if meta/info.json is absent)."""
    if any(folder.glob("data/chunk-*/*.parquet")) or any(folder.glob("videos/*/chunk-*/*.mp4")):
        return (f"{folder}: no meta/info.json, though its data/ or videos/ look like a LeRobot v3 dataset "
                "(copy its meta/ folder too)")
    return f"{folder}: folder contains no .h5 files (nor meta/info.json of a LeRobot v3 dataset)"


def _read_sidecar(path: Path) -> tuple[dict[str, dict] | None, str]:
    """(``traj_<k>`` -> its JSON episode entry, env id); (None, "") when the sidecar is absent."""
    side = path.with_suffix(".json")
    if not side.exists():
        return None, ""
    try:
        data = json.loads(side.read_text())
        env_id = str((data.get("env_info") or {}).get("env_id", ""))
        return {f"traj_{ep['episode_id']}": ep for ep in data["episodes"]}, env_id
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{side}: not a ManiSkill trajectory sidecar ({type(e).__name__}: {e})") from e


def _traj_keys(h5: h5py.File, path: Path) -> list[str]:
    keys = [k for k in h5 if k.startswith("traj_") and k[5:].isdigit()]
    if not keys:
        raise ValueError(f"{path}: no traj_<k> groups, not a ManiSkill trajectory file "
                         f"(top-level keys: {sorted(h5.keys())[:10]})")
    return sorted(keys, key=lambda k: int(k[5:]))


def _extra_paths(group: h5py.Group | None, prefix: str = "") -> list[tuple[str, int]]:
    """Non-privileged datasets under obs/extra as (relative path, per-step size), in sorted order."""
    if group is None:
        return []
    out = []
    for key in sorted(group.keys()):
        if is_privileged(key):
            continue
        item = group[key]
        if isinstance(item, h5py.Group):
            out += _extra_paths(item, f"{prefix}{key}/")
        else:
            out.append((f"{prefix}{key}", int(np.prod(item.shape[1:], dtype=np.int64))))
    return out


def _dataset(g: h5py.Group, name: str, where: str) -> h5py.Dataset:
    item = g.get(name)
    if not isinstance(item, h5py.Dataset):
        raise ValueError(f"{where}: missing dataset {name!r}")  # noqa: TRY004 - a file-layout error
    return item


class _BlockCache:
    """LRU of decoded row blocks of compressed datasets, so one chunk is inflated once for all its rows."""

    def __init__(self, max_bytes: int):
        self.max_bytes, self.nbytes = max_bytes, 0
        self.blocks: OrderedDict[tuple, np.ndarray] = OrderedDict()

    def row(self, key: tuple, d: h5py.Dataset, rows: int, t: int) -> np.ndarray:
        if rows <= 1 or self.max_bytes <= 0:
            return d[t]
        b = t // rows
        block = self.blocks.get((key, b))
        if block is None:
            block = d[b * rows:(b + 1) * rows]
            self.blocks[(key, b)] = block
            self.nbytes += block.nbytes
            while self.nbytes > self.max_bytes and len(self.blocks) > 1:
                self.nbytes -= self.blocks.popitem(last=False)[1].nbytes
        else:
            self.blocks.move_to_end((key, b))
        return block[t - b * rows]


class ManiSkillH5Dataset(Dataset):
    """Samples (episode e, step t): observation t, history actions t-H..t-1, target actions t..t+Tp-1.

    History before the episode start is zero with ``history_mask`` False; targets past the end repeat the last
    action (``pad="last"``) with ``action_mask`` False. Episodes shorter than ``min_episode_length`` actions
    raise (default 1: shorter-than-window episodes are padded, since the masks make that exact). The index
    comes from group shapes and the JSON sidecar only; h5 handles are opened lazily per process (fork-safe
    workers). The robot root pose (for cam_to_base) comes from the recorded env_states, else
    ``default_root_pose`` ((7,) p+wxyz), else REPLICACAD_FETCH_ROOT for MS-HAB env ids (``*Subtask*``,
    ``SequentialTask``), else identity. ``success_only`` keeps episodes whose sidecar ``success`` (else last
    h5 ``success`` value) is true. Point subsets are deterministic per (seed, index), or per (seed, index,
    epoch) for an ``(index, epoch)`` item (redrawn from the cached sample's depth). ``cache_mb`` bounds each
    process's cache of decoded gzip chunk blocks (RecordEpisode's images are gzip chunks of ~26 frames; a
    block serves its neighbours). The 2 GiB default holds ~80 decoded 128² two-camera demos: random sampling
    then inflates each chunk once (``benchmarks/cache_speed.py`` on 30 demos: 2.4 ms/sample warm vs 31 ms with
    256 MB, 19 ms with no cache). ``sample_cache_mb`` bounds each process's cache of finished samples
    (decoded, fused into a point cloud): a sample is a pure function of its index, so later epochs skip
    decoding and fusion; 0 turns it off. ``sample_plan`` (a ``BatchSpec.sample_plan``): each sample also
    carries the policy's index plan of its points, made once and cached with it (per epoch when its points
    are redrawn); batch such samples with ``sample_plan.collate``. ``targets``: privileged ``obs/extra`` keys
    (e.g. ``goal_pos_wrt_base``) each sample also carries, flattened, as ``target/<key>`` (training targets,
    never in the proprio); every episode must record them.
    """

    def __init__(self, paths: Sequence[str | Path], *, history: int = 8, horizon: int = 8,
                 n_points: int = 1024, cameras: Sequence[str] = DEFAULT_CAMERAS, seed: int = 0,
                 min_episode_length: int = 1,
                 success_only: bool = False, pad: str = "last", cache_mb: float = 2048,
                 sample_cache_mb: float = 1024, default_root_pose: Sequence[float] | None = None,
                 sampling: PointSampling | None = None, sample_plan: SamplePlanner | None = None,
                 targets: Sequence[str] = ()):
        if history < 0 or horizon < 1 or n_points < 1:
            raise ValueError(f"need history >= 0, horizon >= 1, n_points >= 1; "
                             f"got {history}, {horizon}, {n_points}")
        if pad not in PAD_MODES:
            raise ValueError(f"pad must be one of {PAD_MODES}, got {pad!r}")
        self.files = find_h5_files(paths)
        self.history, self.horizon, self.n_points = history, horizon, n_points
        self.cameras, self.seed, self.pad = tuple(cameras), seed, pad
        self.sampling, self.sample_plan = sampling or PointSampling(), sample_plan
        self.targets = tuple(targets)
        self.min_episode_length, self.success_only = max(1, min_episode_length), success_only
        self.default_root_pose = (None if default_root_pose is None
                                  else np.asarray(default_root_pose, np.float64))
        self.episodes: list[_Episode] = []
        self._file_roots: list[np.ndarray | None] = []  # root pose per file when env_states lack it
        self._layout: dict | None = None  # per-step shapes every episode must share
        for i, path in enumerate(self.files):
            self._scan_file(i, path)
        if not self.episodes:
            raise ValueError(f"no episodes in {[str(f) for f in self.files]}"
                             + (" (success_only=True kept none)" if success_only else ""))
        self.index = EpisodeIndex([ep.length for ep in self.episodes])
        self.cache_mb, self.sample_cache_mb = cache_mb, sample_cache_mb
        self._pid: int | None = None
        self._process_state()

    # ------------------------------------------------------------------ index
    def _scan_file(self, file_idx: int, path: Path) -> None:
        sidecar, env_id = _read_sidecar(path)
        mshab = "Subtask" in env_id or env_id.startswith("SequentialTask")
        self._file_roots.append(self.default_root_pose if self.default_root_pose is not None
                                else np.asarray(REPLICACAD_FETCH_ROOT) if mshab else None)
        try:
            h5 = h5py.File(path, "r")
        except _H5_ERRORS as e:
            raise ValueError(f"{path}: cannot open as HDF5, corrupt or truncated file ({e})") from e
        with h5:
            keys = _traj_keys(h5, path)
            if sidecar is not None:
                missing = sorted(set(sidecar) - set(keys))
                if missing:
                    raise ValueError(f"{path}: sidecar lists episodes missing from the h5 file: "
                                     f"{missing[:5]}")
            for key in keys:
                try:
                    length = self._scan_episode(h5[key], f"{path} {key}", (sidecar or {}).get(key))
                except _H5_ERRORS as e:
                    raise ValueError(f"{path} {key}: unreadable episode, corrupt or truncated file "
                                     f"({e})") from e
                if length is not None:
                    self.episodes.append(_Episode(file_idx, key, length))

    def _scan_episode(self, g: h5py.Group, where: str, meta: dict | None) -> int | None:
        """Validate one episode's layout from shapes only; its action count, or None if filtered out."""
        actions = _dataset(g, "actions", where)
        if actions.ndim != 2:
            raise ValueError(f"{where}: actions has shape {actions.shape}, expected (T, A)")
        T = actions.shape[0]
        if meta is not None and "elapsed_steps" in meta and int(meta["elapsed_steps"]) != T:
            raise ValueError(f"{where}: {T} actions but the sidecar says "
                             f"elapsed_steps={meta['elapsed_steps']} (truncated file?)")
        if T < self.min_episode_length:
            raise ValueError(f"{where}: episode has {T} actions, shorter than min_episode_length="
                             f"{self.min_episode_length}")
        obs = g.get("obs")
        if not isinstance(obs, h5py.Group):
            raise ValueError(  # noqa: TRY004 - a file-layout error
                f"{where}: missing group 'obs' (need obs_mode rgb+depth, got keys {sorted(g.keys())})")
        layout = {"action_dim": actions.shape[1]}
        steps = {}
        for name in ("agent/qpos", "agent/qvel"):
            d = _dataset(obs, name, f"{where} obs")
            steps[name] = d.shape[0]
            layout[name] = d.shape[1:]
        extra = obs.get("extra")
        layout["extra"] = tuple(_extra_paths(extra if isinstance(extra, h5py.Group) else None))
        for cam in self.cameras:
            for name, tail in ((f"sensor_data/{cam}/rgb", (3,)), (f"sensor_data/{cam}/depth", (1,)),
                               (f"sensor_param/{cam}/intrinsic_cv", None),
                               (f"sensor_param/{cam}/extrinsic_cv", None)):
                d = obs.get(name)
                if not isinstance(d, h5py.Dataset):
                    present = sorted(obs["sensor_data"].keys()) if "sensor_data" in obs else []
                    raise ValueError(f"{where}: missing obs/{name} (cameras present: {present})")  # noqa: TRY004
                if tail is not None and (d.ndim != 4 or d.shape[-1:] != tail):
                    raise ValueError(f"{where}: obs/{name} has shape {d.shape}, "
                                     f"expected (T+1, H, W, {tail[0]})")
                steps[name] = d.shape[0]
                layout[name] = d.shape[1:]
        extra = [(f"extra/{p}", obs["extra"][p].shape[0]) for p, _ in layout["extra"]]
        for name in self.targets:
            layout[f"target/{name}"] = self._target_shape(obs, name, where)
            extra.append((f"extra/{name}", obs["extra"][name].shape[0]))
        for name, n in list(steps.items()) + extra:
            if n != T + 1:
                raise ValueError(f"{where}: obs/{name} has {n} steps but there are {T} actions "
                                 f"(expected {T + 1} observations)")
        root = g.get(ROOT_STATE)
        if root is not None and (not isinstance(root, h5py.Dataset) or root.ndim != 2
                                 or root.shape[0] != T + 1 or root.shape[1] < 7):
            raise ValueError(f"{where}: {ROOT_STATE} has shape {getattr(root, 'shape', None)}, "
                             f"expected ({T + 1}, >=7)")
        self._check_layout(layout, where)
        if self.success_only and not self._succeeded(g, meta, where):
            return None
        return T

    @staticmethod
    def _target_shape(obs: h5py.Group, name: str, where: str) -> tuple:
        """The per-step shape of the training target ``obs/extra/<name>``; a named error when it is absent."""
        extra = obs.get("extra")
        item = extra.get(name) if isinstance(extra, h5py.Group) else None
        if not isinstance(item, h5py.Dataset):
            present = sorted(extra.keys()) if isinstance(extra, h5py.Group) else []
            raise ValueError(f"{where}: no obs/extra/{name} for the training target {name!r} "  # noqa: TRY004
                             f"(obs/extra holds {present})")
        return item.shape[1:]

    def _check_layout(self, layout: dict, where: str) -> None:
        if self._layout is None:
            self._layout = layout
            return
        for key, value in layout.items():
            if self._layout[key] != value:
                raise ValueError(f"{where}: {key} is {value}, but earlier episodes have {self._layout[key]}")

    @staticmethod
    def _succeeded(g: h5py.Group, meta: dict | None, where: str) -> bool:
        if meta is not None and "success" in meta:
            return bool(meta["success"])
        if "success" in g and len(g["success"]):
            return bool(g["success"][-1])
        raise ValueError(f"{where}: success_only=True but neither the sidecar nor the h5 has 'success'")

    # ------------------------------------------------------------------ properties
    @property
    def action_dim(self) -> int:
        return int(self._layout["action_dim"])

    @property
    def proprio_dim(self) -> int:
        lay = self._layout
        return int(np.prod(lay["agent/qpos"]) + np.prod(lay["agent/qvel"]) + sum(n for _, n in lay["extra"]))

    def __len__(self) -> int:
        return len(self.index)

    # ------------------------------------------------------------------ reading
    def _process_state(self) -> None:
        """Reset handles and caches in a new process: inherited h5py handles are not fork-safe."""
        if self._pid != os.getpid():
            self._handles, self._members, self._pid = {}, {}, os.getpid()
            self._blocks = _BlockCache(int(self.cache_mb * 2**20))
            self._samples, self._sample_bytes = {}, 0

    def _file(self, file_idx: int) -> h5py.File:
        self._process_state()
        if file_idx not in self._handles:
            if len(self._handles) >= MAX_OPEN_FILES:  # a file per episode (incom collect) can pass fd limits
                self._close(next(iter(self._handles)))
            path = self.files[file_idx]
            try:  # HDF5's own chunk cache is off: _BlockCache caches decoded rows across all episodes
                self._handles[file_idx] = h5py.File(path, "r", rdcc_nbytes=0)
            except _H5_ERRORS as e:
                raise ValueError(f"{path}: cannot open as HDF5, corrupt or truncated file ({e})") from e
        return self._handles[file_idx]

    def _close(self, file_idx: int) -> None:
        self._members = {k: v for k, v in self._members.items() if k[0] != file_idx}
        self._handles.pop(file_idx).close()

    def _episode_members(self, ep: _Episode) -> dict[str, tuple[h5py.Dataset, int]]:
        """The episode's datasets read per sample -> (dataset, rows per compressed chunk), looked up once."""
        self._process_state()
        key = (ep.file, ep.key)
        if key not in self._members:
            g = self._file(ep.file)[ep.key]
            names = ["agent/qpos", "agent/qvel"] + [f"extra/{p}" for p, _ in self._layout["extra"]]
            names += [f"extra/{name}" for name in self.targets]
            names += [f"sensor_{kind}/{cam}/{k}" for cam in self.cameras
                      for kind, k in (("data", "rgb"), ("data", "depth"), ("param", "intrinsic_cv"),
                                      ("param", "extrinsic_cv"))]
            members = {n: g["obs"][n] for n in names} | {"actions": g["actions"]}
            members |= {TARGET_PREFIX + name: members.pop(f"extra/{name}") for name in self.targets}
            if ROOT_STATE in g:
                members["root_state"] = g[ROOT_STATE]
            self._members[key] = {n: (d, d.chunks[0] if d.chunks and d.compression else 1)
                                  for n, d in members.items()}
        return self._members[key]

    def __getstate__(self):
        state = self.__dict__.copy()
        state.update(_handles={}, _members={}, _pid=None, _blocks=None, _samples={}, _sample_bytes=0)
        return state

    def _read_obs(self, ep: _Episode, t: int) -> dict:
        raw: dict = {}
        for name, (d, rows) in self._episode_members(ep).items():
            if name in ("actions", "root_state") or name.startswith(TARGET_PREFIX):
                continue
            *parents, leaf = name.split("/")
            node = raw
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = self._blocks.row((ep.file, ep.key, name), d, rows, t)
        return raw

    def __getitem__(self, item: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        """Sample ``item``, or for ``(index, epoch)`` sample ``index`` with that epoch's point subset."""
        index, epoch = split_item(item)
        out = self._sample(index)
        if epoch is None:
            return dict(out)  # new dict: callers may add keys; tensors are never written to
        generator = subset_generator(self.seed, index, epoch)
        redrawn = resample_points(out, self.n_points, generator, self.sampling)
        return self._planned(redrawn, f"sample {index} epoch {epoch}")

    def _planned(self, sample: dict[str, torch.Tensor], where: str) -> dict[str, torch.Tensor]:
        """``sample`` with the policy's index plan of its points, when it asked for one."""
        if self.sample_plan is None:
            return sample
        try:
            return self.sample_plan(sample)
        except ValueError as ex:
            raise ValueError(f"{where}: {ex}") from ex

    def _sample(self, index: int) -> dict[str, torch.Tensor]:
        self._process_state()
        if index in self._samples:
            return self._samples[index]
        out = self._load(index)
        size = sum(v.numel() * v.element_size() for v in out.values())
        if self._sample_bytes + size <= self.sample_cache_mb * 2**20:  # full: later samples load every time
            self._samples[index], self._sample_bytes = out, self._sample_bytes + size
        return out

    def _load(self, index: int) -> dict[str, torch.Tensor]:
        e, t = self.index.locate(index)
        ep = self.episodes[e]
        episode = f"{self.files[ep.file]} {ep.key}"
        where = f"{episode} step {t}"
        lo, hi = window_bounds(t, ep.length, self.history, self.horizon)
        try:
            raw = self._read_obs(ep, t)
            members = self._episode_members(ep)
            chunk = np.asarray(members["actions"][0][lo:hi], dtype=np.float32)
            root = members["root_state"][0][t, :7] if "root_state" in members else self._file_roots[ep.file]
        except _H5_ERRORS as ex:
            raise ValueError(f"{where}: cannot read, corrupt or truncated file ({ex})") from ex
        try:
            sample = convert_obs(raw, n_points=self.n_points, generator=subset_generator(self.seed, index),
                                 cameras=self.cameras, root_pose=root, sampling=self.sampling)
        except ValueError as ex:
            raise ValueError(f"{where}: {ex}") from ex
        # checked per sample too, since stats loaded from a checkpoint never read the demos
        check_finite(sample["proprio"][None], "proprio (obs/agent, obs/extra)", episode, first_step=t)
        check_finite(chunk, "actions", episode, first_step=lo)
        sample.update(split_window(chunk, t, ep.length, self.history, self.horizon, pad=self.pad))
        for name in self.targets:
            key = TARGET_PREFIX + name
            sample[key] = np.asarray(members[key][0][t], dtype=np.float32).reshape(-1)
            check_finite(sample[key][None], f"obs/extra/{name}", episode, first_step=t)
        out = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in sample.items()}
        out["episode_index"], out["step"] = torch.tensor(e), torch.tensor(t)
        return self._planned(out, where)

    # ------------------------------------------------------------------ statistics
    def stats(self, progress: bool = True) -> dict[str, np.ndarray]:
        """Action min/max and proprio mean/std over every sampled step, streamed one episode at a time."""
        acc = RunningStats()
        for ep in tqdm(self.episodes, desc="normalisation stats", disable=not progress):
            parts = self._stat_parts(ep)
            for name, values in parts.items():
                check_finite(values, name, f"{self.files[ep.file]} {ep.key}")
            actions = parts.pop("actions")
            acc.update(actions, np.concatenate([np.asarray(p, np.float64) for p in parts.values()], axis=1))
        return acc.result()

    def _stat_parts(self, ep: _Episode) -> dict[str, np.ndarray]:
        """The episode's actions, then its proprio parts, by h5 path (so a NaN error can name the dataset)."""
        try:
            g = self._file(ep.file)[ep.key]
            obs = g["obs"]
            parts = {"actions": g["actions"][:]}
            parts |= {f"obs/agent/{k}": obs["agent"][k][: ep.length] for k in ("qpos", "qvel")}
            return parts | {f"obs/extra/{p}": obs["extra"][p][: ep.length].reshape(ep.length, -1)
                            for p, _ in self._layout["extra"]}
        except _H5_ERRORS as ex:
            where = f"{self.files[ep.file]} {ep.key}"
            raise ValueError(f"{where}: cannot read, corrupt or truncated file ({ex})") from ex

    def save_stats(self, path: str | Path, stats: dict | None = None) -> dict[str, np.ndarray]:
        """Compute (unless given) and write the stats JSON; returns the stats."""
        stats = self.stats() if stats is None else stats
        save_stats(stats, path)
        return stats

    load_stats = staticmethod(load_stats)
