"""Can InCoM's soft keypoint find a privileged position in the cloud, on unseen scenes? Minutes, no policy.

    python benchmarks/keypoint_probe.py --data DEMOS --heldout HELDOUT --key obj_pose_wrt_base \
        --set points.min_z=0.05 --set points.sampler=fps [--steps 2400 --batch-size 16 --lr 3e-4 --stride 5]

An InCoM run's keypoint (``--set keypoint_target=KEY``) is trained by its own loss alone (the head reads a
detached copy), so the ``PointKeypoint`` trained by itself on the same point path, loss and batch size is a
screen for what the run's keypoint will learn, before a closed-loop run. Trains on every ``--stride``-th frame
of ``--data`` (all frames, as the policy does; the frames are loaded once), then scores ``--heldout``'s frames
while the position matters (oracle.py score's table: the error beside the blind bound, by distance).
"""

from __future__ import annotations

import argparse

import oracle
import torch
from probe_position import object_xy
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from incom.batch import TARGET_PREFIX
from incom.config import parse_overrides, replace
from incom.data import make_dataset
from incom.model.keypoint import PointKeypoint, keypoint_loss, planar_jitter
from incom.policies import policy_class

FIELDS = ("point_cloud", "point_rgb", "point_mask")


def load_frames(ds, index: list[int], key: str) -> dict[str, torch.Tensor]:
    """The frames' points, colours, mask and target position, stacked (the point path runs once each)."""
    parts: dict[str, list] = {k: [] for k in (*FIELDS, key)}
    for batch in tqdm(DataLoader(Subset(ds, index), batch_size=32), desc="frames", unit="batch"):
        for k, values in parts.items():
            values.append(batch[k])
    return {k: torch.cat(v) for k, v in parts.items()}


def train(frames: dict, key: str, steps: int, batch_size: int, lr: float, seed: int,
          context: bool = False, fourier: int = 0, stages: int = 1, near: float = 0.0,
          radius: float = 0.04, jitter: tuple[float, float] = (0.0, 0.0)) -> PointKeypoint:
    """The keypoint's loss as InCoM computes it (``keypoint_loss``: squared error in 10 cm units, + ``near`` x
    the near-target term at ``radius``; ``jitter``: keypoint_jitter's planar moves) on random batches."""
    torch.manual_seed(seed)
    kp = PointKeypoint(context=context, fourier=fourier, stages=stages)
    opt = torch.optim.Adam(kp.parameters(), lr=lr)
    n = len(frames[key])
    bar = tqdm(range(steps), desc="keypoint", unit="step")
    for step in bar:
        i = torch.randint(n, (batch_size,))
        xyz, mask, target = frames["point_cloud"][i].float(), frames["point_mask"][i], frames[key][i, :3]
        moved, back = planar_jitter(xyz, *jitter)
        pos, weights = kp.stage_weights(moved, frames["point_rgb"][i].float(), mask)
        pos = back(pos)
        loss = keypoint_loss(pos, weights, xyz, mask, target, near, radius)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 0:
            bar.set_postfix(loss=f"{loss.item():.3f}")
    return kp.eval()


def parse_variant(text: str) -> list[str]:
    """CONTEXT:FOURIER[:STAGES[:NEAR]] -> its four fields, the missing ones at their defaults."""
    parts = text.split(":")
    return parts + ["off", "0", "1", "0"][len(parts):]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--heldout", required=True, nargs="+", help="demo folders, each scored on its own "
                   "(e.g. the expert's held-out demos and rollout_demos.py's closed-loop frames)")
    p.add_argument("--key", required=True, help="privileged obs/extra key, e.g. obj_pose_wrt_base")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="the tiny preset's point path, as incom train --set")
    p.add_argument("--steps", type=int, default=2400)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--variants", nargs="+", default=["off:0"], metavar="CONTEXT:FOURIER[:STAGES[:NEAR]]",
                   help="keypoints to train on the same loaded frames: keypoint_context (on|off) : "
                        "keypoint_fourier (an int) [: keypoint_stages, default 1 [: keypoint_near weight, "
                        "default 0]], e.g. off:0 on:8 on:8:2 on:8:2:1")
    p.add_argument("--radius", type=float, default=0.04, help="keypoint_near_radius (m)")
    p.add_argument("--jitter", nargs="+", default=["0,0"], metavar="SHIFT,TURN",
                   help="keypoint_jitter values (metres, radians), each trained with every variant")
    a = p.parse_args()
    config = replace(policy_class("incom").preset_config("tiny"),
                     **{**parse_overrides(a.set), "keypoint_target": a.key})
    key = TARGET_PREFIX + a.key
    ds = make_dataset([a.data], config)
    index = [i for i in range(len(ds)) if ds.index.locate(i)[1] % a.stride == 0]
    frames = load_frames(ds, index, key)
    helds = [held_out(folder, config, a.key, a.stride) for folder in a.heldout]
    for variant, jitter in ((v, j) for v in a.variants for j in a.jitter):
        context, fourier, stages, near = parse_variant(variant)
        kp = train(frames, key, a.steps, a.batch_size, a.lr, a.seed, context == "on", int(fourier),
                   int(stages), float(near), a.radius, parse_jitter(jitter))

        def read(b, kp=kp):
            return kp(b["point_cloud"].float(), b["point_rgb"].float(), b["point_mask"])

        print(f"\nkeypoint_context={context} keypoint_fourier={fourier} keypoint_stages={stages} "
              f"keypoint_near={near} (radius {a.radius}) keypoint_jitter={jitter}: trained on "
              f"{len(index)} frames of {a.data} ({a.steps} x {a.batch_size}, lr {a.lr}, seed {a.seed}; "
              f"--set {' '.join(a.set) or '(preset)'})")
        for folder, (held, xyz, scored) in zip(a.heldout, helds):
            pred, rows, qpos = oracle.read_frames(read, held, scored)
            oracle.print_scores(f"PointKeypoint on {folder}", a.key, xyz, pred, rows, qpos,
                                f"keypoint ({a.key}, context {context}, fourier {fourier}, stages {stages}, "
                                f"near {near}, jitter {jitter})")
    return 0


def held_out(folder: str, config, key: str, stride: int):
    """(dataset, the object's positions, the frames scored) of one held-out folder."""
    held = make_dataset([folder], config)
    xyz, _, grasped = object_xy(held, key)
    return held, xyz, oracle.scored_frames(held, key, grasped, stride)


def parse_jitter(text: str) -> tuple[float, float]:
    """SHIFT,TURN -> (metres, radians), both >= 0."""
    try:
        shift, turn = (float(v) for v in text.split(","))
    except ValueError:
        raise SystemExit(f"--jitter takes SHIFT,TURN (two numbers), got {text!r}") from None
    if not (0 <= shift < float("inf") and 0 <= turn < float("inf")):
        raise SystemExit(f"--jitter {text}: both values must be finite and >= 0")
    return shift, turn


if __name__ == "__main__":
    raise SystemExit(main())
