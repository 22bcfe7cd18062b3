"""LeRobot v3 datasets from a local folder -> samples in the batch schema (no ``lerobot`` install needed).

Layout read (LeRobot ``codebase_version`` v3.0)::

    meta/info.json                       fps, features, data_path, video_path templates
    meta/episodes/chunk-*/file-*.parquet one row per episode: data/{chunk,file}_index,
                                         dataset_{from,to}_index,
                                         videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp}
    data/chunk-*/file-*.parquet          one row per frame: action, observation.state, timestamp, frame_index,
                                         episode_index, index, and any array features
    videos/<key>/chunk-*/file-*.mp4      several episodes per file, episode e starts at its from_timestamp

Feature names used: ``action`` (A,), ``observation.state`` (S,), camera ``observation.images.<cam>`` (video or
image); optional ``observation.depth.<cam>`` (video gray16 mm, or an array: float metres / integer mm),
``observation.intrinsics.<cam>`` (3, 3) and ``observation.cam_to_base.<cam>`` (4, 4, OpenCV camera -> base).
With depth + intrinsics + cam_to_base for every camera the point cloud is fused from depth (``fuse_views``).
Choice: these depth/camera names follow LeRobot's ``observation.images.<cam>`` naming (it has no standard).
"""

from __future__ import annotations

import io
import json
import math
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset

from incom.batch import SamplePlanner
from incom.data.obs import depth_to_metres, subset_generator
from incom.data.stats import RunningStats, check_finite
from incom.data.windows import EpisodeIndex, split_item, split_window, window_bounds
from incom.geometry import PointSampling, fuse_views

IMAGE_PREFIX, DEPTH_PREFIX = "observation.images.", "observation.depth."
K_PREFIX, POSE_PREFIX = "observation.intrinsics.", "observation.cam_to_base."
ACTION, STATE = "action", "observation.state"
VISUAL_DTYPES = ("video", "image")


def _is_list(t: pa.DataType) -> bool:
    return pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)


def column_array(table: pa.Table, key: str, shape: Sequence[int], where: str) -> np.ndarray:
    """A (nested) list or scalar column -> (rows, *shape) numpy; a misfit raises ValueError (file, field)."""
    if key not in table.column_names:
        raise ValueError(f"{where}: no column {key!r} (has {table.column_names})")
    arr = table.column(key).combine_chunks()
    if arr.null_count:
        raise ValueError(f"{where}: column {key!r} has {arr.null_count} null rows")
    while _is_list(arr.type):
        arr = arr.flatten()
    values = arr.to_numpy(zero_copy_only=False)
    n, size = len(table), int(np.prod(shape))
    if values.size != n * size:
        raise ValueError(f"{where}: column {key!r} holds {values.size} values for {n} rows "
                         f"of shape {list(shape)}")
    return values.reshape(n, *shape)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read LeRobot metadata ({e})") from e


def _read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    try:
        return pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowInvalid, KeyError) as e:
        raise ValueError(f"{path}: cannot read parquet ({e})") from e


def _read_schema(path: Path) -> pa.Schema:
    try:
        return pq.read_schema(path)
    except (OSError, pa.ArrowInvalid) as e:
        raise ValueError(f"{path}: cannot read parquet ({e})") from e


def _template(info: dict, key: str, root: Path, **fields) -> Path:
    """``root / info[key].format(**fields)``; ValueError naming info.json if the template is absent or bad."""
    try:
        return root / str(info[key]).format(**fields)
    except KeyError as e:
        what = f"no {key!r} template" if key not in info else f"{key} {info[key]!r} uses unknown field {e}"
        raise ValueError(f"{root}/meta/info.json: {what}") from e
    except (IndexError, ValueError) as e:
        raise ValueError(f"{root}/meta/info.json: bad {key} template {info[key]!r} ({e})") from e


def read_episodes(root: Path, video_keys: Sequence[str]) -> list[dict]:
    """Rows of meta/episodes/*/*.parquet (only the columns we use), sorted by episode_index."""
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise ValueError(f"{root}: no meta/episodes/chunk-*/file-*.parquet (not a LeRobot v3 dataset?)")
    cols = ["episode_index", "data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index"]
    for key in video_keys:
        cols += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
    rows = []
    for f in files:
        schema = _read_schema(f)
        missing = [c for c in cols if c not in schema.names]
        if missing:
            raise ValueError(f"{f}: episode index lacks columns {missing}")
        rows += _read_parquet(f, cols).to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    return rows


class LeRobotDataset(Dataset):
    """Every frame of each episode as one sample: obs at frame t, history actions t-H..t-1, targets t..t+Tp-1.

    Items match ``ManiSkillH5Dataset``: batch-schema tensors without batch dim plus
    ``episode_index``/``step``. Video frames are found by timestamp (episode from_timestamp + frame timestamp)
    within ``0.25 / fps``. Decoded episodes are cached (``cache_episodes`` per camera stream) since training
    revisits them. ``sample_plan``: as ``ManiSkillH5Dataset``'s.
    """

    def __init__(self, root: str | Path, *, history: int = 8, horizon: int = 8, n_points: int = 1024,
                 cameras: Sequence[str] | None = None, seed: int = 0, pad: str = "last",
                 cache_episodes: int = 8, sampling: PointSampling | None = None,
                 sample_plan: SamplePlanner | None = None):
        self.root = Path(root)
        self.info = _read_json(self.root / "meta" / "info.json")
        self.history, self.horizon, self.n_points, self.seed, self.pad = history, horizon, n_points, seed, pad
        self.sampling, self.sample_plan = sampling or PointSampling(), sample_plan
        try:
            self.fps = float(self.info["fps"])
            self.features: dict = self.info["features"]
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{self.root}/meta/info.json: missing or bad field {e}") from e
        for key in (ACTION, STATE):
            if key not in self.features:
                raise ValueError(f"{self.root}/meta/info.json: no feature {key!r} "
                                 f"(has {sorted(self.features)})")
        self.cameras = self._pick_cameras(cameras)
        self._visual = {k: f for k, f in self.features.items() if f.get("dtype") in VISUAL_DTYPES}
        video_keys = [k for k in self._visual if self._visual[k]["dtype"] == "video" and self._used(k)]
        if video_keys:  # a bad video_path fails here, not at the first sample
            _template(self.info, "video_path", self.root, video_key=video_keys[0], chunk_index=0,
                      file_index=0)
        self.episodes = read_episodes(self.root, video_keys)
        self._frames = self._load_tables()
        self.index = EpisodeIndex([len(ep[ACTION]) for ep in self._frames])
        self._cache: OrderedDict = OrderedDict()
        self.cache_episodes = cache_episodes
        self.has_depth = (all(f"{DEPTH_PREFIX}{c}" in self.features for c in self.cameras)
                          and bool(self.cameras))
        self.has_points = self.has_depth and all(
            f"{p}{c}" in self.features for c in self.cameras for p in (K_PREFIX, POSE_PREFIX))

    # ------------------------------------------------------------------ metadata
    def _pick_cameras(self, cameras) -> tuple[str, ...]:
        found = [k[len(IMAGE_PREFIX):] for k, f in self.features.items()
                 if k.startswith(IMAGE_PREFIX) and f.get("dtype") in VISUAL_DTYPES
                 and not f.get("info", {}).get("video.is_depth_map", False)]
        if cameras is None:
            return tuple(found)
        missing = [c for c in cameras if c not in found]
        if missing:
            raise ValueError(f"{self.root}: camera(s) {missing} not in the dataset; it has {found}")
        return tuple(cameras)

    def _used(self, key: str) -> bool:
        return any(key in (f"{IMAGE_PREFIX}{c}", f"{DEPTH_PREFIX}{c}") for c in self.cameras)

    def _shape(self, key: str) -> tuple[int, ...]:
        return tuple(int(s) for s in self.features[key].get("shape", [1]))

    @property
    def action_dim(self) -> int:
        return int(np.prod(self._shape(ACTION)))

    @property
    def proprio_dim(self) -> int:
        return int(np.prod(self._shape(STATE)))

    @property
    def robot_type(self) -> str | None:
        return self.info.get("robot_type")

    def __len__(self) -> int:
        return len(self.index)

    # ------------------------------------------------------------------ tabular data
    def _array_keys(self) -> list[str]:
        keys = [ACTION, STATE, "timestamp"]
        for c in self.cameras:
            for p in (K_PREFIX, POSE_PREFIX, DEPTH_PREFIX):
                key = f"{p}{c}"
                if key in self.features and self.features[key].get("dtype") not in VISUAL_DTYPES:
                    keys.append(key)
        return keys

    def _load_tables(self) -> list[dict[str, np.ndarray]]:
        """Per episode, its non-video columns as numpy (ordered by frame_index); one read per data file."""
        keys = self._array_keys() + [f"{IMAGE_PREFIX}{c}" for c in self.cameras
                                     if self.features[f"{IMAGE_PREFIX}{c}"]["dtype"] == "image"]
        tables: dict[Path, pa.Table] = {}
        out = []
        for ep in self.episodes:
            e = ep["episode_index"]
            path = _template(self.info, "data_path", self.root, chunk_index=ep["data/chunk_index"],
                             file_index=ep["data/file_index"])
            if path not in tables:
                if not path.is_file():
                    raise ValueError(f"{self.root}: episode {e} points to missing data file {path}")
                tables[path] = _read_parquet(path, keys + ["episode_index", "frame_index"])
            t = tables[path]
            rows = t.filter(pc.equal(t.column("episode_index"), e)).sort_by("frame_index")
            where = f"{path} episode {e}"
            expected = ep["dataset_to_index"] - ep["dataset_from_index"]
            if len(rows) != expected or len(rows) == 0:
                raise ValueError(f"{where}: {len(rows)} rows, but meta/episodes says {expected}")
            frames = {k: self._column(rows, k, where) for k in keys}
            for k in (ACTION, STATE):
                check_finite(frames[k], f"field {k!r}", where)
            out.append(frames)
        return out

    def _column(self, rows: pa.Table, key: str, where: str) -> np.ndarray:
        if key.startswith(IMAGE_PREFIX):  # image features: a struct of encoded bytes per row
            return np.asarray(rows.column(key).combine_chunks().field("bytes").to_pylist(), dtype=object)
        shape = self._shape(key) if key in self.features else (1,)
        arr = column_array(rows, key, shape, where)
        if key in (ACTION, STATE):
            return arr.reshape(len(arr), -1).astype(np.float32)
        return arr.reshape(len(arr)) if key == "timestamp" else arr

    # ------------------------------------------------------------------ video
    def _video_frames(self, key: str, e: int) -> np.ndarray:
        """All frames of episode ``e`` in video ``key`` in order: uint8 (L, H, W, 3) or uint16 (L, H, W)."""
        cache_key = (key, e)
        if cache_key in self._cache:
            self._cache.move_to_end(cache_key)
            return self._cache[cache_key]
        ep, frames = self.episodes[e], self._frames[e]
        path = _template(self.info, "video_path", self.root, video_key=key,
                         chunk_index=ep[f"videos/{key}/chunk_index"],
                         file_index=ep[f"videos/{key}/file_index"])
        wanted = ep[f"videos/{key}/from_timestamp"] + frames["timestamp"].astype(np.float64)
        depth = bool(self.features[key].get("info", {}).get("video.is_depth_map", False))
        decoded = decode_video(path, wanted, tolerance=0.25 / self.fps, gray16=depth,
                               where=f"{path} episode {ep['episode_index']}")
        self._cache[cache_key] = decoded
        while len(self._cache) > self.cache_episodes * max(len(self.cameras), 1) * 2:
            self._cache.popitem(last=False)
        return decoded

    def _image(self, cam: str, e: int, t: int) -> np.ndarray:
        key = f"{IMAGE_PREFIX}{cam}"
        if self.features[key]["dtype"] == "image":
            from PIL import Image
            rgb = np.asarray(Image.open(io.BytesIO(self._frames[e][key][t])).convert("RGB"))
        else:
            rgb = self._video_frames(key, e)[t]
        return np.ascontiguousarray(rgb.transpose(2, 0, 1))

    def _depth(self, cam: str, e: int, t: int) -> np.ndarray:
        key = f"{DEPTH_PREFIX}{cam}"
        if self.features[key].get("dtype") == "video":
            return self._video_frames(key, e)[t].astype(np.float32) / 1000.0  # gray16 video holds millimetres
        return depth_to_metres(np.asarray(self._frames[e][key][t]).reshape(self._shape(key)[-2:]))

    # ------------------------------------------------------------------ samples
    def __getitem__(self, item: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        """Sample ``item``, or for ``(index, epoch)`` sample ``index`` with that epoch's point subset."""
        index, epoch = split_item(item)
        e, t = self.index.locate(index)
        frames = self._frames[e]
        sample = {"proprio": frames[STATE][t]}
        if self.cameras:
            sample["images"] = np.stack([self._image(c, e, t) for c in self.cameras])
        if self.has_depth:
            sample["depth"] = np.stack([self._depth(c, e, t) for c in self.cameras])
        if self.has_points:
            sample["intrinsics"] = np.stack([frames[f"{K_PREFIX}{c}"][t] for c in self.cameras]
                                            ).astype(np.float32)
            sample["cam_to_base"] = np.stack([frames[f"{POSE_PREFIX}{c}"][t] for c in self.cameras]
                                             ).astype(np.float32)
            sample.update({k: v.numpy() for k, v in fuse_views(
                torch.from_numpy(sample["depth"]), torch.from_numpy(sample["intrinsics"]),
                torch.from_numpy(sample["cam_to_base"]), self.n_points,
                rgb=torch.from_numpy(sample["images"]), sampling=self.sampling,
                generator=subset_generator(self.seed, index, epoch)).items()})
        L = len(frames[ACTION])
        lo, hi = window_bounds(t, L, self.history, self.horizon)
        sample.update(split_window(frames[ACTION][lo:hi], t, L, self.history, self.horizon, pad=self.pad))
        out = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in sample.items()}
        out["episode_index"], out["step"] = torch.tensor(self.episodes[e]["episode_index"]), torch.tensor(t)
        if self.sample_plan is None:
            return out
        try:  # no sample cache here: the plan is made with the sample (by a DataLoader worker, if any)
            return self.sample_plan(out)
        except ValueError as ex:
            raise ValueError(f"{self.root} episode {e} frame {t}: {ex}") from ex

    def stats(self) -> dict[str, np.ndarray]:
        """Action min/max and proprio mean/std over every frame (tabular columns only, no video decoding)."""
        acc = RunningStats()
        for frames in self._frames:
            acc.update(frames[ACTION], frames[STATE])
        return acc.result()


def decode_video(path: Path, timestamps: np.ndarray, *, tolerance: float, gray16: bool = False,
                 where: str = "") -> np.ndarray:
    """Decode the frames nearest to ``timestamps`` (seconds, ascending) from one video file.

    Seeks to the keyframe before the first timestamp and decodes up to the last; a timestamp with no frame
    within ``tolerance`` is a ValueError naming the file, episode and time.
    """
    if not path.is_file():
        raise ValueError(f"{where}: missing video file {path}")
    fmt = "gray16le" if gray16 else "rgb24"
    pts, images = [], []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            tb = stream.time_base
            container.seek(max(math.floor((timestamps[0] - tolerance) / tb), 0), stream=stream,
                           backward=True, any_frame=False)
            for frame in container.decode(stream):
                ts = float(frame.pts * tb)
                if ts < timestamps[0] - tolerance:
                    continue
                if ts > timestamps[-1] + tolerance:
                    break
                pts.append(ts)
                images.append(frame.to_ndarray(format=fmt))
    except av.error.FFmpegError as e:
        raise ValueError(f"{where}: cannot decode {path} ({e})") from e
    if not pts:
        raise ValueError(f"{where}: no video frames in {path} "
                         f"between {timestamps[0]:.3f}s and {timestamps[-1]:.3f}s")
    pts = np.asarray(pts)
    nearest = np.abs(pts[None, :] - timestamps[:, None]).argmin(1)
    err = np.abs(pts[nearest] - timestamps)
    if (err > tolerance).any():
        bad = int(np.argmax(err > tolerance))
        raise ValueError(f"{where}: no frame within {tolerance:.4f}s of t={timestamps[bad]:.4f}s in {path} "
                         f"(nearest {pts[nearest[bad]]:.4f}s)")
    return np.stack([images[i] for i in nearest])
