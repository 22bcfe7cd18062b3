import numpy as np
import pytest

from incom.envs.perturb import BaseBursts, StopSpread
from incom.layout import FETCH


def run(p, seed, n=400):
    p.reset(seed)
    a = np.linspace(-0.5, 0.5, 13)
    return a, np.stack([p(a) for _ in range(n)])


def test_bursts_move_only_the_base_in_constant_runs_and_repeat_per_seed():
    p = BaseBursts(0.3, rate=0.05, length=5)
    a, out = run(p, 0)
    diff = out - a
    arm = list(FETCH.arm)
    assert np.all(diff[:, arm] == 0)
    moved = np.any(diff != 0, axis=1)
    assert 0.05 < moved.mean() < 0.5  # ~ rate * length / (1 + rate * length) of the steps
    starts = np.flatnonzero(moved & ~np.r_[False, moved[:-1]])
    for s in starts[:-1]:  # each burst is one constant offset for (a multiple of) `length` steps
        run_len = np.argmin(moved[s:]) if not moved[s:].all() else len(moved) - s
        assert run_len % 5 == 0
    assert np.all(np.abs(out) <= 1)
    np.testing.assert_array_equal(run(p, 0)[1], out)
    assert not np.array_equal(run(p, 1)[1], out)


def test_zero_scale_is_the_expert_and_bad_settings_are_named():
    a, out = run(BaseBursts(0.0), 0, n=20)
    assert np.all(out == a)
    with pytest.raises(ValueError, match="scale >= 0"):
        BaseBursts(-1.0)
    with pytest.raises(ValueError, match="length >= 1"):
        BaseBursts(0.3, length=0)


def test_stop_spread_offsets_stay_in_their_box_repeat_per_seed_and_bad_settings_are_named():
    spread = StopSpread(0.12, 0.06)
    offsets = np.stack([spread.offset(s) for s in range(200)])
    assert np.all(np.abs(offsets[:, 0]) <= 0.06) and np.all(np.abs(offsets[:, 1]) <= 0.12)
    assert np.abs(offsets[:, 1]).max() > 0.1 and np.abs(offsets[:, 0]).max() > 0.05  # the box is used
    np.testing.assert_array_equal(spread.offset(7), offsets[7])
    assert not np.array_equal(offsets[7], offsets[8])
    np.testing.assert_array_equal(StopSpread(0.0, 0.0).offset(3), [0.0, 0.0])
    with pytest.raises(ValueError, match="stop spread"):
        StopSpread(-0.1, 0.0)
    with pytest.raises(ValueError, match="stop spread"):
        StopSpread(0.1, float("nan"))
