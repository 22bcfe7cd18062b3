"""Synthetic ManiSkill ``RecordEpisode``-layout h5 demos (and raw observations) of known, checkable values."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

CAMS = ("fetch_head", "fetch_hand")


def look_forward_extrinsic(cam_pos_world: np.ndarray, yaw: float) -> np.ndarray:
    """(3, 4) world->camera (OpenCV) for a level camera at ``cam_pos_world`` looking along heading ``yaw``."""
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    R = np.stack([right, down, fwd], axis=1)  # columns: camera x, y, z axes in world
    return np.concatenate([R.T, (-R.T @ cam_pos_world)[:, None]], axis=1)


def intrinsic(img: int) -> np.ndarray:
    # Principal point on pixel (img//2 - 1)'s centre, so that pixel's ray is the optical axis exactly.
    c = img / 2 - 0.5
    return np.array([[img / 2, 0, c], [0, img / 2, c], [0, 0, 1.0]])


def action_value(episode: int, t: np.ndarray, A: int) -> np.ndarray:
    """The exact action stored at step t of an episode: episode*100 + t + dim/100."""
    return (episode * 100 + np.asarray(t)[..., None] + np.arange(A) / 100).astype(np.float32)


def root_state(root, T: int) -> np.ndarray:
    """RecordEpisode's (T+1, 43) Fetch state rows for a fixed root (x, y, z, yaw): p, q (wxyz), then zeros."""
    x, y, z, yaw = root
    row = np.zeros(43, np.float32)
    row[:7] = [x, y, z, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
    return np.tile(row, (T + 1, 1))


def write_demo_h5(path: Path, lengths=(5, 12), *, A: int = 13, img: int = 32, cams=CAMS, sidecar: bool = True,
                  successes=None, compression: str | None = None, seed: int = 0, root=None,
                  record_root: bool = True, env_id: str = "Synthetic-v0") -> Path:
    """Write episodes of the given action counts in RecordEpisode layout (+ json sidecar); returns the path.

    Cameras sit 1.0 / 1.1 m above the base looking along its heading; ``root`` = (x, y, z, yaw) moves the
    robot's articulation root (recorded in env_states unless ``record_root`` is False).
    """
    rng = np.random.default_rng(seed)
    path = Path(path)
    episodes = []
    with h5py.File(path, "w") as f:
        for k, T in enumerate(lengths):
            g = f.create_group(f"traj_{k}")
            g["actions"] = action_value(k, np.arange(T), A)
            qpos = rng.normal(size=(T + 1, 15)).astype(np.float32)
            qpos[:, 2] = rng.uniform(-math.pi, math.pi, T + 1)
            g["obs/agent/qpos"] = qpos
            g["obs/agent/qvel"] = rng.normal(size=(T + 1, 15)).astype(np.float32)
            g["obs/extra/tcp_pose_wrt_base"] = rng.normal(size=(T + 1, 7)).astype(np.float32)
            g["obs/extra/obj_pose_wrt_base"] = rng.normal(size=(T + 1, 7)).astype(np.float32)
            g["obs/extra/goal_pos_wrt_base"] = rng.normal(size=(T + 1, 3)).astype(np.float32)
            g["obs/extra/is_grasped"] = rng.random(T + 1) > 0.5
            rx, ry, rz, ryaw = root or (0.0, 0.0, 0.0, 0.0)
            if root is not None and record_root:
                g["env_states/articulations/fetch"] = root_state(root, T)
            heading = qpos[:, 2] + ryaw
            base_xy = np.stack([rx + math.cos(ryaw) * qpos[:, 0] - math.sin(ryaw) * qpos[:, 1],
                                ry + math.sin(ryaw) * qpos[:, 0] + math.cos(ryaw) * qpos[:, 1]], axis=1)
            for cam_i, cam in enumerate(cams):
                g.create_dataset(f"obs/sensor_data/{cam}/rgb", compression=compression,
                                 data=rng.integers(0, 256, (T + 1, img, img, 3), dtype=np.uint8))
                g.create_dataset(f"obs/sensor_data/{cam}/depth", compression=compression,
                                 data=rng.integers(300, 3000, (T + 1, img, img, 1)).astype(np.int16))
                cam_pos = np.concatenate([base_xy, np.full((T + 1, 1), rz + 1.0 + 0.1 * cam_i)], axis=1)
                g[f"obs/sensor_param/{cam}/extrinsic_cv"] = np.stack(
                    [look_forward_extrinsic(p, y) for p, y in zip(cam_pos, heading)]).astype(np.float32)
                g[f"obs/sensor_param/{cam}/intrinsic_cv"] = np.broadcast_to(intrinsic(img),
                                                                            (T + 1, 3, 3)).astype(np.float32)
                g[f"obs/sensor_param/{cam}/cam2world_gl"] = np.broadcast_to(np.eye(4), (T + 1, 4, 4))
            ok = bool(successes[k]) if successes is not None else True
            g["success"] = np.arange(T) == T - 1 if ok else np.zeros(T, bool)
            g["rewards"] = np.zeros(T, np.float32)
            episodes.append({"episode_id": k, "episode_seed": k, "control_mode": "pd_joint_delta_pos",
                             "elapsed_steps": T, "success": ok, "reset_kwargs": {}})
    if sidecar:
        path.with_suffix(".json").write_text(json.dumps({"env_info": {"env_id": env_id},
                                                         "episodes": episodes}))
    return path


@pytest.fixture
def synth() -> SimpleNamespace:
    """This module's helpers, for tests (a fixture, since importing ``conftest`` by name is ambiguous)."""
    return SimpleNamespace(write=write_demo_h5, intrinsic=intrinsic, extrinsic=look_forward_extrinsic,
                           action_value=action_value, cams=CAMS)


@pytest.fixture
def demo_h5(tmp_path) -> Path:
    """Two episodes (5 and 12 actions), 32x32 images, both cameras, with privileged extras and a sidecar."""
    return write_demo_h5(tmp_path / "demos.h5")


@pytest.fixture
def make_h5(tmp_path):
    """Factory: ``make_h5(name, **write_demo_h5 kwargs)`` writes a synthetic file in ``tmp_path``."""
    return lambda name="demos.h5", **kw: write_demo_h5(tmp_path / name, **kw)
