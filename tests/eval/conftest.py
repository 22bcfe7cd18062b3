import sys
from pathlib import Path

# The fake policy/env/dataset live with the trainer tests; both suites share them.
sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
import pytest
import torch
import train_fakes


@pytest.fixture
def forward_policy(monkeypatch):
    """A test_mlp whose chunk always drives action[0] = +1 (the fake reach then succeeds in 3-8 steps)."""
    train_fakes.install(monkeypatch)
    torch.manual_seed(0)
    policy = train_fakes.MLPPolicy(train_fakes.MLPConfig())
    last = policy.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        last.bias.view(policy.config.horizon, -1)[:, 0] = 1.0
    return policy.eval()


@pytest.fixture(scope="module")
def env(request):
    """A state-only HabLite env of the test module's ``TASK``, shared by its tests."""
    from incom.envs import make_raw
    e = make_raw(request.module.TASK, render=False)
    yield e
    e.close()
