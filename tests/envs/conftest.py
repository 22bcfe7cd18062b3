"""One simulator per task per test session: start-up (shader set-up, scene build) is paid once per process."""

import pytest


@pytest.fixture(scope="session")
def lite_env():
    """``lite_env(task, render=True)`` -> a cached ``IncomEnv``; all envs are closed at session end."""
    import incom.envs as E

    cache = {}

    def get(task: str, render: bool = True):
        if (task, render) not in cache:
            cache[task, render] = E.make(task, render=render)
        return cache[task, render]

    yield get
    for env in cache.values():
        env.close()
