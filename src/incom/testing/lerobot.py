"""A synthetic LeRobot v3 dataset on disk (random, lossless), for the reader's tests and end-to-end runs.

Writes what ``incom.data.lerobot_v3.LeRobotDataset`` reads: meta/info.json, meta/episodes, data parquet files
and mp4 videos, several episodes per file, with the feature names of that module.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from incom.data.lerobot_v3 import ACTION, DEPTH_PREFIX, IMAGE_PREFIX, K_PREFIX, POSE_PREFIX, STATE
from incom.geometry import camera_rig


def list_array(values: np.ndarray) -> pa.Array:
    """(rows, *shape) numpy -> nested fixed-size-list arrow column (what LeRobot/HF datasets write)."""
    arr = pa.array(values.reshape(-1))
    for size in reversed(values.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, size)
    return arr


def _write_video(path: Path, frames: np.ndarray, fps: int, gray16: bool) -> None:
    """Lossless mp4: libx264rgb crf 0 for RGB, ffv1 gray16le for depth (both decode bit-exactly)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("ffv1" if gray16 else "libx264rgb", rate=fps)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "gray16le" if gray16 else "rgb24"
        if not gray16:
            stream.options = {"crf": "0", "preset": "ultrafast", "g": "4"}
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format=stream.pix_fmt)):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _synthetic_episode(rng: np.random.Generator, L: int, A: int, S: int, cameras, size: int,
                       depth: bool) -> dict:
    K, pose = camera_rig(1, len(cameras), size, size)
    ep = {"action": rng.uniform(-1, 1, (L, A)).astype(np.float32),
          "state": rng.normal(size=(L, S)).astype(np.float32),
          "images": {c: rng.integers(0, 256, (L, size, size, 3), dtype=np.uint8) for c in cameras}}
    if depth:
        ep["depth_mm"] = {c: rng.integers(500, 2500, (L, size, size), dtype=np.uint16) for c in cameras}
        ep["intrinsics"] = {c: np.repeat(K[0, v].numpy()[None], L, 0) for v, c in enumerate(cameras)}
        ep["cam_to_base"] = {c: np.repeat(pose[0, v].numpy()[None], L, 0) for v, c in enumerate(cameras)}
    return ep


def write_synthetic_dataset(root: str | Path, *, n_episodes: int = 3, lengths: Sequence[int] | None = None,
                            action_dim: int = 16, proprio_dim: int = 14,
                            cameras=("cam_high", "cam_left_wrist"), image_size: int = 32, fps: int = 10,
                            depth: str | None = "video", episodes_per_file: int = 2,
                            robot_type: str = "cobot_magic", seed: int = 0) -> list[dict]:
    """Write a small random LeRobot v3 dataset; returns the per-episode ground-truth arrays.

    Several episodes share each data/video file (``episodes_per_file``) so from/to offsets are exercised.
    ``depth``: "video" (ffv1 gray16 mm), "array" (uint16 mm parquet column) or None.
    """
    if depth not in ("video", "array", None):
        raise ValueError(f"depth must be 'video', 'array' or None, got {depth!r}")
    root, rng = Path(root), np.random.default_rng(seed)
    lengths = list(lengths or [8 + 3 * i for i in range(n_episodes)])
    eps = [_synthetic_episode(rng, L, action_dim, proprio_dim, cameras, image_size, depth is not None)
           for L in lengths]
    info = _synthetic_info(len(eps), sum(lengths), action_dim, proprio_dim, cameras, image_size, fps, depth,
                           robot_type)
    ep_rows, index = [], 0
    for f0 in range(0, len(eps), episodes_per_file):
        group = list(range(f0, min(f0 + episodes_per_file, len(eps))))
        file_index = f0 // episodes_per_file
        rows = _data_rows(eps, group, index, fps, cameras, depth)
        path = root / info["data_path"].format(chunk_index=0, file_index=file_index)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(rows), path)
        video_start = 0.0
        for e in group:
            L = lengths[e]
            row = {"episode_index": e, "tasks": ["synthetic"], "length": L, "data/chunk_index": 0,
                   "data/file_index": file_index, "dataset_from_index": index, "dataset_to_index": index + L}
            for key in _video_keys(cameras, depth):
                row.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": file_index,
                            f"videos/{key}/from_timestamp": video_start,
                            f"videos/{key}/to_timestamp": video_start + L / fps})
            ep_rows.append(row)
            index += L
            video_start += L / fps
        for key, gray in _video_keys(cameras, depth).items():
            cam = key.split(".")[-1]
            src = "depth_mm" if gray else "images"
            video = root / info["video_path"].format(video_key=key, chunk_index=0, file_index=file_index)
            _write_video(video, np.concatenate([eps[e][src][cam] for e in group]), fps, gray)
    meta = root / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), meta / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": ["synthetic"]}), meta / "tasks.parquet")
    (meta / "info.json").write_text(json.dumps(info, indent=2))
    return eps


def _video_keys(cameras, depth) -> dict[str, bool]:
    """Video feature key -> is it a gray16 depth map."""
    keys = {f"{IMAGE_PREFIX}{c}": False for c in cameras}
    if depth == "video":
        keys.update({f"{DEPTH_PREFIX}{c}": True for c in cameras})
    return keys


def _data_rows(eps, group, index0, fps, cameras, depth) -> dict[str, pa.Array]:
    def cat(f):
        return np.concatenate([f(eps[e]) for e in group])

    n = sum(len(eps[e]["action"]) for e in group)
    rows = {
        ACTION: list_array(cat(lambda ep: ep["action"])),
        STATE: list_array(cat(lambda ep: ep["state"])),
        "timestamp": pa.array(cat(lambda ep: np.arange(len(ep["action"]), dtype=np.float32) / fps)),
        "frame_index": pa.array(cat(lambda ep: np.arange(len(ep["action"])))),
        "episode_index": pa.array(np.concatenate([np.full(len(eps[e]["action"]), e) for e in group])),
        "index": pa.array(np.arange(index0, index0 + n)),
        "task_index": pa.array(np.zeros(n, dtype=np.int64)),
    }
    if depth is not None:
        for c in cameras:
            rows[f"{K_PREFIX}{c}"] = list_array(cat(lambda ep, c=c: ep["intrinsics"][c]))
            rows[f"{POSE_PREFIX}{c}"] = list_array(cat(lambda ep, c=c: ep["cam_to_base"][c]))
            if depth == "array":
                rows[f"{DEPTH_PREFIX}{c}"] = list_array(cat(lambda ep, c=c: ep["depth_mm"][c]))
    return rows


def _synthetic_info(n_eps, n_frames, A, S, cameras, size, fps, depth, robot_type) -> dict:
    def video(channels, is_depth):
        return {"dtype": "video", "shape": [size, size, channels], "names": ["height", "width", "channels"],
                "info": {"video.height": size, "video.width": size, "video.fps": fps,
                         "video.channels": channels,
                         "video.codec": "ffv1" if is_depth else "h264",
                         "video.pix_fmt": "gray16le" if is_depth else "rgb24",
                         "video.is_depth_map": is_depth, "has_audio": False}}
    features = {ACTION: {"dtype": "float32", "shape": [A], "names": None},
                STATE: {"dtype": "float32", "shape": [S], "names": None}}
    features.update({f"{IMAGE_PREFIX}{c}": video(3, False) for c in cameras})
    if depth is not None:
        for c in cameras:
            features[f"{K_PREFIX}{c}"] = {"dtype": "float32", "shape": [3, 3], "names": None}
            features[f"{POSE_PREFIX}{c}"] = {"dtype": "float32", "shape": [4, 4], "names": None}
            features[f"{DEPTH_PREFIX}{c}"] = (video(1, True) if depth == "video" else
                                              {"dtype": "uint16", "shape": [size, size], "names": None})
    for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                       ("index", "int64"), ("task_index", "int64")):
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    return {"codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": n_eps,
            "total_frames": n_frames, "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{n_eps}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features}
