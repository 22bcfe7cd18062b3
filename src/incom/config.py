"""Typed dataclass configs: the base every policy config extends, type and range checks, JSON round trips.

Every field is checked against its type hint (and its ``ranged`` bounds) when a config is built, so a bad
value fails before training. Values from the command line or JSON are coerced first (``replace``,
``from_dict``); direct Python construction is not coerced.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import numbers
import types
import typing
from dataclasses import dataclass, field

from incom.batch import BatchSpec
from incom.layout import ActionLayout, get_layout

_UNIONS = (types.UnionType, typing.Union)
_NUMBERS = (int, float)  # the hints a Range applies to


class Range(typing.NamedTuple):
    """Allowed numbers: ``lo <= x <= hi`` (``lo < x`` when ``lo_open``); None = unbounded."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False

    def __contains__(self, x) -> bool:
        above = self.lo is None or (x > self.lo if self.lo_open else x >= self.lo)
        return above and (self.hi is None or x <= self.hi)

    def __str__(self) -> str:
        if self.lo is not None and self.hi is not None:
            return f"in {'(' if self.lo_open else '['}{self.lo}, {self.hi}]"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {self.lo}"
        return "" if self.hi is None else f"<= {self.hi}"


def ranged(default, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False):
    """A field with its bounds beside it (a tuple's apply to each item), checked when a config is built."""
    return field(default=default, metadata={"range": Range(lo, hi, lo_open)})


class _Scalar(typing.NamedTuple):
    accepts: typing.Callable[[object], bool]
    normalise: typing.Callable  # numpy scalars become Python ones, so the config stays JSON-able
    name: str


_SCALARS = {
    bool: _Scalar(lambda v: type(v) is bool, bool, "true or false"),
    int: _Scalar(lambda v: isinstance(v, numbers.Integral) and not isinstance(v, bool), int, "an int"),
    float: _Scalar(lambda v: isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v),
                   float, "a finite number"),
    str: _Scalar(lambda v: isinstance(v, str), str, "a string"),
    types.NoneType: _Scalar(lambda v: v is None, lambda v: v, "null"),
}


class _Mismatch(Exception):
    """A value that is not its field's type; ``check_fields`` turns it into a ValueError naming the field."""


@functools.cache
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _item_hints(args: tuple, n: int) -> tuple | None:
    """Item hints of a ``tuple[...]`` hint for ``n`` items; None if a fixed-length one has another length."""
    if args[1:] == (Ellipsis,):
        return (args[0],) * n
    return args if len(args) == n else None


def _typed(hint, value, rng: Range):
    """``value`` as a ``hint`` within ``rng`` (ints widen to float, lists become tuples); else _Mismatch."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in _UNIONS:
        return _typed_union(args, value, rng)
    if origin is tuple:
        return _typed_tuple(args, value, rng)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, hint):
            raise _Mismatch
        return check_fields(value)  # again: a nested config may have been changed after it was built
    if hint not in _SCALARS:
        raise TypeError(f"config fields of type {hint} are not supported")
    scalar = _SCALARS[hint]
    if not scalar.accepts(value) or (hint in _NUMBERS and value not in rng):
        raise _Mismatch
    return scalar.normalise(value)


def _typed_union(args: tuple, value, rng: Range):
    for arm in args:
        with contextlib.suppress(_Mismatch):
            return _typed(arm, value, rng)
    raise _Mismatch


def _typed_tuple(args: tuple, value, rng: Range) -> tuple:
    items = _item_hints(args, len(value)) if isinstance(value, tuple | list) else None
    if items is None:
        raise _Mismatch
    return tuple(_typed(h, v, rng) for h, v in zip(items, value))


def _allowed(hint, rng: Range) -> str:
    """What a field accepts, in words, for error messages."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in _UNIONS:
        return " or ".join(_allowed(a, rng) for a in args)
    if origin is tuple:
        items = [_allowed(a, rng) for a in args if a is not Ellipsis]
        return f"a tuple ({', '.join(items)}{', ...' if Ellipsis in args else ''})"
    if dataclasses.is_dataclass(hint):
        return f"a {hint.__name__}"
    return f"{_SCALARS[hint].name} {rng if hint in _NUMBERS else ''}".strip()


def check_fields(cfg):
    """Check every field of dataclass ``cfg`` against its type hint and range, normalising it in place."""
    hints = _hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value, rng = getattr(cfg, f.name), f.metadata.get("range", Range())
        try:
            object.__setattr__(cfg, f.name, _typed(hints[f.name], value, rng))
        except _Mismatch:
            raise ValueError(f"{type(cfg).__name__}.{f.name} must be {_allowed(hints[f.name], rng)}, "
                             f"got {value!r}") from None
    return cfg


class TypedConfig:
    """Dataclass mixin: the config checks its fields (``check_fields``) whenever it is built."""

    def __post_init__(self):
        check_fields(self)


@dataclass
class PolicyConfig(TypedConfig):
    """What every policy shares: the robot's action layout, horizons, cameras and proprio size."""

    layout: str = "fetch"
    horizon: int = ranged(8, lo=1)  # Tp, paper App. "Policy Implementation Details"
    history: int = ranged(8, lo=1)  # H
    cameras: tuple[str, ...] = ("fetch_head", "fetch_hand")
    proprio_dim: int = ranged(32, lo=1)
    seed: int = ranged(0, lo=0)

    @property
    def action_layout(self) -> ActionLayout:
        return get_layout(self.layout)

    @property
    def action_dim(self) -> int:
        return self.action_layout.dim

    def batch_spec(self) -> BatchSpec:
        """The policy's input contract; every policy config overrides this to state what its policy reads.

        This base one (test stubs use it) needs a point cloud and images, at no fixed size."""
        return BatchSpec(action_dim=self.action_dim, horizon=self.horizon, history=self.history,
                         proprio_dim=self.proprio_dim, cameras=tuple(self.cameras))


# --- the format of a saved policy config --------------------------------------------------------------------
# Bump CONFIG_FORMAT, with a FORMAT_CHANGES entry, when a saved config would load with another meaning under
# the same keys (a module that computes something else, a new field whose default is not the old behaviour);
# a new field whose default keeps the old behaviour (e.g. a new PointsConfig option) needs no bump.
CONFIG_FORMAT = 2
FORMAT_KEY = "config_format"  # written first in every saved policy config (``to_dict``)


class FormatChange(typing.NamedTuple):
    """What format n changed from n - 1, in the config classes named (and their subclasses); ``restore``:
    values for the top-level keys it added that give an older config its old meaning exactly (None: none
    can, such configs must be retrained)."""

    what: str
    classes: tuple[str, ...]
    restore: dict | None = None


FORMAT_CHANGES = {
    # 1: saved before formats existed (no FORMAT_KEY; InComConfig's also without token_positions).
    # 2: a missing token_positions alone would load exactly as false, but the exchange changed with it.
    2: FormatChange("DCFM's exchange attends to the other branch's whole sequence instead of its Trend Token "
                    "alone, and voxel tokens carry their position (token_positions) (commit dd7023e)",
                    ("InComConfig",)),
}


class ConfigFormatError(ValueError):
    """A saved config this incom cannot load with its meaning: an older format a change since cannot
    restore, or a newer one."""


def _saved_format(d: dict, source: str) -> tuple[int, str]:
    """(format, how it was told) of a saved config dict. One without FORMAT_KEY predates formats: 2 if it
    has ``token_positions`` (added in dd7023e with format 2's changes), else 1. Classes format 2 left alone
    (all but InComConfig) have no such key, so theirs read as 1 and load unchanged."""
    if FORMAT_KEY not in d:
        if "token_positions" in d:
            return 2, " (unversioned, with token_positions: saved after commit dd7023e)"
        return 1, " (unversioned: saved before config formats existed)"
    fmt = d[FORMAT_KEY]
    if type(fmt) is not int or fmt < 1:
        raise ConfigFormatError(f"{source}: {FORMAT_KEY} must be an int >= 1, got {fmt!r}")
    return fmt, ""


def read_saved(cls, d: dict, source: str) -> dict:
    """``d``, a saved ``cls`` config, in today's meaning: FORMAT_KEY dropped and, for each change since its
    format that concerns ``cls``, the keys that change added set to their ``restore`` values (the old
    meaning, exactly). A ConfigFormatError naming ``source`` when the format is newer than this incom's, or
    older with a change since that nothing restores (today: every InComConfig saved before dd7023e)."""
    if not isinstance(d, dict):
        raise ValueError(f"{source}: a config must be a JSON object, got {type(d).__name__}")  # noqa: TRY004
    fmt, told = _saved_format(d, source)
    if fmt > CONFIG_FORMAT:
        raise ConfigFormatError(f"{source} is in config format {fmt}, newer than this incom's "
                                f"{CONFIG_FORMAT}: upgrade incom to load it")
    names = {c.__name__ for c in cls.__mro__}
    changes = [c for n, c in sorted(FORMAT_CHANGES.items()) if n > fmt and names & set(c.classes)]
    lost = [c.what for c in changes if c.restore is None]
    if lost:
        raise ConfigFormatError(f"{source} is in config format {fmt}{told}, this incom's is "
                                f"{CONFIG_FORMAT}; since then {'; '.join(lost)}: its keys now describe "
                                "another model, so retrain it")
    out = {k: v for k, v in d.items() if k != FORMAT_KEY}
    for change in changes:
        out = {**change.restore, **out}
    return out


def to_dict(cfg) -> dict:
    """``cfg`` as a JSON-able dict; a policy config's starts with FORMAT_KEY, which loading reads."""
    d = dataclasses.asdict(cfg)
    return {FORMAT_KEY: CONFIG_FORMAT, **d} if isinstance(cfg, PolicyConfig) else d


def coerce(hint, value):
    """A command-line or JSON ``value`` converted towards ``hint`` where unambiguous; the check judges it."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in _UNIONS:
        arms = [a for a in args if a is not types.NoneType]
        return value if value is None or len(arms) != 1 else coerce(arms[0], value)
    if origin is tuple:
        return _coerce_tuple(args, value)
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return from_dict(hint, value)
    return _from_text(hint, value) if isinstance(value, str) else value


def _from_text(hint, text: str):
    """``"False"`` -> False, ``"3"`` -> 3; text that does not parse stays text (and fails the field check)."""
    if hint is bool:
        return {"true": True, "false": False}.get(text.strip().lower(), text)
    if hint in (int, float):
        with contextlib.suppress(ValueError):
            return hint(text)
    return text


def _coerce_tuple(args: tuple, value):
    """JSON lists, comma-separated text (``fetch_head``, ``a,b``), one item (``tuple[T, ...]``) -> tuples."""
    if isinstance(value, str):
        value = [part.strip() for part in value.split(",")] if value.strip() else []
    elif not isinstance(value, list | tuple) and args[1:] == (Ellipsis,):
        value = [value]
    items = _item_hints(args, len(value)) if isinstance(value, list | tuple) else None
    return value if items is None else tuple(coerce(h, v) for h, v in zip(items, value))


def _check_known(cls, keys, doing: str) -> None:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(keys) - names)
    if unknown:
        raise ValueError(f"{doing} {cls.__name__}: unknown field(s) {unknown}; known: {sorted(names)}")


def from_dict(cls, d: dict):
    """Dataclass ``cls`` from a (JSON) dict, values coerced to the declared types; unknown keys are errors.

    A policy config's dict is a saved one: ``read_saved`` reads it in today's meaning or refuses it."""
    saved = issubclass(cls, PolicyConfig)
    _check_known(cls, set(d) - {FORMAT_KEY} if saved else d, "cannot build")  # a typo is named first
    if saved:
        d = read_saved(cls, d, f"a saved {cls.__name__}")
    hints = _hints(cls)
    return cls(**{key: coerce(hints[key], value) for key, value in d.items()})


def replace(cfg, **overrides):
    """``dataclasses.replace`` with dotted keys for nested configs (``"vision.image_size"``), values coerced.

    A dict for a nested config changes only the keys it names. Unknown keys are errors.
    """
    _check_known(type(cfg), {key.partition(".")[0] for key in overrides}, "cannot override")
    raw, nested = _group(overrides)
    hints = _hints(type(cfg))
    flat = {key: coerce(hints[key], value) for key, value in raw.items()}
    for head, sub in nested.items():
        base = flat.get(head, getattr(cfg, head))
        if not dataclasses.is_dataclass(base):
            raise ValueError(f"{type(cfg).__name__}.{head} is not a nested config; cannot set {sorted(sub)}")
        flat[head] = replace(base, **sub)
    return dataclasses.replace(cfg, **flat)


def _group(overrides: dict) -> tuple[dict, dict]:
    """Overrides -> ({field: value}, {nested field: its own overrides}) from dotted keys and dict values."""
    flat, nested = {}, {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest or isinstance(value, dict):
            nested.setdefault(head, {}).update({rest: value} if rest else value)
        else:
            flat[head] = value
    return flat, nested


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


__all__ = ["CONFIG_FORMAT", "FORMAT_CHANGES", "FORMAT_KEY", "ConfigFormatError", "FormatChange",
           "PolicyConfig", "Range", "TypedConfig", "check_fields", "coerce", "field", "from_dict",
           "parse_overrides", "ranged", "read_saved", "replace", "to_dict"]
