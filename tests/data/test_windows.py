import numpy as np
import pytest

from incom.data.windows import EpisodeIndex, split_window, window_bounds


def window(actions, t, H, Tp, pad="last"):
    lo, hi = window_bounds(t, len(actions), H, Tp)
    return split_window(actions[lo:hi], t, len(actions), H, Tp, pad=pad)


def test_index_maps_flat_to_episode_step():
    idx = EpisodeIndex([3, 1, 2])
    assert len(idx) == 6
    assert [idx.locate(i) for i in range(6)] == [(0, 0), (0, 1), (0, 2), (1, 0), (2, 0), (2, 1)]
    assert idx.locate(-1) == (2, 1)
    with pytest.raises(IndexError):
        idx.locate(6)
    with pytest.raises(ValueError, match=r"episodes \[1\]"):
        EpisodeIndex([3, 0])


def test_window_in_the_middle_is_all_real():
    a = np.arange(20, dtype=np.float32)[:, None] * [1, -1]
    w = window(a, 10, 4, 3)
    np.testing.assert_array_equal(w["action_history"][:, 0], [6, 7, 8, 9])
    np.testing.assert_array_equal(w["actions"][:, 0], [10, 11, 12])
    assert w["history_mask"].all() and w["action_mask"].all()


def test_window_at_episode_start_zero_pads_history():
    a = np.arange(1, 11, dtype=np.float32)[:, None]
    w = window(a, 2, 4, 3)
    np.testing.assert_array_equal(w["action_history"][:, 0], [0, 0, 1, 2])
    np.testing.assert_array_equal(w["history_mask"], [False, False, True, True])
    w0 = window(a, 0, 4, 3)
    assert not w0["history_mask"].any() and (w0["action_history"] == 0).all()


@pytest.mark.parametrize("pad, fill", [("last", 10.0), ("zero", 0.0)])
def test_window_at_episode_end_pads_targets(pad, fill):
    a = np.arange(1, 11, dtype=np.float32)[:, None]
    w = window(a, 8, 2, 4, pad=pad)
    np.testing.assert_array_equal(w["actions"][:, 0], [9, 10, fill, fill])
    np.testing.assert_array_equal(w["action_mask"], [True, True, False, False])


def test_episode_shorter_than_window_pads_both_sides():
    a = np.array([[5.0], [6.0]], np.float32)
    w = window(a, 1, 8, 8)
    assert w["history_mask"].sum() == 1 and w["action_history"][-1, 0] == 5
    assert w["action_mask"].sum() == 1 and w["actions"][0, 0] == 6
    assert w["actions"].shape == (8, 1) and w["action_history"].shape == (8, 1)


def test_bad_arguments_raise():
    a = np.zeros((5, 2), np.float32)
    with pytest.raises(ValueError, match="step 5"):
        window_bounds(5, 5, 2, 2)
    with pytest.raises(ValueError, match="expected"):
        split_window(a, 2, 5, 2, 2)
    with pytest.raises(ValueError, match="pad"):
        window(a, 2, 2, 2, pad="edge")
