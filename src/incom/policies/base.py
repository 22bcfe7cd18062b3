"""The policy interface (LeRobot style) and a name registry the CLI, trainer and server use."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from abc import ABC, abstractmethod
from pathlib import Path
from typing import ClassVar

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from incom.batch import Batch, cast_floats, validate_batch
from incom.config import PolicyConfig, from_dict, replace, to_dict
from incom.normalize import Normalizer

_REGISTRY: dict[str, type[Policy]] = {}
CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"


def register_policy(name: str):
    def deco(cls):
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(f"policy name {name!r} registered twice")
        cls.name = name
        _REGISTRY[name] = cls
        return cls
    return deco


def policy_class(name: str) -> type[Policy]:
    import incom.policies  # noqa: F401  (fills the registry)
    if name not in _REGISTRY:
        raise ValueError(f"unknown policy {name!r}; known: {sorted(_REGISTRY)}")
    return _REGISTRY[name]


def available_policies() -> list[str]:
    import incom.policies  # noqa: F401
    return sorted(_REGISTRY)


class NonFiniteActionError(ValueError):
    """A policy computed NaN/Inf actions; raised instead of returning them (a robot must never get one)."""


class Policy(nn.Module, ABC):
    """``forward(batch) -> (loss, logs)``, ``predict_action_chunk(obs) -> (B, Tp, A)`` in robot units.

    Subclasses implement ``_predict_chunk``; ``predict_action_chunk`` is the one inference path (validation,
    dtype cast, finiteness check) and may not be overridden. ``forward`` starts with ``prepare_batch``.
    """

    name: ClassVar[str]
    config_class: ClassVar[type[PolicyConfig]] = PolicyConfig

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "predict_action_chunk" in vars(cls):
            raise TypeError(f"{cls.__name__} overrides predict_action_chunk; implement _predict_chunk "
                            "instead (the base method validates the obs and refuses non-finite actions)")

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = config
        self.layout = config.action_layout
        self.normalizer = Normalizer(config.action_dim, config.proprio_dim)

    @classmethod
    def from_preset(cls, preset: str = "tiny", **overrides) -> Policy:
        from incom.config import replace
        return cls(replace(cls.preset_config(preset), **overrides))

    @classmethod
    def preset_config(cls, preset: str) -> PolicyConfig:
        return cls.config_class()

    @classmethod
    def prepare_loaded_config(cls, cfg: PolicyConfig) -> PolicyConfig:
        """Adjust a saved config before rebuilding (e.g. drop paths to pretrained weights)."""
        return cfg

    def validate(self, batch: Batch, *, train: bool = False) -> int:
        """Check ``batch`` against ``config.batch_spec()`` (ValueError naming the field); return its size."""
        return validate_batch(batch, self.config.batch_spec(), train=train)

    def prepare_batch(self, batch: Batch, *, train: bool = False) -> Batch:
        """``batch`` validated, float tensors in the model's dtype (a new dict; the caller's is untouched)."""
        self.validate(batch, train=train)
        dtype = next((p.dtype for p in self.parameters() if p.is_floating_point()), torch.float32)
        return cast_floats(batch, dtype)

    @abstractmethod
    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict]:
        """Training loss (scalar tensor) and a dict of floats/tensors to log."""

    @torch.no_grad()
    def predict_action_chunk(self, obs: Batch, generator: torch.Generator | None = None,
                             **options) -> torch.Tensor:
        """(B, Tp, A) actions in the robot's units from ``_predict_chunk`` on the prepared ``obs``.

        Raises ValueError naming the field for a bad ``obs``, and NonFiniteActionError rather than return a
        NaN/Inf action. ``options`` are policy-specific sampling inputs (InCoM: ``noise``)."""
        actions = self._predict_chunk(self.prepare_batch(obs), generator, **options)
        if not torch.isfinite(actions).all():
            raise NonFiniteActionError(f"{type(self).__name__} computed non-finite actions for this "
                                       "observation; check that its inputs are in the units the policy was "
                                       "trained on")
        return actions

    @abstractmethod
    def _predict_chunk(self, obs: Batch, generator: torch.Generator | None, **options) -> torch.Tensor:
        """(B, Tp, A) actions for a validated ``obs`` whose floats are in the model's dtype; no grad."""

    def reset(self) -> None:
        """Forget per-episode state (none by default)."""

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def optimizer_groups(self, lr: float) -> list[dict]:
        """The trainable parameters as optimiser param groups at ``lr`` (a policy may give a part its own)."""
        return [{"params": [p for p in self.parameters() if p.requires_grad], "lr": lr}]

    def set_normalization(self, stats: dict) -> None:
        self.normalizer.fit(stats, self.layout)

    # --- persistence -------------------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> Path:
        """Write config.json + model.safetensors into ``directory`` atomically (temp dir, then rename)."""
        directory = Path(directory)
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
        try:
            meta = {"policy": self.name, "config": to_dict(self.config)}
            (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=2))
            state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
            save_file(state, str(tmp / WEIGHTS_FILE))
            _replace_dir(tmp, directory)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike, map_location: str | torch.device = "cpu",
             overrides: dict | None = None) -> Policy:
        """Load any registered policy saved by ``save``; raises ValueError on missing/corrupt files.

        ``overrides`` (dotted config keys) change inference settings, e.g. ``{"flow_temperature": 0}``; one
        that changes the architecture fails the weight check below with the mismatching keys named."""
        directory = Path(directory)
        meta = read_policy_meta(directory)
        klass = policy_class(meta["policy"])
        if cls is not Policy and not issubclass(klass, cls):
            raise ValueError(f"{directory} holds a {meta['policy']!r} policy, not {cls.__name__}")
        config = klass.prepare_loaded_config(from_dict(klass.config_class, meta["config"]))
        if overrides:
            try:
                config = replace(config, **overrides)
            except TypeError as e:  # dataclasses.replace names the unknown field
                raise ValueError(f"cannot override the {meta['policy']!r} config: {e}") from None
        policy = klass(config)
        try:
            state = load_file(str(directory / WEIGHTS_FILE))
        except Exception as e:  # safetensors raises several types for truncated/corrupt files
            raise ValueError(f"cannot read weights {directory / WEIGHTS_FILE}: {e}") from e
        try:
            missing, unexpected = policy.load_state_dict(state, strict=False)
        except RuntimeError as e:  # tensor shape mismatches
            raise ValueError(f"{directory / WEIGHTS_FILE} does not match the config: {e}") from None
        if missing or unexpected:
            raise ValueError(f"{directory / WEIGHTS_FILE} does not match the config: "
                             f"missing {missing[:5]}, unexpected {unexpected[:5]}")
        return policy.to(map_location).eval()


def read_policy_meta(directory: Path) -> dict:
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise ValueError(f"{directory} is not a saved policy (no {CONFIG_FILE})")
    try:
        meta = json.loads(path.read_text())
        meta["policy"], meta["config"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"corrupt policy config {path}: {e}") from e
    return meta


def _replace_dir(src: Path, dst: Path) -> None:
    """Move ``src`` to ``dst``; an existing ``dst`` is swapped out first and removed only afterwards."""
    old = None
    if dst.exists():
        old = dst.with_name(f".{dst.name}.old-{os.getpid()}")
        os.replace(dst, old)
    os.replace(src, dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
