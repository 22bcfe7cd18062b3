"""Fuzz the input contract: seeded one-field mutations of a valid batch, for every built-in policy.

Every case either predicts finite float32 actions of shape (B, Tp, A) or raises a ValueError naming a field
(or "batch is empty"); never another exception, never NaN, never the non-finite-output backstop. Dropping a
field is an error exactly when the spec needs it; a float field in another float dtype is cast, not refused.
"""

from __future__ import annotations

import random
from typing import NamedTuple

import pytest
import torch

from incom.batch import OBS_KEYS, TARGET_KEYS
from incom.policies.base import NonFiniteActionError
from incom.testing import builtin_policies, small_policy, spec_batch

CASES = 100
DROP = object()  # a mutation's result meaning "remove the field"
PER_CAMERA = ("images", "depth", "intrinsics", "cam_to_base")
PER_POINT = ("point_cloud", "point_rgb", "point_mask")


def _at_random(rng: random.Random, t: torch.Tensor, value: float) -> torch.Tensor:
    out = t.clone().flatten()
    out[rng.randrange(out.numel())] = value
    return out.view_as(t)


def _shorter(rng: random.Random, t: torch.Tensor) -> torch.Tensor:
    d = rng.randrange(t.dim())
    return t.narrow(d, 0, max(t.shape[d] - 1, 0))


def _longer(rng: random.Random, t: torch.Tensor) -> torch.Tensor:
    d = rng.randrange(t.dim())
    return torch.cat([t, t.narrow(d, 0, min(t.shape[d], 1))], d) if t.shape[d] else t


ANY = {
    "drop": lambda rng, t: DROP,
    "float64": lambda rng, t: t.double(),
    "float16": lambda rng, t: t.half(),
    "int64": lambda rng, t: t.long(),
    "bool": lambda rng, t: t.bool(),
    "uint8": lambda rng, t: t.to(torch.uint8),
    "extra leading dim": lambda rng, t: t[None],
    "extra trailing dim": lambda rng, t: t[..., None],
    "one dim fewer": lambda rng, t: t[..., 0],
    "a dim shorter": _shorter,
    "a dim longer": _longer,
    "an empty dim": lambda rng, t: t.narrow(rng.randrange(t.dim()), 0, 0),
    "batch of one": lambda rng, t: t[:1],
    "numpy, not a tensor": lambda rng, t: t.numpy(),
    "last two dims swapped": lambda rng, t: t.transpose(-1, -2) if t.dim() >= 2 else t,
}
FLOAT = {
    "a NaN": lambda rng, t: _at_random(rng, t, float("nan")),
    "an Inf": lambda rng, t: _at_random(rng, t, float("inf")),
    "a -Inf": lambda rng, t: _at_random(rng, t, float("-inf")),
    "huge": lambda rng, t: t + 1e30,
    "large": lambda rng, t: _at_random(rng, t, 1e7),
    "zeros": lambda rng, t: torch.zeros_like(t),
    "negative": lambda rng, t: -t.abs() - 0.1,
    "x255": lambda rng, t: t * 255,
}
BOOL = {"all False": lambda rng, t: torch.zeros_like(t), "all True": lambda rng, t: torch.ones_like(t)}
WHOLE = {
    "batch size 0": lambda b: {k: v[:0] for k, v in b.items()},
    "empty point cloud (N = 0)": lambda b: {k: v[:, :0] if k in PER_POINT else v for k, v in b.items()},
    "one camera fewer": lambda b: {k: v[:, :1] if k in PER_CAMERA else v for k, v in b.items()},
}
# Mutations with one right answer: refused naming the field, or accepted (floats are cast, not refused).
REFUSED = {"numpy, not a tensor", "a NaN", "an Inf", "a -Inf", "huge", "large"}
CAST = {"float64", "float16"}


class Case(NamedTuple):
    desc: str
    key: str | None  # None: a whole-batch change
    batch: dict
    expect: str | None  # "ok", "refused", or None where either keeps the contract


def _expectation(kind: str, key: str, valid: dict, spec) -> str | None:
    if kind == "drop":
        return "refused" if key in spec.required else "ok"
    if kind in CAST and valid[key].is_floating_point():
        return "ok"
    return "refused" if kind in REFUSED else None


def mutate(rng: random.Random, valid: dict, spec) -> Case:
    if rng.random() < 0.1:
        kind = rng.choice(sorted(WHOLE))
        return Case(kind, None, WHOLE[kind](valid), "refused" if kind == "batch size 0" else None)
    key = rng.choice(sorted(valid))
    t = valid[key]
    options = {**ANY, **(FLOAT if t.is_floating_point() else BOOL if t.dtype == torch.bool else {})}
    kind = rng.choice(sorted(options))
    value = options[kind](rng, t)
    batch = {k: v for k, v in valid.items() if k != key} | ({} if value is DROP else {key: value})
    return Case(f"{key}: {kind}", key, batch, _expectation(kind, key, valid, spec))


def names_a_field(message: str) -> bool:
    return any(f"'{k}'" in message for k in OBS_KEYS + TARGET_KEYS) or "batch is empty" in message


def _judge_error(case: Case, e: ValueError) -> str | None:
    if isinstance(e, NonFiniteActionError):
        return f"validation let it through to NaN actions: {e}"
    if not names_a_field(str(e)):
        return f"ValueError naming no field: {e}"
    if case.expect == "ok":
        return f"refused, expected accepted: {e}"
    if case.expect == "refused" and case.key is not None and f"'{case.key}'" not in str(e):
        return f"refused without naming {case.key!r}: {e}"
    return None


def _judge_actions(case: Case, out: torch.Tensor, spec) -> str | None:
    if case.expect == "refused":
        return "accepted, expected a ValueError"
    want = (len(case.batch["proprio"]), spec.horizon, spec.action_dim)
    if out.shape != want or out.dtype != torch.float32 or not torch.isfinite(out).all():
        return (f"bad actions: shape {tuple(out.shape)} (want {want}), {out.dtype}, "
                f"finite {torch.isfinite(out).all()}")
    return None


def check(policy, case: Case) -> str | None:
    """None if the outcome keeps the contract, else what went wrong."""
    spec = policy.config.batch_spec()
    try:
        out = policy.predict_action_chunk(case.batch, generator=torch.Generator().manual_seed(0))
    except ValueError as e:
        return _judge_error(case, e)
    except Exception as e:  # noqa: BLE001  (any other exception breaks the contract: report it with the rest)
        return f"{type(e).__name__}: {e}"
    return _judge_actions(case, out, spec)


@pytest.mark.parametrize("name", builtin_policies())
def test_one_field_mutations_give_finite_actions_or_a_named_value_error(name):
    policy = small_policy(name)
    spec = policy.config.batch_spec()
    valid = spec_batch(spec, 2, img=32, N=64, with_targets=False)
    rng = random.Random(f"fuzz-{name}")
    cases = [mutate(rng, valid, spec) for _ in range(CASES)]
    failures = [f"{c.desc}: {problem}" for c in cases if (problem := check(policy, c))]
    assert not failures, f"{name}:\n" + "\n".join(failures)


def test_the_generator_is_seeded_and_covers_drops_dtypes_and_values():
    spec = small_policy("mlp").config.batch_spec()
    valid = spec_batch(spec, 2, img=8, N=8, with_targets=False)
    descs = [mutate(random.Random("same"), valid, spec).desc for _ in range(2)]
    assert descs[0] == descs[1]
    rng = random.Random("coverage")
    seen = {mutate(rng, valid, spec).desc.rpartition(": ")[2] for _ in range(400)}
    assert {"drop", "float64", "int64", "bool", "a NaN", "huge", "zeros", "negative", "batch size 0"} <= seen
