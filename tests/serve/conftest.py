import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from stub_policy import LinearTestPolicy  # noqa: E402

from incom.config import PolicyConfig  # noqa: E402
from incom.serve.server import PolicyServer, ServerThread  # noqa: E402

CAMERAS = ("fetch_head", "fetch_hand")
IMG, N_POINTS, S = 32, 64, 10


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


def make_obs(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": rng.integers(0, 256, (len(CAMERAS), 3, IMG, IMG), dtype=np.uint8),
            "point_cloud": rng.uniform(-1, 1, (N_POINTS, 3)).astype(np.float32),
            "proprio": rng.normal(size=S).astype(np.float32)}
