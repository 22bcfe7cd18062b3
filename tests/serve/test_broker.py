import numpy as np
import pytest

from incom.broker import ActionChunkBroker

A, TP, HZ = 2, 6, 10.0  # 0.1 s per control tick


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


class FakeFuture:
    """Ready ``latency`` seconds after submission on the fake clock; result() blocks, advancing the clock."""

    def __init__(self, clock, latency, value):
        self.clock, self.ready_at, self.value = clock, clock() + latency, value

    def done(self) -> bool:
        return self.clock() >= self.ready_at

    def result(self):
        self.clock.t = max(self.clock.t, self.ready_at)
        return self.value


class FakeServer:
    """Chunk rows encode (request number, row): action = [request, row]."""

    def __init__(self, clock, latency):
        self.clock, self.latency, self.requests = clock, latency, []

    def submit(self, fn, obs, executed):
        return FakeFuture(self.clock, self.latency, fn(obs, executed))

    def request(self, obs, executed):
        self.requests.append((self.clock(), obs["tick"], executed.copy()))
        k = len(self.requests) - 1
        return np.stack([np.full(TP, k), np.arange(TP)], 1).astype(np.float32)


def run(latency: float, latency_guess: float, steps: int = 20):
    clock = FakeClock()
    srv = FakeServer(clock, latency)
    broker = ActionChunkBroker(srv.request, A, control_hz=HZ, latency_s=latency_guess, margin_steps=1,
                               ema=1.0, clock=clock, submit=srv.submit)
    tick = iter(range(10 ** 6))
    executed = []
    broker.run(lambda: {"tick": next(tick)}, executed.append, steps, sleep=clock.sleep)
    return broker, srv, np.array(executed), clock


def test_lead_rule_requests_early_and_never_stalls():
    broker, srv, executed, clock = run(latency=0.25, latency_guess=0.25)
    assert broker.lead_steps == 3 + 1  # ceil(0.25 s * 10 Hz) + margin
    assert broker.stalls == 0
    assert clock() == pytest.approx(0.25 + 19 / HZ)  # waited for the first chunk, then ran at control rate
    # First chunk requested at tick 0; the next when 4 actions are left, i.e. at tick 2.
    assert [r[1] for r in srv.requests[:2]] == [0, 2]
    # Chunk 1 arrives after 3 ticks (0.25 s): the 3 actions executed since its request are skipped.
    assert executed[:5].tolist() == [[0, 0], [0, 1], [0, 2], [0, 3], [0, 4]]
    assert executed[5].tolist() == [1, 3]


def test_executed_actions_reach_the_next_request_exactly_once():
    _, srv, executed, _ = run(latency=0.25, latency_guess=0.25)
    sent = np.concatenate([r[2] for r in srv.requests])
    assert sent.shape[1] == A and len(srv.requests[0][2]) == 0
    np.testing.assert_array_equal(sent, executed[: len(sent)])


def test_underestimated_latency_stalls_then_adapts():
    broker, _, executed, _ = run(latency=0.55, latency_guess=0.05, steps=30)
    assert broker.stalls >= 1
    assert broker.latency_s == pytest.approx(0.55)  # ema=1 adopts the measured round trip
    assert broker.lead_steps == 6 + 1
    assert len(executed) == 30


def test_bad_chunk_shape_is_a_value_error():
    clock = FakeClock()
    broker = ActionChunkBroker(lambda o, e: np.zeros((4, A + 1)), A, control_hz=HZ, clock=clock,
                               submit=lambda fn, *a: FakeFuture(clock, 0.0, fn(*a)))
    with pytest.raises(ValueError, match="shape"):
        broker.step({})
