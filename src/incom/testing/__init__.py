"""Test helpers: synthetic batches in the shared schema and small policies (no simulator, no files).

Synthetic LeRobot datasets on disk: ``incom.testing.lerobot``.
"""

from __future__ import annotations

import torch

from incom.batch import Batch, BatchSpec, example_batch

_MICRO_INCOM = {"dim": 64, "decoder_blocks": 2, "decoder_heads": 4, "flow_steps": 2,
                "vision.hidden_size": 48, "vision.num_heads": 2, "vision.num_layers": 3,
                "vision.levels": (1, 2, 3), "vision.image_size": 28, "points.channels": (8, 16, 32),
                "points.max_tokens": 32, "points.voxel_size": 0.1}
# Per built-in policy: its tiny preset shrunk further (fewer sampler steps, a micro InCoM) for fast tests.
SMALL_OVERRIDES = {"incom": _MICRO_INCOM, "dspv2": _MICRO_INCOM, "dp": {"num_inference_steps": 4},
                   "wbvima": {"num_inference_steps": 4}, "act": {}, "mlp": {"hidden": 64}}


def builtin_policies() -> list[str]:
    """Registered policies defined in ``incom.policies`` (not test or plugin stand-ins)."""
    from incom.policies import available_policies, policy_class
    return [n for n in available_policies() if policy_class(n).__module__.startswith("incom.policies.")]


def small_policy(name: str, **overrides):
    """A policy at its tiny preset with ``SMALL_OVERRIDES`` (+ ``overrides``), seeded, in eval mode."""
    from incom.policies import make_policy
    torch.manual_seed(0)
    return make_policy(name, "tiny", **{**SMALL_OVERRIDES.get(name, {}), **overrides}).eval()


def random_batch(B: int = 2, *, N: int = 256, V: int = 2, img: int = 56, A: int = 13, S: int = 32,
                 H: int = 8, Tp: int = 8, seed: int = 0, with_targets: bool = True) -> Batch:
    """``example_batch`` for V cameras with test-friendly edges: padded clouds and an episode start."""
    g = torch.Generator().manual_seed(seed)
    cameras = tuple(f"cam{v}" for v in range(V))
    spec = BatchSpec(action_dim=A, horizon=Tp, history=H, proprio_dim=S, cameras=cameras)
    batch = example_batch(spec, B, image_size=img, n_points=N, generator=g, with_targets=with_targets)
    batch["point_mask"][:, N - N // 8:] = False  # some padding, as real clouds have
    batch["history_mask"][0, : H // 2] = False  # an episode start
    return batch


def spec_batch(spec: BatchSpec, B: int = 2, *, img: int = 56, N: int = 256, seed: int = 0,
               with_targets: bool = True) -> Batch:
    """``random_batch`` sized by ``spec`` (A, S, V, H, Tp); ``img`` / ``N`` are free (policies resize,
    pool)."""
    return random_batch(B, N=N, V=len(spec.cameras), img=img, A=spec.action_dim, S=spec.proprio_dim or 32,
                        H=spec.history, Tp=spec.horizon, seed=seed, with_targets=with_targets)
