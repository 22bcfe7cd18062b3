"""Simulated environments. Importing this package must not start a renderer.

``make("pick")`` builds the embedded HAB-lite Fetch task (ManiSkill3 on CPU);
``make("mshab:tidy_house/pick")`` builds MS-HAB's own env when the ``mshab`` package and its assets are
installed. Both go through :class:`incom.envs.wrapper.IncomEnv`.
"""

from __future__ import annotations

import logging

TASKS = ("pick", "place", "open", "close", "place_wide")
GYM_IDS = {"pick": "HabLitePick-v0", "place": "HabLitePlace-v0", "open": "HabLiteOpen-v0",
           "close": "HabLiteClose-v0", "place_wide": "HabLitePlaceWide-v0"}
# The MS-HAB subtask whose success terms a task reports (place_wide: place, the goal spread over the table).
SUBTASKS = {**{t: t for t in TASKS[:4]}, "place_wide": "place"}
MAX_EPISODE_STEPS = 200
# The scripted experts' behaviour version (incom.envs.experts): demos of another version are other data, so
# incom collect will not resume their folder and benchmarks/tables.py's cells key on it. 2: open/close reach
# while driving (version 1 waited for the base to come within 0.3 m).
EXPERT_VERSION = 2
# ManiSkill's logger (its name ends in a space) and the line it logs at every RecordEpisode when mani_skill
# came from a wheel: about mani_skill's install, nothing a user can act on, once per collected episode.
MANI_SKILL_LOGGER = "mani_skill "
NOT_INSTALLED_WITH_GIT = "mani_skill is not installed with git"


def _drop_not_installed_with_git(record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith(NOT_INSTALLED_WITH_GIT)


# On the logger itself, which getLogger creates before mani_skill is imported: its other warnings still show.
logging.getLogger(MANI_SKILL_LOGGER).addFilter(_drop_not_installed_with_git)


def resolve_task(task: str) -> str:
    """"pick" or "HabLitePick-v0" -> "pick"; anything else is a ValueError listing the known names."""
    if task in GYM_IDS:
        return task
    by_id = {v: k for k, v in GYM_IDS.items()}
    if task in by_id:
        return by_id[task]
    raise ValueError(f"unknown task {task!r}; known: {list(TASKS)}, {list(GYM_IDS.values())} "
                     "or 'mshab:<task>/<subtask>'")


def make_raw(task: str, *, render: bool = True, **kw):
    """The ManiSkill gym env behind ``make`` (``RecordEpisode`` wraps it): Fetch, pd_joint_delta_pos, CPU."""
    import gymnasium as gym

    from incom.envs import scene  # noqa: F401  (registers the HabLite gym ids)
    from incom.envs.render import require_vulkan

    require_vulkan()
    kw.setdefault("obs_mode", "rgb+depth" if render else "state_dict")
    kw.setdefault("sim_backend", "physx_cpu")
    kw.setdefault("render_backend", "sapien_cpu")  # lavapipe; pass "sapien_cuda" on a GPU machine
    return gym.make(GYM_IDS[resolve_task(task)], control_mode="pd_joint_delta_pos", **kw)


def make(task: str, *, seed: int | None = None, n_points: int = 1024, render: bool = True,
         camera_size: int | None = None, sampling=None, **kw):
    """An :class:`IncomEnv` for a lite task ("pick", "HabLitePick-v0", ...) or ``"mshab:<task>/<subtask>"``.

    ``camera_size``: render every camera at S x S (ManiSkill's ``sensor_configs``) instead of its default
    size, e.g. the size a policy reads, so nothing is rendered bigger only to be resized. ``sampling``: the
    policy's ``PointSampling`` (``BatchSpec.sampling``; None = uniform)."""
    from incom.envs.wrapper import IncomEnv

    if camera_size is not None:
        if camera_size < 8:
            raise ValueError(f"camera_size must be >= 8 pixels, got {camera_size}")
        kw.setdefault("sensor_configs", {"width": camera_size, "height": camera_size})

    if task.startswith("mshab:"):
        from incom.envs.mshab import make_mshab

        raw, steps = make_mshab(task, render=render, **kw)
    else:
        raw, steps = make_raw(resolve_task(task), render=render, **kw), MAX_EPISODE_STEPS
    env = IncomEnv(raw, n_points=n_points, render=render, max_episode_steps=steps, sampling=sampling)
    if seed is not None:
        env.reset(seed=seed)
    return env
