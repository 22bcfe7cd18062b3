import numpy as np
import pytest

from incom.history import ActionHistory


def test_history_pads_front_then_rolls_oldest_first():
    h = ActionHistory(3, 2)
    hist, mask = h.arrays()
    assert not mask.any() and not hist.any()
    h.extend([[1, 1]])
    hist, mask = h.arrays()
    assert mask.tolist() == [False, False, True] and hist[-1].tolist() == [1, 1]
    h.extend(np.array([[2, 2], [3, 3], [4, 4]]))
    hist, mask = h.arrays()
    assert mask.all() and hist[:, 0].tolist() == [2, 3, 4]
    h.reset()
    assert len(h) == 0 and not h.arrays()[1].any()


def test_history_rejects_bad_actions_and_keeps_state():
    h = ActionHistory(2, 3)
    h.extend(np.ones((1, 3)))
    with pytest.raises(ValueError, match="shape"):
        h.extend(np.ones((2, 4)))
    with pytest.raises(ValueError, match="NaN"):
        h.extend(np.full((1, 3), np.nan))
    assert len(h) == 1
