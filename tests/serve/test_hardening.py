"""Issue 15: one client must not stall the others; frame / image / cloud caps; Origin and token checks."""

import argparse
import logging
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
from serve_helpers import CAMERAS, IMG, make_obs
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from incom.client import PolicyClient
from incom.serve.obs import largest_obs_bytes
from incom.serve.server import PolicyServer, ServerThread, add_arguments
from incom.serve.wire import TOKEN_ENV, packb


def _latencies_ms(port: int, n: int = 15, until=lambda: True) -> list[float]:
    """Round trips of a good client: at least ``n``, and on until ``until()``."""
    with PolicyClient("127.0.0.1", port) as c:
        c.infer(make_obs())
        times = []
        while len(times) < n or not until():
            t0 = time.perf_counter()
            c.infer(make_obs())
            times.append((time.perf_counter() - t0) * 1e3)
    return times


def _collect(lines, out: list) -> None:
    for line in lines:
        out.append(line.rstrip("\n").split("\t"))


def test_a_bad_client_does_not_slow_a_good_one(server):
    """Over-cap frames are closed from their header (1009); under-cap junk is refused off the event loop.

    The good client is timed over a whole round of bad frames. Before the fix this test failed: the bomb was
    decoded on the event loop (1.7 s alone) and the good client's worst round trip was 1.3 s.
    """
    alone = _latencies_ms(server.port)
    attacker = subprocess.Popen([sys.executable, str(Path(__file__).with_name("serve_attacker.py")),
                                 str(server.port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    outcomes = []
    threading.Thread(target=_collect, args=(attacker.stdout, outcomes), daemon=True).start()
    try:
        while len(outcomes) < 3 and attacker.poll() is None:  # one round first: its start-up is no load
            time.sleep(0.01)
        loaded = _latencies_ms(server.port, until=lambda: len(outcomes) >= 6 or attacker.poll() is not None)
        assert len(outcomes) >= 6, attacker.stderr.read()
    finally:
        attacker.kill()
        attacker.wait(10)
    (med0, worst0), (med1, worst1) = ((statistics.median(t), max(t)) for t in (alone, loaded))
    print(f"good client median / worst: {med0:.2f} / {worst0:.1f} ms alone, {med1:.2f} / {worst1:.1f} ms "
          f"over {len(loaded)} requests under attack")
    assert med1 <= 2 * med0 + 20 and worst1 <= 2 * worst0 + 500, (alone, loaded)
    expect = {"over_cap": "1009", "bomb": "more than 256 maps and arrays", "huge_images": "1280 px a side"}
    for kind, outcome in outcomes[:6]:
        assert expect[kind] in outcome, (kind, outcome)


def test_frame_cap_fits_the_largest_observation_and_is_in_the_metadata(server, policy):
    s = server.server
    largest = largest_obs_bytes(len(CAMERAS), s.max_image_side, s.max_points, 10, 13)
    assert largest < s.max_frame_bytes < 4 * largest and s.max_image_side == 1280
    with PolicyClient("127.0.0.1", server.port) as c:
        assert {k: c.metadata[k] for k in s.limits()} == s.limits()
        side = s.max_image_side  # a camera-sized image (the policy resizes) fits in a frame
        obs = dict(make_obs(), images=np.zeros((len(CAMERAS), 3, side, side), np.uint8))
        assert len(packb(obs)) < s.max_frame_bytes and c.infer(obs)["actions"].shape == (4, 13)
    small = PolicyServer(policy, max_frame_bytes=2**20, max_image_side=IMG)
    bigger = PolicyServer(policy, max_image_side=4000)
    assert small.max_frame_bytes == 2**20 and bigger.max_frame_bytes > 8 * s.max_frame_bytes


def test_oversized_images_and_clouds_are_refused_by_name(server):
    s = server.server
    side, n = s.max_image_side, s.max_points
    wide = np.zeros((3, IMG, side + 1), np.uint8)
    cases = [(dict(make_obs(), images={c: wide for c in CAMERAS}), f"limited to {side} px"),
             (dict(make_obs(), depth=np.zeros((len(CAMERAS), side + 1, IMG), np.float32)), "obs['depth']"),
             (dict(make_obs(), point_cloud=np.zeros((n + 1, 3), np.float32)), f"more than the limit {n}")]
    with PolicyClient("127.0.0.1", server.port) as c:
        for obs, needle in cases:
            reply = c.send_raw(packb(obs))
            assert needle in reply.get("error", ""), (needle, reply)
        assert c.infer(dict(make_obs(), point_cloud=np.zeros((n, 3), np.float32)))["actions"].shape == (4, 13)


def _status(port: int, **kw) -> int:
    """101 when the handshake is accepted, else the HTTP status the server refused it with."""
    try:
        with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=10, **kw):
            return 101
    except InvalidStatus as e:
        return e.response.status_code


def test_cross_origin_handshakes_are_refused_unless_allowed(policy):
    with ServerThread(PolicyServer(policy), allow_origins=("http://robot-ui.local",)) as t:
        assert _status(t.port) == 101  # robot-side clients send no Origin
        assert _status(t.port, origin="http://evil.example") == 403
        assert _status(t.port, origin="http://robot-ui.local") == 101


def test_token_is_required_when_set_and_healthz_stays_open(policy, monkeypatch):
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    with ServerThread(PolicyServer(policy), token="s3cret") as t:
        assert _status(t.port) == 401
        assert _status(t.port, additional_headers={"Authorization": "Bearer wrong"}) == 401
        assert _status(t.port, additional_headers={"Authorization": "Api-Key s3cret"}) == 101  # openpi form
        with PolicyClient("127.0.0.1", t.port, token="s3cret") as c:
            assert c.infer(make_obs())["actions"].shape == (4, 13)
        monkeypatch.setenv(TOKEN_ENV, "s3cret")
        with PolicyClient("127.0.0.1", t.port) as c:
            assert c.metadata["action_dim"] == 13
        assert urllib.request.urlopen(f"http://127.0.0.1:{t.port}/healthz", timeout=5).status == 200


def _warns_of_no_token(policy, caplog, **options) -> bool:
    caplog.clear()
    server = PolicyServer(policy)
    with caplog.at_level(logging.WARNING, logger="incom.serve"), ServerThread(server, "0.0.0.0", **options):
        pass
    return "without a token" in caplog.text


def test_non_loopback_bind_without_token_warns_and_cli_reads_the_token_env(policy, caplog, monkeypatch):
    assert _warns_of_no_token(policy, caplog) and not _warns_of_no_token(policy, caplog, token="x")
    monkeypatch.setenv(TOKEN_ENV, "from-env")
    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--run", "r", "--allow-origin", "http://a", "--allow-origin", "http://b"])
    assert args.token == "from-env" and args.allow_origin == ["http://a", "http://b"]

