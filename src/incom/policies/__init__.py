"""Policies the CLI can train; importing this package registers them by name."""

import importlib as _importlib

from incom.policies.base import Policy, available_policies, policy_class, register_policy

# Each import registers one policy name; a missing optional file must not hide the others.
for _mod in ("incom", "dp", "act", "dspv2", "wbvima", "mlp"):
    try:
        _importlib.import_module(f"incom.policies.{_mod}")
    except ModuleNotFoundError as _e:
        if _e.name != f"incom.policies.{_mod}":
            raise


def make_policy(name: str, preset: str = "tiny", **overrides) -> Policy:
    """Build a registered policy from a named preset with dotted-key overrides."""
    return policy_class(name).from_preset(preset, **overrides)


__all__ = ["Policy", "available_policies", "make_policy", "policy_class", "register_policy"]
