"""Test-only stand-ins: a tiny registered policy, a synthetic demo folder reader, and a scripted fake env.

``install(monkeypatch)`` registers policy ``test_mlp`` and points ``incom.data.make_dataset`` and
``incom.envs.make`` at the fakes (undone with the monkeypatch); ``train_runner.py`` installs them for good
in its subprocess. Importing this module changes nothing, so other tests in the session see the real code.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import ConcatDataset, Dataset

import incom.data
import incom.envs
from incom.batch import BatchSpec
from incom.config import PolicyConfig
from incom.policies.base import _REGISTRY, Policy, register_policy
from incom.testing import random_batch


@dataclass
class MLPConfig(PolicyConfig):
    hidden: int = 32
    proprio_dim: int = 8
    history: int = 4
    sleep_s: float = 0.0  # slows each training step so a test can kill the run mid-way

    def batch_spec(self) -> BatchSpec:
        return BatchSpec(action_dim=self.action_dim, horizon=self.horizon, history=self.history,
                         proprio_dim=self.proprio_dim, cameras=tuple(self.cameras),
                         needs_points=False, needs_images=False)


class MLPPolicy(Policy):
    """Proprio + history -> action chunk; noise and dropout in training so resume must restore the RNG."""

    config_class = MLPConfig

    def __init__(self, config: MLPConfig):
        super().__init__(config)
        c = config
        self.net = nn.Sequential(nn.Linear(c.proprio_dim + c.history * c.action_dim, c.hidden), nn.ReLU(),
                                 nn.Dropout(0.1), nn.Linear(c.hidden, c.horizon * c.action_dim))
        self.gate = nn.Linear(c.proprio_dim, 3)

    def _features(self, batch):
        s = self.normalizer.normalize_proprio(batch["proprio"])
        return s, torch.cat([s, batch["action_history"].flatten(1)], 1)

    def forward(self, batch):
        time.sleep(self.config.sleep_s)
        self.validate(batch, train=True)
        s, x = self._features(batch)
        x = x + 0.01 * torch.randn_like(x)
        pred = self.net(x).view(-1, self.config.horizon, self.config.action_dim)
        target = self.normalizer.normalize_action(batch["actions"])
        flow = ((pred - target) ** 2).mean()
        w_t = self.gate(s).softmax(-1)
        scale = -(w_t * w_t.clamp_min(1e-8).log()).sum(-1).mean()
        return flow + 0.01 * scale, {"loss/flow": flow.detach(), "loss/scale": scale.detach(),
                                     "w_t": w_t.detach()}

    def _predict_chunk(self, obs, generator=None):
        s, x = self._features(obs)
        self.last_scale_weights = self.gate(s).softmax(-1)
        pred = self.net(x).view(-1, self.config.horizon, self.config.action_dim)
        return self.normalizer.unnormalize_action(pred.clamp(-1, 1))


class SyntheticDemos(Dataset):
    """``n`` samples in the batch schema (no batch dim) from ``random_batch``, seeded by the folder's json."""

    def __init__(self, folder: Path, config: PolicyConfig):
        meta_path = Path(folder) / "synthetic.json"
        if not meta_path.is_file():
            raise ValueError(f"{folder}: no synthetic.json")
        meta = json.loads(meta_path.read_text())
        b = random_batch(meta["n"], N=16, V=1, img=8, A=config.action_dim, S=config.proprio_dim,
                         H=config.history, Tp=config.horizon, seed=meta["seed"])
        self.items = {k: v for k, v in b.items() if k in ("proprio", "action_history", "history_mask",
                                                         "actions", "action_mask")}
        self.n = meta["n"]

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {k: v[i] for k, v in self.items.items()}

    def stats(self):
        a, s = self.items["actions"].flatten(0, 1), self.items["proprio"]
        return {"action_low": a.min(0).values, "action_high": a.max(0).values,
                "proprio_mean": s.mean(0), "proprio_std": s.std(0)}


class _Concat(ConcatDataset):
    def stats(self):
        parts = [d.stats() for d in self.datasets]
        n = torch.tensor([len(d) for d in self.datasets], dtype=torch.float32)[:, None]
        means = torch.stack([p["proprio_mean"] for p in parts])
        mean = (n * means).sum(0) / n.sum()
        var = ((n * (torch.stack([p["proprio_std"] for p in parts]) ** 2 + (means - mean) ** 2)).sum(0)
               / n.sum())
        return {"action_low": torch.stack([p["action_low"] for p in parts]).min(0).values,
                "action_high": torch.stack([p["action_high"] for p in parts]).max(0).values,
                "proprio_mean": mean, "proprio_std": var.sqrt()}


def make_dataset(paths, config):
    sets = [SyntheticDemos(p, config) for p in paths]
    return sets[0] if len(sets) == 1 else _Concat(sets)


def write_demo_dir(path: Path, n: int = 24, seed: int = 0) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / "synthetic.json").write_text(json.dumps({"n": n, "seed": seed}))
    return path


class FakeEnv:
    """A 1-D reach: proprio[0] moves by action[0] * 0.1 each step; success once it passes 0.5 (``fake_pass``:
    only while it is in (0.5, 1.5), so a policy that keeps driving succeeds once but not at the end)."""

    cameras = ("fetch_head", "fetch_hand")

    def __init__(self, task: str, seed: int = 0, n_points: int = 64, max_episode_steps: int = 30,
                 proprio_dim: int = 8):
        if task not in ("fake_reach", "fake_never", "fake_pass"):
            raise ValueError(f"unknown fake task {task!r}")
        self.task, self.max_episode_steps = task, max_episode_steps
        self.proprio_dim, self.n_points = proprio_dim, n_points
        self.rng = np.random.default_rng(seed)

    def _obs(self):
        img = np.full((2, 3, 8, 8), int(min(255, max(0, self.x * 100 + 100))), dtype=np.uint8)
        proprio = np.zeros(self.proprio_dim, dtype=np.float32)
        proprio[0] = self.x
        return {"proprio": proprio, "images": img,
                "point_cloud": self.rng.random((self.n_points, 3)).astype(np.float32)}

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)
        self.x = float(self.rng.uniform(-0.2, 0.2))
        return self._obs(), {"success": False}

    def step(self, action):
        action = np.asarray(action)
        if action.shape != (13,):
            raise ValueError(f"action shape {action.shape}")
        self.x += 0.1 * float(action[0])
        success = self.x > 0.5 and (self.task == "fake_reach" or self.task == "fake_pass" and self.x < 1.5)
        return self._obs(), 0.0, False, False, {"success": success}


def make_env(task, seed=0, n_points=64, sampling=None, render=True):
    return FakeEnv(task, seed=seed, n_points=n_points)


REAL_ENV_MAKE = getattr(incom.envs, "make", None)


def install(monkeypatch=None) -> None:
    """Register the fakes; with a pytest ``monkeypatch`` they are removed again after the test."""
    if monkeypatch is None:
        register_policy("test_mlp")(MLPPolicy)
        incom.data.make_dataset, incom.envs.make = make_dataset, make_env
        return
    monkeypatch.setitem(_REGISTRY, "test_mlp", MLPPolicy)
    MLPPolicy.name = "test_mlp"
    monkeypatch.setattr(incom.data, "make_dataset", make_dataset, raising=False)
    monkeypatch.setattr(incom.envs, "make", make_env, raising=False)


def make_env_registering(task, seed=0, n_points=64, sampling=None, render=True):
    """``make_env`` for spawned eval workers: registers ``test_mlp`` there first so the policy can load."""
    if "test_mlp" not in _REGISTRY:
        register_policy("test_mlp")(MLPPolicy)
    return make_env(task, seed=seed, n_points=n_points)
