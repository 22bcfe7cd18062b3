"""One ManiSkill3 ``rgb+depth`` observation step -> the policy observation fields of the batch schema.

Shared by the h5 dataset (``incom.data.maniskill_h5``) and the live env wrapper, so training and rollout see
exactly the same conversion. Privileged object/goal state in ``extra`` never reaches the policy.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from incom.geometry import PointSampling, camera_to_base, fuse_views

# MS-HAB / ManiSkill ``extra`` keys that are object or goal state (App. Observation Space: no target pose,
# no grasp indicator). Matched exactly; PRIVILEGED_EXTRA_TOKENS catches other tasks' variants by substring.
PRIVILEGED_EXTRA_KEYS = frozenset({
    "obj_pose_wrt_base", "goal_pos_wrt_base", "is_grasped",  # MS-HAB pick/place/open/close
    "obj_pose", "goal_pos", "goal_pose", "tcp_to_obj_pos", "obj_to_goal_pos", "tcp_to_goal_pos",  # ManiSkill
})
PRIVILEGED_EXTRA_TOKENS = ("obj", "goal", "target", "grasp", "handle", "cube", "peg", "drawer", "door",
                           "marker")

DEFAULT_CAMERAS = ("fetch_head", "fetch_hand")


def is_privileged(key: str) -> bool:
    """True for an ``extra`` key that carries object/goal state (dropped from policy observations)."""
    k = key.lower()
    return k in PRIVILEGED_EXTRA_KEYS or any(tok in k for tok in PRIVILEGED_EXTRA_TOKENS)


def _np(x: Any, ndim: int, name: str) -> np.ndarray:
    """To numpy with ``ndim`` dims, squeezing ManiSkill's leading batch dim of 1."""
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if a.ndim == ndim + 1 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != ndim:
        raise ValueError(f"observation field {name!r} has shape {a.shape}, expected {ndim} dims")
    return a


def _get(d: Mapping, key: str, where: str) -> Any:
    if not isinstance(d, Mapping) or key not in d:
        present = sorted(d) if isinstance(d, Mapping) else type(d).__name__
        raise ValueError(f"observation is missing {where}{key!r}; present: {present}")
    return d[key]


def flatten_extra(extra: Mapping, prefix: str = "") -> list[tuple[str, np.ndarray]]:
    """Non-privileged ``extra`` values as (name, flat float32 array), sorted by key (nested dicts too)."""
    out = []
    for key in sorted(extra):
        name = f"{prefix}{key}"
        if is_privileged(key):
            continue
        value = extra[key]
        if isinstance(value, Mapping):
            out += flatten_extra(value, prefix=name + "/")
            continue
        a = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
        out.append((name, a.astype(np.float32).reshape(-1)))
    return out


def depth_to_metres(depth: np.ndarray) -> np.ndarray:
    """Integer depth is millimetres (ManiSkill int16, MS-HAB uint16); float depth is already metres."""
    d = depth.astype(np.float32)
    if np.issubdtype(depth.dtype, np.integer):
        d /= 1000.0
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


def subset_generator(seed: int, index: int, epoch: int | None = None) -> torch.Generator:
    """The generator of a sample's point subset: one per (seed, index), or per (seed, index, epoch)."""
    key = [seed, index] if epoch is None else [seed, index, epoch]
    return torch.Generator().manual_seed(int(np.random.SeedSequence(key).generate_state(1, np.uint64)[0]))


def resample_points(sample: dict[str, torch.Tensor], n_points: int, generator: torch.Generator,
                    sampling: PointSampling | None = None) -> dict[str, torch.Tensor]:
    """``sample`` (a new dict) with its point subset drawn again from its own depth, as ``convert_obs`` drew
    it; a sample without depth has no points to redraw and comes back as it is."""
    if "point_cloud" not in sample or "depth" not in sample:
        return dict(sample)
    return sample | fuse_views(sample["depth"], sample["intrinsics"], sample["cam_to_base"], n_points,
                               rgb=sample["images"], sampling=sampling, generator=generator)


def convert_obs(raw: dict, *, n_points: int = 1024, generator: torch.Generator | None = None,
                cameras: tuple[str, ...] = DEFAULT_CAMERAS, root_pose: Any = None,
                sampling: PointSampling | None = None) -> dict[str, np.ndarray]:
    """A ManiSkill3 ``rgb+depth`` step (numpy or torch, optional leading batch dim 1) -> numpy schema fields.

    ``root_pose`` is the robot articulation root's world pose (``robot.pose``; (7,) p+wxyz or (4, 4)); None
    means identity, i.e. qpos[:3] is the base's world pose (our scenes; ManiSkill's tabletop/ReplicaCAD scenes
    move the root). Returns images (V,3,H,W) uint8, depth (V,H,W) metres, intrinsics (V,3,3), cam_to_base
    (V,4,4), point_cloud / point_rgb / point_mask (N,...) from ``fuse_views`` (``sampling``) and proprio
    (S,) = concat(qpos, qvel, non-privileged extra values in sorted key order); ``cameras=()``: proprio only.
    """
    agent = _get(raw, "agent", "")
    qpos = _np(_get(agent, "qpos", "agent/"), 1, "agent/qpos").astype(np.float64)
    qvel = _np(_get(agent, "qvel", "agent/"), 1, "agent/qvel")
    extra = raw.get("extra", {})
    proprio = np.concatenate([qpos.astype(np.float32), qvel.astype(np.float32).reshape(-1)]
                             + [a for _, a in flatten_extra(extra)]).astype(np.float32)
    if not cameras:  # a proprio-only policy's sample
        return {"proprio": proprio}
    sensor_data, sensor_param = _get(raw, "sensor_data", ""), _get(raw, "sensor_param", "")
    images, depths, Ks, poses = [], [], [], []
    for cam in cameras:
        if cam not in sensor_data or cam not in sensor_param:
            raise ValueError(f"camera {cam!r} not in observation; sensor_data has {sorted(sensor_data)}, "
                             f"sensor_param has {sorted(sensor_param)}")
        data, param = sensor_data[cam], sensor_param[cam]
        rgb = _np(_get(data, "rgb", f"sensor_data/{cam}/"), 3, f"sensor_data/{cam}/rgb")
        depth = _np(_get(data, "depth", f"sensor_data/{cam}/"), 3, f"sensor_data/{cam}/depth")
        images.append(np.ascontiguousarray(rgb[..., :3].transpose(2, 0, 1)).astype(np.uint8))
        depths.append(depth_to_metres(depth[..., 0]))
        Ks.append(_np(_get(param, "intrinsic_cv", f"sensor_param/{cam}/"), 2,
                      f"sensor_param/{cam}/intrinsic_cv"))
        ext = _np(_get(param, "extrinsic_cv", f"sensor_param/{cam}/"), 2, f"sensor_param/{cam}/extrinsic_cv")
        poses.append(camera_to_base(ext.astype(np.float64), qpos, root_pose))
    shapes = {im.shape for im in images}
    if len(shapes) > 1:
        raise ValueError(f"cameras {cameras} have different image shapes {sorted(shapes)}; "
                         "fusion needs one size")
    out = {
        "images": np.stack(images),
        "depth": np.stack(depths).astype(np.float32),
        "intrinsics": np.stack(Ks).astype(np.float32),
        "cam_to_base": np.stack(poses).astype(np.float32),
    }
    pts = fuse_views(torch.from_numpy(out["depth"]), torch.from_numpy(out["intrinsics"]),
                     torch.from_numpy(out["cam_to_base"]), n_points, rgb=torch.from_numpy(out["images"]),
                     sampling=sampling, generator=generator)
    out.update({k: v.numpy() for k, v in pts.items()})
    out["proprio"] = proprio
    return out
