"""The perfect-perception oracle (issue 25 item 4): a diagnostic only, never a shipped option.

A policy trained and evaluated with the object's base-frame pose (obs/extra/obj_pose_wrt_base, privileged:
every policy's own pipeline drops it) appended to its proprio. If this oracle cannot finish a task, what is
missing is in the demos or the controller, not in perception. Any policy can be the oracle (``--policy
incom``: does InCoM's head use what it is given?); for the `mlp` the env is state-only, so an evaluation
takes seconds. Arguments after the subcommand go to `incom train` / `incom eval`.

  python benchmarks/oracle.py train --data runs/pick/demos --policy mlp --out runs/pick/oracle \
      --steps 2400 --batch-size 16 --lr 3e-4 --warmup 100 --num-workers 0 --threads 1 --seed 1
  python benchmarks/oracle.py eval --run runs/pick/oracle --task pick --episodes 20 --seeds 1 --execute 4

``--key goal_pos_wrt_base`` (before the subcommand) appends place's goal position instead of the object's
pose.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

import incom.data
import incom.envs
from incom.cli import main as cli_main
from incom.data.maniskill_h5 import ManiSkillH5Dataset
from incom.envs.wrapper import IncomEnv

KEYS = {"obj_pose_wrt_base": 7, "goal_pos_wrt_base": 3}  # privileged extra -> its width
KEY = "obj_pose_wrt_base"


class OracleDataset(ManiSkillH5Dataset):
    """Demos whose proprio ends with the privileged ``KEY`` (the object's xyz + wxyz) from the same step."""

    @property
    def proprio_dim(self) -> int:
        return super().proprio_dim + KEYS[KEY]

    def _stat_parts(self, ep):
        parts = super()._stat_parts(ep)
        parts[f"obs/extra/{KEY}"] = self._file(ep.file)[ep.key][f"obs/extra/{KEY}"][:len(parts["actions"])]
        return parts

    def _load(self, index: int):
        out = super()._load(index)
        e, t = self.index.locate(index)
        ep = self.episodes[e]
        pose = torch.as_tensor(self._file(ep.file)[ep.key][f"obs/extra/{KEY}"][t], dtype=torch.float32)
        out["proprio"] = torch.cat((out["proprio"], pose))
        return out


class OracleEnv(IncomEnv):
    """The live env with the same pose appended (raw obs' ``extra`` still holds it)."""

    @property
    def proprio_dim(self) -> int:
        return super().proprio_dim + KEYS[KEY]

    def convert(self, raw: dict) -> dict:
        obs = super().convert(raw)
        pose = raw["extra"][KEY]
        pose = pose.cpu().numpy() if isinstance(pose, torch.Tensor) else np.asarray(pose)
        return {**obs, "proprio": np.concatenate((obs["proprio"], pose.reshape(-1).astype(np.float32)))}


def make_dataset(paths, config, **kwargs):
    return OracleDataset(incom.data.find_h5_files(paths), **incom.data.dataset_kwargs(config, **kwargs))


def make_env(task: str, *, n_points: int = 1024, sampling=None, render: bool = True, **_):
    """The oracle env as ``incom.envs.make`` builds its own: state-only unless the policy reads a camera."""
    from incom.envs import MAX_EPISODE_STEPS, make_raw, resolve_task
    return OracleEnv(make_raw(resolve_task(task), render=render), render=render, n_points=n_points,
                     sampling=sampling, max_episode_steps=MAX_EPISODE_STEPS)


def main() -> int:
    global KEY
    argv = sys.argv[1:]
    if argv[:1] == ["--key"]:
        if len(argv) < 2:
            raise SystemExit(f"--key needs a value, one of {sorted(KEYS)}")
        KEY, argv = argv[1], argv[2:]
        if KEY not in KEYS:
            raise SystemExit(f"--key must be one of {sorted(KEYS)}, got {KEY!r}")
    incom.data.make_dataset, incom.envs.make = make_dataset, make_env
    return cli_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
