"""Typed dataclass configs: the base every policy config extends, and JSON round trips."""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field

from incom.batch import BatchSpec
from incom.layout import ActionLayout, get_layout


@dataclass
class PolicyConfig:
    """What every policy shares: the robot's action layout, horizons, cameras and proprio size."""

    layout: str = "fetch"
    horizon: int = 8  # Tp, paper App. "Policy Implementation Details"
    history: int = 8  # H
    cameras: tuple[str, ...] = ("fetch_head", "fetch_hand")
    proprio_dim: int = 32
    seed: int = 0

    @property
    def action_layout(self) -> ActionLayout:
        return get_layout(self.layout)

    @property
    def action_dim(self) -> int:
        return self.action_layout.dim

    def batch_spec(self) -> BatchSpec:
        return BatchSpec(action_dim=self.action_dim, horizon=self.horizon, history=self.history,
                         proprio_dim=self.proprio_dim, cameras=tuple(self.cameras))


def point_count(config, default: int = 1024) -> int:
    """Points per cloud a policy reads: ``points.n_points`` (InCoM), else ``n_points``, else ``default``."""
    nested = getattr(getattr(config, "points", None), "n_points", None)
    return int(nested or getattr(config, "n_points", default))


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(cls, d: dict):
    """Build dataclass ``cls`` from a (JSON) dict, recursing into nested dataclasses; unknown keys are errors."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config field(s) {sorted(unknown)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in d.items():
        typ = hints[key]
        if dataclasses.is_dataclass(typ) and isinstance(value, dict):
            value = from_dict(typ, value)
        elif typing.get_origin(typ) is tuple and isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def replace(cfg, **overrides):
    """``dataclasses.replace`` that also accepts dotted keys for nested configs (``"vision.preset"``)."""
    nested: dict[str, dict] = {}
    flat = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[key] = value
    for head, sub in nested.items():
        flat[head] = replace(getattr(cfg, head), **sub)
    return dataclasses.replace(cfg, **flat)


def parse_overrides(items: list[str]) -> dict:
    """``--set key=value`` items -> {key: value}; values are JSON where they parse, bare strings otherwise."""
    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw  # bare strings need no JSON quotes
    return out


__all__ = ["PolicyConfig", "field", "from_dict", "parse_overrides", "point_count", "replace", "to_dict"]
