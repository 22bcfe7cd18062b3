"""MS-HAB adapter: ``make("mshab:<task>/<subtask>")`` builds MS-HAB's own ``<Subtask>SubtaskTrain-v0`` env.

Needs the ``mshab`` package (github.com/arth-shukla/mshab) and its ReplicaCAD rearrange assets under
``$MS_ASSET_DIR`` (default ``~/.maniskill/data``). Task plans and spawn data are looked up the way MS-HAB's
``mshab/envs/make.py`` does (``rearrange/task_plans/<task>/<subtask>/<split>/all.json`` and
``rearrange/spawn_data/<task>/<subtask>/<split>/spawn_data.pt``). The returned env is wrapped by the same
:class:`incom.envs.wrapper.IncomEnv` as the lite tasks.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

MSHAB_TASKS = ("tidy_house", "prepare_groceries", "set_table")
MSHAB_SUBTASKS = ("pick", "place", "open", "close")
MSHAB_HORIZON = 200  # MS-HAB's subtask episodes: 200 control steps at 20 Hz
INSTALL_HELP = ("MS-HAB is not installed: pip install git+https://github.com/arth-shukla/mshab (plus its "
                "ReplicaCAD / rearrange assets: see its README, ~490 GB, a CUDA GPU for its GPU sim); "
                "the embedded tasks 'pick', 'place', 'open', 'close' need none of it")


def parse_spec(spec: str) -> tuple[str, str, str]:
    """``"mshab:tidy_house/pick[@split]"`` -> (task, subtask, split); ValueError naming the bad part."""
    body = spec.removeprefix("mshab:")
    body, _, split = body.partition("@")
    task, _, subtask = body.partition("/")
    if task not in MSHAB_TASKS:
        raise ValueError(f"{spec!r}: unknown MS-HAB task {task!r}; known: {list(MSHAB_TASKS)}")
    if subtask not in MSHAB_SUBTASKS:
        raise ValueError(f"{spec!r}: unknown MS-HAB subtask {subtask!r}; known: {list(MSHAB_SUBTASKS)}")
    split = split or "train"
    if split not in ("train", "val"):
        raise ValueError(f"{spec!r}: unknown split {split!r}; known: ['train', 'val']")
    return task, subtask, split


def rearrange_dir() -> Path:
    return Path(os.environ.get("MS_ASSET_DIR", Path.home() / ".maniskill" / "data")) / \
        "scene_datasets" / "replica_cad_dataset" / "rearrange"


def make_mshab(spec: str, *, render: bool = True, **kw):
    """(raw MS-HAB gym env, horizon); a RuntimeError says what to install when mshab or assets are missing."""
    task, subtask, split = parse_spec(spec)
    if importlib.util.find_spec("mshab") is None:
        raise RuntimeError(INSTALL_HELP)
    root = rearrange_dir()
    plan_fp = root / "task_plans" / task / subtask / split / "all.json"
    spawn_fp = root / "spawn_data" / task / subtask / split / "spawn_data.pt"
    for fp in (plan_fp, spawn_fp):
        if not fp.exists():
            raise RuntimeError(f"MS-HAB asset {fp} not found: download MS-HAB's rearrange data "
                               "(see its README) or set MS_ASSET_DIR")
    import gymnasium as gym
    import mshab.envs  # noqa: F401  (registers <Subtask>SubtaskTrain-v0)
    from mshab.envs.planner import plan_data_from_file

    from incom.envs.render import require_vulkan

    require_vulkan()
    plan_data = plan_data_from_file(plan_fp)
    kw.setdefault("obs_mode", "rgb+depth" if render else "state_dict")
    kw.setdefault("sim_backend", "gpu")  # MS-HAB's scenes are built for the GPU sim
    env = gym.make(f"{subtask.capitalize()}SubtaskTrain-v0", num_envs=1, robot_uids="fetch",
                   control_mode="pd_joint_delta_pos", max_episode_steps=MSHAB_HORIZON,
                   task_plans=plan_data.plans, scene_builder_cls=plan_data.dataset,
                   spawn_data_fp=spawn_fp, **kw)
    return env, MSHAB_HORIZON
