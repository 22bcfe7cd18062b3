"""Object coverage of the policy's input on pick/place demos (issue 25): is the object in the points, in c?
On open/close demos the "object" is the drawer handle (the env's obj_pose_wrt_base there) and every frame
counts (is_grasped flags only the table object). ``--object goal`` counts place's goal (the red disc,
obs/extra/goal_pos_wrt_base) instead, on the frames before the release.

For every --stride-th frame before the first grasp of each demo, from the object's base-frame pose
(obs/extra/obj_pose_wrt_base: privileged, read only here, never by a policy): the points of the policy's cloud
within --radius of the object's centre, and for each level S/M/D whether a voxel token the encoder keeps lies
within one voxel (that level's edge) of the centre; by the object's distance from the base. --all-pixels also
counts every valid depth pixel (the ceiling any sampling can reach). The point path is the policy's own
(``make_dataset`` with its ``points`` config); the encoder's weights do not matter (token places only).

  python benchmarks/coverage.py --data runs/pick/demos                       # the tiny preset's point path
  python benchmarks/coverage.py --data runs/pick/demos --set points.sampler=voxel points.min_z=0.05
"""

from __future__ import annotations

import argparse
import json

import h5py
import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from incom.batch import OBS_KEYS
from incom.config import parse_overrides
from incom.data import make_dataset
from incom.geometry import backproject
from incom.policies import make_policy

BANDS = ((0.0, 1.0), (1.0, 1.6), (1.6, 99.0))  # object distance from the base (m, xy)
LEVELS = ("S", "M", "D")
KEYS = {"object": "obj_pose_wrt_base", "goal": "goal_pos_wrt_base"}


def frames_before_grasp(dataset, stride: int, target: str = "object") -> tuple[list[int], dict]:
    """Flat indices of every ``stride``-th frame before each demo's first grasp (``target="goal"``: before
    the first release); the target's xyz per episode."""
    index, obj = [], {}
    for e, ep in enumerate(dataset.episodes):
        with h5py.File(dataset.files[ep.file], "r") as f:
            extra = f[ep.key]["obs/extra"]
            obj[e] = extra[KEYS[target]][:, :3]
            held = extra["is_grasped"][:, 0] > 0.5
            stop = np.nonzero(~held if target == "goal" else held)[0]
        end = int(stop[0]) if stop.size else ep.length
        index += [int(dataset.index.starts[e]) + t for t in range(0, min(end, ep.length), stride)]
    return index, obj


def pixels_near(batch: dict, centre: torch.Tensor, radius: float) -> torch.Tensor:
    """(B,) count of every valid depth pixel of the frame within ``radius`` of ``centre`` (B, 3)."""
    pts = backproject(batch["depth"], batch["intrinsics"], batch["cam_to_base"]).flatten(1, 3)
    valid = (batch["depth"] > 0).flatten(1)
    return (((pts - centre[:, None]).norm(dim=-1) <= radius) & valid).sum(1)


def measure(policy, dataset, index: list[int], obj: dict, args) -> dict[str, np.ndarray]:
    """Per frame: object distance from the base, cloud points near it, per level a kept token near it."""
    rows = {"dist": [], "points": [], "pixels": [], "tokens": [], "n_valid": []}
    loader = DataLoader(Subset(dataset, index), batch_size=16, num_workers=0)
    edge = policy.config.points.voxel_size
    with torch.no_grad():
        for batch in loader:
            centre = torch.as_tensor(np.stack([obj[e][t] for e, t in zip(batch["episode_index"].tolist(),
                                                                        batch["step"].tolist())]),
                                     dtype=torch.float32)
            dist = (batch["point_cloud"] - centre[:, None]).norm(dim=-1)
            near = (dist <= args.radius) & batch["point_mask"]
            levels = policy.voxel_tokens({k: v for k, v in batch.items() if k in OBS_KEYS})
            tok = [((lv.pos - centre[:, None]).norm(dim=-1).masked_fill(~lv.mask, np.inf).min(1).values
                    <= edge * 2 ** k) for k, lv in enumerate(levels)]
            rows["dist"].append(centre[:, :2].norm(dim=-1))
            rows["points"].append(near.sum(1))
            rows["n_valid"].append(batch["point_mask"].sum(1))
            rows["tokens"].append(torch.stack(tok, 1))
            if args.all_pixels:
                rows["pixels"].append(pixels_near(batch, centre, args.radius))
    return {k: torch.cat(v).numpy() for k, v in rows.items() if v}


def summarise(m: dict[str, np.ndarray]) -> list[dict]:
    """One row per distance band and one for all frames: fractions of frames with the object covered."""
    out = []
    for name, sel in [(f"{lo:g}-{hi:g} m" if hi < 99 else f"> {lo:g} m", (m["dist"] >= lo) & (m["dist"] < hi))
                      for lo, hi in BANDS] + [("all", np.ones_like(m["dist"], bool))]:
        if not sel.any():
            continue
        row = {"band": name, "frames": int(sel.sum()), "points_mean": float(m["points"][sel].mean()),
               "point_ge1": float((m["points"][sel] >= 1).mean()),
               "point_ge5": float((m["points"][sel] >= 5).mean()),
               "cloud_size": float(m["n_valid"][sel].mean())}
        row.update({f"token_{lv}": float(m["tokens"][sel, k].mean()) for k, lv in enumerate(LEVELS)})
        row["token_any"] = float(m["tokens"][sel].any(1).mean())
        if "pixels" in m:
            row["pixel_ge1"] = float((m["pixels"][sel] >= 1).mean())
        out.append(row)
    return out


def markdown(rows: list[dict]) -> str:
    cols = [c for c in rows[0] if c != "band"]
    lines = ["| band | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    fmt = lambda v: f"{v:.0f}" if isinstance(v, int) else f"{v:.2f}"
    lines += ["| " + r["band"] + " | " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", nargs="+", required=True, help="pick/place demo folders or .h5 files")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="policy config overrides")
    p.add_argument("--stride", type=int, default=10, help="every n-th frame before the grasp")
    p.add_argument("--radius", type=float, default=0.04, help="a point within this of the centre counts (m)")
    p.add_argument("--object", choices=tuple(KEYS), default="object",
                   help="count the object, or place's goal disc (then use --radius 0.05, its radius)")
    p.add_argument("--all-pixels", action="store_true", help="also count every valid depth pixel")
    p.add_argument("--json", help="write the rows here")
    args = p.parse_args()
    torch.manual_seed(0)
    policy = make_policy("incom", args.preset, **parse_overrides(args.set)).eval()
    dataset = make_dataset(args.data, policy.config, sample_cache_mb=0)
    index, obj = frames_before_grasp(dataset, args.stride, args.object)
    rows = summarise(measure(policy, dataset, index, obj, args))
    print(f"points config: {policy.config.points}")
    print(markdown(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "points": str(policy.config.points), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
