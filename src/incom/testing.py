"""Synthetic batches in the shared schema, for tests and benchmarks (no simulator, no files)."""

from __future__ import annotations

import math

import torch

from incom.batch import Batch, BatchSpec


def camera_rig(B: int, V: int, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics (90° FOV) and cam_to_base (OpenCV axes) for V cameras 1.2 m up, looking forward and down."""
    f = W / 2 / math.tan(math.radians(45))
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    # OpenCV camera: x right, y down, z forward -> base: x forward, y left, z up; then tilt 30° down.
    R0 = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    tilt = math.radians(30)
    Ry = torch.tensor([[math.cos(tilt), 0, math.sin(tilt)], [0, 1, 0], [-math.sin(tilt), 0, math.cos(tilt)]])
    T = torch.eye(4)
    T[:3, :3] = Ry @ R0
    T[:3, 3] = torch.tensor([0.0, 0.0, 1.2])
    rigs = []
    for v in range(V):
        Tv = T.clone()
        Tv[1, 3] = 0.1 * v  # views side by side
        rigs.append(Tv)
    return K.expand(B, V, 3, 3).clone(), torch.stack(rigs).expand(B, V, 4, 4).clone()


_MICRO_INCOM = {"dim": 64, "decoder_blocks": 2, "decoder_heads": 4, "flow_steps": 2, "vision.hidden_size": 48,
                "vision.num_heads": 2, "vision.num_layers": 3, "vision.levels": (1, 2, 3), "vision.image_size": 28,
                "points.channels": (8, 16, 32), "points.max_tokens": 32, "points.voxel_size": 0.1}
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
    g = torch.Generator().manual_seed(seed)
    K, cam_to_base = camera_rig(B, V, img, img)
    batch = {
        "point_cloud": torch.rand(B, N, 3, generator=g) * torch.tensor([2.0, 2.0, 1.5]) - torch.tensor([0, 1.0, 0]),
        "point_rgb": torch.rand(B, N, 3, generator=g),
        "point_mask": torch.ones(B, N, dtype=torch.bool),
        "images": torch.randint(0, 256, (B, V, 3, img, img), generator=g, dtype=torch.uint8),
        "depth": 0.5 + 2.0 * torch.rand(B, V, img, img, generator=g),
        "intrinsics": K,
        "cam_to_base": cam_to_base,
        "proprio": torch.randn(B, S, generator=g),
        "action_history": torch.rand(B, H, A, generator=g) * 2 - 1,
        "history_mask": torch.ones(B, H, dtype=torch.bool),
    }
    batch["point_mask"][:, N - N // 8:] = False  # some padding, as real clouds have
    batch["history_mask"][0, : H // 2] = False  # an episode start
    if with_targets:
        batch["actions"] = torch.rand(B, Tp, A, generator=g) * 2 - 1
        batch["action_mask"] = torch.ones(B, Tp, dtype=torch.bool)
    return batch


def spec_batch(spec: BatchSpec, B: int = 2, *, img: int = 56, N: int = 256, seed: int = 0,
               with_targets: bool = True) -> Batch:
    """``random_batch`` sized by ``spec`` (A, S, V, H, Tp); ``img`` / ``N`` are free (policies resize, pool)."""
    return random_batch(B, N=N, V=len(spec.cameras), img=img, A=spec.action_dim, S=spec.proprio_dim or 32,
                        H=spec.history, Tp=spec.horizon, seed=seed, with_targets=with_targets)
