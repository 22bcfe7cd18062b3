"""Diffusion Policy baseline (Chi et al. 2023): RGB-D ResNet per camera -> FiLM-conditioned 1D UNet, DDPM.

Choices: the condition is [per-view keypoint features, proprio, action history + its mask] of the current step
(our schema has one observation frame, the history carries the past); padded future steps are noised like the
rest but excluded from the loss; no EMA here (that belongs to the training loop).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from torch import nn

from incom.batch import Batch, BatchSpec
from incom.config import PolicyConfig, ranged
from incom.policies.base import Policy, register_policy
from incom.policies.blocks.ddpm import NoiseScheduler, draw_noise
from incom.policies.blocks.resnet import ResNetConfig, RGBDEncoder, rgbd_views
from incom.policies.blocks.unet1d import ConditionalUnet1D


def masked_mean(err: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``err`` (B, Tp, D) over the steps where ``mask`` (B, Tp) is True (all when None)."""
    if mask is None:
        return err.mean()
    w = mask[..., None].to(err.dtype).expand_as(err)
    return (err * w).sum() / w.sum().clamp_min(1.0)


def history_features(policy: Policy, batch: Batch) -> torch.Tensor:
    """Normalised action history with padded steps zeroed, plus the mask as a channel: (B, H, A + 1)."""
    hist = policy.normalizer.normalize_action(batch["action_history"])
    mask = batch.get("history_mask")
    if mask is None:
        mask = torch.ones(hist.shape[:2], dtype=torch.bool, device=hist.device)
    m = mask[..., None].to(hist.dtype)
    return torch.cat([hist * m, m], dim=-1)


@dataclass
class DPConfig(PolicyConfig):
    vision: ResNetConfig = field(default_factory=ResNetConfig)
    num_kp: int = ranged(32, lo=1)  # spatial-softmax keypoints per view (robomimic / DP)
    view_feature_dim: int = ranged(64, lo=1)
    down_dims: tuple[int, ...] = ranged((256, 512, 1024), lo=1)
    step_embed_dim: int = ranged(128, lo=1)
    kernel_size: int = ranged(5, lo=1)
    groups: int = ranged(8, lo=1)
    num_train_steps: int = ranged(100, lo=1)
    num_inference_steps: int = ranged(100, lo=1)  # < num_train_steps switches to DDIM
    clip_sample: bool = True

    def __post_init__(self):
        super().__post_init__()
        check_inference_steps(self)

    def batch_spec(self) -> BatchSpec:
        """Images at the ResNet's size (depth optional: zeros = "no depth"); no points or camera geometry."""
        return dataclasses.replace(super().batch_spec(), needs_points=False, needs_images=True,
                                   image_size=self.vision.image_size)


def check_inference_steps(c) -> None:
    """At build time, not at the first rollout: the sampler takes at most num_train_steps steps."""
    if c.num_inference_steps > c.num_train_steps:
        raise ValueError(f"{type(c).__name__}.num_inference_steps must be in [1, num_train_steps = "
                         f"{c.num_train_steps}], got {c.num_inference_steps}")


@register_policy("dp")
class DiffusionPolicy(Policy):
    config_class = DPConfig

    def __init__(self, config: DPConfig):
        super().__init__(config)
        c = config
        if c.horizon % 2 ** (len(c.down_dims) - 1):
            raise ValueError(f"dp: horizon {c.horizon} must be divisible by 2**(len(down_dims)-1) "
                             f"= {2 ** (len(c.down_dims) - 1)}")
        self.encoders = nn.ModuleList(RGBDEncoder(c.vision, c.num_kp, c.view_feature_dim) for _ in c.cameras)
        cond_dim = len(c.cameras) * c.view_feature_dim + c.proprio_dim + c.history * (c.action_dim + 1)
        self.unet = ConditionalUnet1D(c.action_dim, cond_dim, tuple(c.down_dims), c.step_embed_dim,
                                      c.kernel_size, c.groups)
        self.scheduler = NoiseScheduler(c.num_train_steps, clip_sample=c.clip_sample)

    @classmethod
    def preset_config(cls, preset: str) -> DPConfig:
        if preset == "paper":
            return DPConfig()
        if preset == "tiny":
            return DPConfig(vision=ResNetConfig(widths=(16, 32, 64), blocks=(1, 1, 1), image_size=64,
                                                stem_pool=False),
                            num_kp=16, view_feature_dim=32, down_dims=(64, 128), step_embed_dim=32)
        raise ValueError(f"dp: unknown preset {preset!r}; use 'tiny' or 'paper'")

    def encode_obs(self, batch: Batch) -> torch.Tensor:
        v = self.config.vision
        views = rgbd_views(batch["images"], batch.get("depth"), v.image_size, v.depth_max)
        feats = [enc(views[:, i]) for i, enc in enumerate(self.encoders)]
        feats += [self.normalizer.normalize_proprio(batch["proprio"]),
                  history_features(self, batch).flatten(1)]
        return torch.cat(feats, dim=-1)

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict]:
        batch = self.prepare_batch(batch, train=True)
        B = len(batch["proprio"])
        cond = self.encode_obs(batch)
        x0 = self.normalizer.normalize_action(batch["actions"])
        noise = torch.randn_like(x0)
        t = self.scheduler.sample_timesteps(B, x0.device)
        eps = self.unet(self.scheduler.add_noise(x0, noise, t), t, cond)
        loss = masked_mean((eps - noise) ** 2, batch.get("action_mask"))
        return loss, {"loss": loss.item()}

    def _predict_chunk(self, obs: Batch, generator: torch.Generator | None) -> torch.Tensor:
        B, c = len(obs["proprio"]), self.config
        cond = self.encode_obs(obs)
        x = draw_noise((B, c.horizon, c.action_dim), generator, cond.device)
        method = "ddpm" if c.num_inference_steps == c.num_train_steps else "ddim"
        x = self.scheduler.sample(lambda xt, t: self.unet(xt, t, cond), x, c.num_inference_steps, method,
                                  generator)
        return self.normalizer.unnormalize_action(x)
