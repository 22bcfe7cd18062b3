"""A benchmarks/ script loaded as a module for its tests (benchmarks/ is not a package); the scripted
expert's actions for the replay tests."""

import importlib.util
from pathlib import Path

BENCHMARKS = Path(__file__).parents[2] / "benchmarks"


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def expert_actions(env, seed: int, max_steps: int = 200) -> list:
    """The scripted expert's actions on a reset state-only env until its first success."""
    from incom.envs.experts import Expert
    env.reset(seed=seed)
    expert, actions = Expert(env.unwrapped), []
    while len(actions) < max_steps:
        actions.append(expert.act())
        if bool(env.step(actions[-1])[-1]["success"]):
            return actions
    raise AssertionError(f"the scripted expert did not succeed on seed {seed}")
