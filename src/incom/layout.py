"""Action layouts: which action dimensions drive the mobile base and which the arm(s)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class ActionLayout:
    """Names the action vector's parts.

    `absolute` lists the dimensions whose action is an absolute command (a joint or gripper target); every
    other dimension is already a per-step increment (joint delta, base velocity). IDPPM's kinematic activity
    uses the action itself for increments and the step-to-step difference for absolute dims (paper Eq. 2,
    "action increments").
    """

    name: str
    dim: int
    base: tuple[int, ...]
    names: tuple[str, ...] = field(default=())
    absolute: tuple[int, ...] = ()
    # Bounds used to normalise actions to [-1, 1]; None means "fit from the dataset".
    low: tuple[float, ...] | None = None
    high: tuple[float, ...] | None = None

    def __post_init__(self):
        if not self.base or any(not 0 <= i < self.dim for i in self.base):
            raise ValueError(f"layout {self.name!r}: base indices {self.base} out of range "
                             f"for dim {self.dim}")
        if any(not 0 <= i < self.dim for i in self.absolute):
            raise ValueError(f"layout {self.name!r}: absolute indices {self.absolute} out of range "
                             f"for dim {self.dim}")
        if len(set(self.base)) != len(self.base):
            raise ValueError(f"layout {self.name!r}: repeated base indices {self.base}")
        if self.names and len(self.names) != self.dim:
            raise ValueError(f"layout {self.name!r}: {len(self.names)} names for {self.dim} dims")
        for b in (self.low, self.high):
            if b is not None and len(b) != self.dim:
                raise ValueError(f"layout {self.name!r}: bounds of length {len(b)} for {self.dim} dims")

    @property
    def arm(self) -> tuple[int, ...]:
        return tuple(i for i in range(self.dim) if i not in self.base)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ActionLayout:
        d = dict(d)
        for k in ("base", "names", "absolute", "low", "high"):
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        return cls(**d)


FETCH = ActionLayout(
    name="fetch",
    dim=13,
    base=(11, 12),
    names=tuple(f"arm_{i}" for i in range(7))
    + ("gripper", "head_pan", "head_tilt", "torso", "base_vx", "base_wz"),
    absolute=(7,),
    low=(-1.0,) * 13,
    high=(1.0,) * 13,
)
"""ManiSkill-HAB Fetch, pd_joint_delta_pos: arm 0:7, gripper 7 (an absolute finger target), head+torso 8:11,
base velocity 11:13."""

COBOT_MAGIC = ActionLayout(
    name="cobot_magic",
    dim=16,
    base=(14, 15),
    names=tuple(f"left_{i}" for i in range(6)) + ("left_gripper",)
    + tuple(f"right_{i}" for i in range(6)) + ("right_gripper", "base_v", "base_w"),
    absolute=tuple(range(14)),
)
"""AgileX Cobot-Magic: two 7-D absolute joint commands (6 joints + gripper each), then base linear/angular
velocity."""

LAYOUTS = {lay.name: lay for lay in (FETCH, COBOT_MAGIC)}


def get_layout(name: str) -> ActionLayout:
    if name not in LAYOUTS:
        raise ValueError(f"unknown action layout {name!r}; known: {sorted(LAYOUTS)}")
    return LAYOUTS[name]
