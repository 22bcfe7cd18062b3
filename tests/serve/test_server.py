import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from serve_helpers import CAMERAS, IMG, make_obs

from incom.client import PolicyClient, PolicyError
from incom.history import ActionHistory
from incom.observation import observation_to_batch
from incom.serve.server import PolicyServer, resolve_policy_dir
from incom.testing import builtin_policies, small_policy


def expected(policy, obs, executed) -> np.ndarray:
    """What the policy returns for ``obs`` with the given executed-action history (direct call, no server)."""
    h = ActionHistory(policy.config.history, policy.config.action_dim)
    if len(executed):
        h.extend(np.concatenate(executed))
    batch = observation_to_batch(obs, h, policy.config.batch_spec())
    with torch.inference_mode():
        return policy.predict_action_chunk(batch)[0].numpy()


def test_round_trip_metadata_actions_and_healthz(server, policy):
    with PolicyClient("127.0.0.1", server.port) as c:
        meta = c.metadata
        assert meta["layout"]["name"] == "fetch" and meta["horizon"] == 4 and meta["history"] == 3
        assert meta["cameras"] == list(CAMERAS) and len(meta["normalizer"]["action_low"]) == 13
        obs = make_obs()
        reply = c.infer(obs)
        assert reply["actions"].shape == (4, 13) and reply["actions"].dtype == np.float32
        assert reply["server_timing"]["infer_ms"] > 0
        np.testing.assert_allclose(reply["actions"], expected(policy, obs, []), rtol=1e-6, atol=1e-6)
    body = urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5).read()
    assert body == b"ok\n"


def _bad_requests():
    good = make_obs()
    nan = dict(good, proprio=np.full_like(good["proprio"], np.nan))
    cams = {"fetch_head": good["images"][0]}
    return [
        (b"\x00not msgpack\xc1", "malformed msgpack"),
        ("a text frame", "text frame"),
        ([1, 2, 3], "must be a map"),
        (dict(good, proprio=np.zeros(3, np.float32)), "proprio"),
        (nan, "NaN"),
        (dict(good, images=cams), "missing camera"),
        (dict(good, images=good["images"][:1]), "images"),
        (dict(good, bogus=np.zeros(1)), "unknown field"),
        (dict(good, action_history=np.zeros((3, 13), np.float32)), "server keeps the history"),
        (dict(good, executed_actions=np.zeros((2, 5), np.float32)), "executed actions"),
        ({k: v for k, v in good.items() if k != "point_cloud"}, "point_cloud"),
    ]


def test_bad_frames_get_named_errors_and_the_connection_survives(server, policy):
    from incom.serve.wire import packb
    with PolicyClient("127.0.0.1", server.port) as c:
        for msg, needle in _bad_requests():
            frame = msg if isinstance(msg, (bytes, str)) else packb(msg)
            reply = c.send_raw(frame)
            assert "error" in reply and needle in reply["error"], (needle, reply)
        # Same connection still serves, and no bad request leaked into its history.
        np.testing.assert_allclose(c.infer(make_obs())["actions"], expected(policy, make_obs(), []),
                                   atol=1e-6)
    with PolicyClient("127.0.0.1", server.port) as c2:
        assert c2.infer(make_obs())["actions"].shape == (4, 13)


def test_two_concurrent_clients_keep_separate_histories(server, policy):
    rounds, results, errors = 4, {}, []
    barrier = threading.Barrier(2)

    def run(name: str, value: float):
        try:
            with PolicyClient("127.0.0.1", server.port) as c:
                executed, out = [], []
                for r in range(rounds):
                    barrier.wait(10)
                    ex = np.full((r + 1, 13), value * (r + 1), np.float32)
                    out.append(c.infer(make_obs(r), executed_actions=ex)["actions"])
                    executed.append(ex)
                results[name] = (out, executed)
        except Exception as e:  # noqa: BLE001 - surfaced in the main thread
            errors.append(e)

    threads = [threading.Thread(target=run, args=a) for a in (("a", 1.0), ("b", -2.0))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors, errors
    for name in ("a", "b"):
        out, executed = results[name]
        for r in range(rounds):
            np.testing.assert_allclose(out[r], expected(policy, make_obs(r), executed[: r + 1]), atol=1e-5)
    assert not np.allclose(results["a"][0][-1], results["b"][0][-1])


def test_reset_clears_history_and_depth_is_fused_into_points(server, policy):
    rng = np.random.default_rng(1)
    from incom.geometry import camera_rig
    K, pose = camera_rig(1, len(CAMERAS), IMG, IMG)
    obs = make_obs()
    del obs["point_cloud"]
    obs.update(depth={c: rng.uniform(0.5, 2, (IMG, IMG)).astype(np.float32) for c in CAMERAS},
               intrinsics=K[0].numpy(), cam_to_base=pose[0].numpy())
    with PolicyClient("127.0.0.1", server.port) as c:
        first = c.infer(obs)["actions"]
        moved = c.infer(obs, executed_actions=np.ones((2, 13), np.float32))["actions"]
        np.testing.assert_allclose(moved - first, 2.0, atol=1e-5)  # stub adds the history sum
        c.reset()
        np.testing.assert_allclose(c.infer(obs)["actions"], first, atol=1e-6)


def test_resolve_policy_dir_accepts_policy_dirs_and_rejects_others(tmp_path, policy):
    pol = policy.save(tmp_path / "policy")
    assert resolve_policy_dir(pol) == pol
    assert resolve_policy_dir(tmp_path) == pol  # a checkpoint-style dir holding policy/
    with pytest.raises(ValueError, match="neither a saved policy"):
        resolve_policy_dir(tmp_path / "policy" / "nothing")


def test_cli_serves_and_stops_cleanly_on_sigterm(tmp_path, policy):
    policy.save(tmp_path / "policy")
    here = Path(__file__).parent
    code = (f"import sys; sys.path.insert(0, {str(here)!r}); import serve_stub_policy; "
            "from incom.cli import main; "
            f"sys.exit(main(['serve', '--run', {str(tmp_path)!r}, '--port', '0', '--device', 'cpu']))")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        line = proc.stdout.readline()
        assert line.startswith("ready ws://"), (line, proc.stderr.read() if proc.poll() is not None else "")
        port = int(line.strip().rsplit(":", 1)[1])
        with PolicyClient("127.0.0.1", port) as c:
            assert c.infer(make_obs())["actions"].shape == (4, 13)
            with pytest.raises(PolicyError, match="proprio"):
                c.infer(dict(make_obs(), proprio=np.zeros(2, np.float32)))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
        assert "server stopped" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_event_loop_answers_while_a_slow_inference_runs(server, policy):
    fast_infer, started = server.server.infer, threading.Event()

    def slow_infer(batch):
        started.set()
        time.sleep(1.5)
        return fast_infer(batch)

    server.server.infer = slow_infer
    with PolicyClient("127.0.0.1", server.port) as slow:
        t = threading.Thread(target=slow.infer, args=(make_obs(),))
        t.start()
        assert started.wait(10)
        t0 = time.perf_counter()
        assert urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5).status == 200
        with PolicyClient("127.0.0.1", server.port) as other:  # a new connection gets its metadata at once
            assert other.metadata["action_dim"] == 13
        assert time.perf_counter() - t0 < 1.0
        t.join(10)


def test_observation_to_batch_stacks_camera_maps_casts_floats_and_refuses_history_fields(policy):
    spec, h = policy.config.batch_spec(), ActionHistory(3, 13)
    obs = dict(make_obs(), proprio=make_obs()["proprio"].astype(np.float64))
    as_map = dict(obs, images={c: obs["images"][i] for i, c in reversed(list(enumerate(CAMERAS)))})
    a, b = observation_to_batch(obs, h, spec), observation_to_batch(as_map, h, spec)
    assert all(torch.equal(a[k], b[k]) for k in a) and a["proprio"].dtype == torch.float32
    assert a["images"].shape == (1, len(CAMERAS), 3, IMG, IMG) and a["history_mask"].shape == (1, 3)
    with pytest.raises(ValueError, match="executed-action history"):
        observation_to_batch(dict(obs, history_mask=np.ones(3, bool)), h, spec)


@pytest.mark.parametrize("name", builtin_policies())
def test_every_builtin_policy_warms_up_on_its_example_batch(name):
    assert PolicyServer(small_policy(name)).warmup(1) > 0
