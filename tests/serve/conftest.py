import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from serve_helpers import CAMERAS, IMG, N_POINTS, S
from serve_stub_policy import LinearTestPolicy

from incom.config import PolicyConfig
from incom.serve.server import PolicyServer, ServerThread


@pytest.fixture
def policy():
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    return LinearTestPolicy(PolicyConfig(cameras=CAMERAS, proprio_dim=S, horizon=4, history=3)).eval()


@pytest.fixture
def server(policy):
    s = PolicyServer(policy)
    s.image_size, s.n_points = IMG, N_POINTS
    with ServerThread(s) as t:
        yield t
