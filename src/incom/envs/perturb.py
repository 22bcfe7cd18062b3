"""DART-style perturbed demos (Laskey et al. 2017, "DART: Noise Injection for Robust Imitation Learning").

While collecting, the env executes the expert's action plus occasional *bursts* of a constant base-velocity
offset; the demo records the expert's own (clean) action for the state it is in. The demos then show how to
recover from the drift a learned policy makes, which plain demos never visit (behaviour cloning's compounding
error). Bursts on the base only: joint noise on the arm would keep the scripted expert's 0.02 rad arrival test
from ever passing; and only while the expert can still correct in time (``Expert.recoverable``): with a
200-step limit and ~150-step demos, bursts during the drawer push or the last centimetres of an arrival turned
half the demos into time-outs (3 of 6 kept in a first try). A constant offset over a burst is used because
white noise averages out.

:class:`StopSpread` is the other kind: the expert stops its base off its nominal pre-manipulation pose by a
random offset per episode and plans its reach from there, so the demos show the arm reaching the object from
the range of base poses a learned base ends in (the expert alone always stops within ~2 cm of its mark, so its
arm never learns to compensate a base that does not).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from incom.layout import FETCH


@dataclass
class BaseBursts:
    scale: float  # std of a burst's offset, in normalised action units (base +-1 = +-1 m/s, +-pi rad/s)
    rate: float = 0.05  # probability per step that a burst starts
    length: int = 5  # steps per burst

    def __post_init__(self):
        if not (self.scale >= 0 and 0 <= self.rate <= 1 and self.length >= 1):
            raise ValueError(f"perturbation needs scale >= 0, 0 <= rate <= 1, length >= 1; "
                             f"got {asdict(self)}")
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.rng, self.left, self.offset = np.random.default_rng(seed), 0, np.zeros(len(FETCH.base))

    def __call__(self, action: np.ndarray) -> np.ndarray:
        """The action to execute for the expert's ``action`` (which is what the demo records)."""
        if self.scale == 0:
            return action
        if self.left == 0 and self.rng.random() < self.rate:
            self.left, self.offset = self.length, self.rng.normal(0.0, self.scale, len(FETCH.base))
        out = np.array(action, dtype=np.float64)
        if self.left:
            out[list(FETCH.base)] += self.offset
            self.left -= 1
        return np.clip(out, -1.0, 1.0)

    def describe(self) -> dict:
        return {"kind": "base_bursts", **asdict(self)}


@dataclass
class StopSpread:
    lateral: float  # m: the base goal moves uniformly within +-lateral sideways (the base frame's y)
    along: float  # m: and within +-along towards/away from the target (x)

    def __post_init__(self):
        if not (0 <= self.lateral < 1 and 0 <= self.along < 1):
            raise ValueError(f"stop spread needs 0 <= lateral, along < 1 m; got {asdict(self)}")

    def offset(self, seed: int) -> np.ndarray:
        """The episode's (along, lateral) offset in metres, the same for the same seed."""
        u = np.random.default_rng([seed, 1]).uniform(-1.0, 1.0, 2)  # its own stream: not the bursts'
        return u * [self.along, self.lateral]

    def describe(self) -> dict:
        return {"kind": "stop_spread", **asdict(self)}
