"""cobot_magic end to end: synthetic LeRobot v3 data, ``incom train`` 20 steps, ``incom serve``, a client."""

import json

import numpy as np
import pytest
import torch

from incom.cli import main as cli
from incom.client import PolicyClient
from incom.data.lerobot_v3 import LeRobotDataset
from incom.policies import available_policies
from incom.policies.base import Policy
from incom.serve.server import PolicyServer, ServerThread, resolve_policy_dir
from incom.testing.lerobot import write_synthetic_dataset

CAMS = ("cam_high", "cam_left_wrist")
POLICIES = ["serve_test_linear"] + (["incom"] if "incom" in available_policies() else [])


@pytest.fixture
def one_thread():
    """Small models on 2 shared cores: OpenMP's spinning threads cost ~10x under load (measured)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("name", POLICIES)
def test_cobot_magic_dataset_trains_20_steps_and_serves(tmp_path, name, one_thread):
    data, run = tmp_path / "data", tmp_path / "run"
    write_synthetic_dataset(data, lengths=[10, 12], action_dim=16, proprio_dim=14, cameras=CAMS,
                            image_size=56)
    assert cli(["train", "--data", str(data), "--out", str(run), "--preset", "tiny", "--policy", name,
                "--set", "layout=cobot_magic", "--set", "proprio_dim=14",
                "--set", f"cameras={json.dumps(CAMS)}",
                *(["--set", "points.n_points=256", "--set", "vision.image_size=56"] if name == "incom"
                  else []),
                "--steps", "20", "--batch-size", "2", "--num-workers", "0", "--save-every", "20",
                "--warmup", "2", "--log-every", "10"]) == 0
    policy = Policy.load(resolve_policy_dir(run))
    ds = LeRobotDataset(data, history=policy.config.history, horizon=policy.config.horizon, cameras=CAMS)
    np.testing.assert_allclose(policy.normalizer.stats()["proprio_mean"], ds.stats()["proprio_mean"],
                               rtol=1e-5)

    server = PolicyServer(policy)
    server.warmup(1)
    item = ds[15]  # episode 1, step 5: a full-ish history
    obs = {k: item[k].numpy() for k in ("images", "depth", "intrinsics", "cam_to_base", "proprio")}
    executed = item["action_history"][item["history_mask"]].numpy()
    with ServerThread(server) as t, PolicyClient("127.0.0.1", t.port) as c:
        assert c.metadata["layout"]["name"] == "cobot_magic" and c.metadata["action_dim"] == 16
        assert c.metadata["cameras"] == list(CAMS)
        assert c.metadata["point_sampling"]["sampler"] == "uniform"  # how the server fuses depth
        reply = c.infer(obs, executed_actions=executed)  # no point_cloud sent: the server fuses depth
    actions = reply["actions"]
    assert actions.shape == (policy.config.horizon, 16) and np.isfinite(actions).all()
    if name == "serve_test_linear":  # deterministic: must equal a direct call on the same history
        batch = {k: item[k][None]
                 for k in ("images", "proprio", "action_history", "history_mask", "point_cloud")}
        with torch.inference_mode():
            np.testing.assert_allclose(actions, policy.predict_action_chunk(batch)[0].numpy(), atol=1e-5)
