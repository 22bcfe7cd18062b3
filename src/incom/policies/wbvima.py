"""WB-VIMA baseline (BRS, Jiang et al. 2025): coloured-point-cloud PointNet, a transformer over observation
tokens, then whole-body diffusion decoded in order: base first, then the arm conditioned on the base chunk.

As in BRS: one FiLM 1D UNet per part, the later part's global condition is [obs feature, flattened earlier
part chunk]; training feeds the ground-truth (normalised) base chunk (teacher forcing); inference denoises
the base fully, then the arm on that result, with DDIM (100 train steps, 16 inference steps, eta = 0).
Choices: our schema gives one observation frame, so the tokens are [points, proprio, H history steps,
readout] (BRS's causal window over 2 frames collapses to one); points are scaled to [-1, 1] by a fixed box.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from incom.batch import Batch, BatchSpec
from incom.config import PolicyConfig, ranged
from incom.policies.base import Policy, register_policy
from incom.policies.blocks.ddpm import NoiseScheduler, draw_noise
from incom.policies.blocks.pointnet import PointNet
from incom.policies.blocks.unet1d import ConditionalUnet1D
from incom.policies.dp import check_inference_steps, history_features, masked_mean

WBVIMA_POINTS = 1024  # points per fused cloud the pipelines give WB-VIMA (its PointNet pools any count)


@dataclass
class WBVIMAConfig(PolicyConfig):
    point_hidden_dim: int = ranged(256, lo=1)
    point_hidden_depth: int = ranged(2, lo=0)
    point_low: tuple[float, ...] = (-1.0, -2.0, -0.5)  # metres, base frame: the box mapped to [-1, 1]
    point_high: tuple[float, ...] = (3.0, 2.0, 2.5)
    embed_dim: int = ranged(256, lo=1)
    n_layers: int = ranged(2, lo=1)
    n_heads: int = ranged(8, lo=1)
    dropout: float = ranged(0.1, lo=0, hi=1)
    down_dims: tuple[int, ...] = ranged((64, 128), lo=1)
    step_embed_dim: int = ranged(128, lo=1)
    kernel_size: int = ranged(5, lo=1)
    groups: int = ranged(8, lo=1)
    num_train_steps: int = ranged(100, lo=1)
    num_inference_steps: int = ranged(16, lo=1)
    clip_sample: bool = True

    def __post_init__(self):
        super().__post_init__()
        check_inference_steps(self)

    def batch_spec(self) -> BatchSpec:
        """A point cloud (colours optional: zeros when absent); never images, depth or camera geometry."""
        return dataclasses.replace(super().batch_spec(), needs_points=True, needs_images=False,
                                   n_points=WBVIMA_POINTS)


@register_policy("wbvima")
class WBVIMAPolicy(Policy):
    config_class = WBVIMAConfig

    def __init__(self, config: WBVIMAConfig):
        super().__init__(config)
        c, D = config, config.embed_dim
        if c.horizon % 2 ** (len(c.down_dims) - 1):
            raise ValueError(f"wbvima: horizon {c.horizon} must be divisible by 2**(len(down_dims)-1)")
        if (len(c.point_low) != 3 or len(c.point_high) != 3
                or any(h <= l for l, h in zip(c.point_low, c.point_high))):
            raise ValueError(f"wbvima: point_low {c.point_low} / point_high {c.point_high} "
                             "must be 3 increasing bounds")
        self.base_idx, self.arm_idx = list(self.layout.base), list(self.layout.arm)
        self.pointnet = PointNet(c.point_hidden_dim, c.point_hidden_depth, D)
        self.proprio_mlp = nn.Sequential(nn.Linear(c.proprio_dim, D), nn.GELU(), nn.Linear(D, D))
        self.history_proj = nn.Linear(c.action_dim + 1, D)
        self.readout = nn.Parameter(torch.randn(1, 1, D) * 0.02)
        self.pos = nn.Parameter(torch.randn(c.history + 3, D) * 0.02)
        layer = nn.TransformerEncoderLayer(D, c.n_heads, 4 * D, c.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, c.n_layers, enable_nested_tensor=False)
        nb, na = len(self.base_idx), len(self.arm_idx)
        unet = {"down_dims": tuple(c.down_dims), "step_embed_dim": c.step_embed_dim,
                "kernel": c.kernel_size, "groups": c.groups}
        self.base_head = ConditionalUnet1D(nb, D, **unet)
        self.arm_head = ConditionalUnet1D(na, D + c.horizon * nb, **unet)
        self.scheduler = NoiseScheduler(c.num_train_steps, clip_sample=c.clip_sample)

    @classmethod
    def preset_config(cls, preset: str) -> WBVIMAConfig:
        if preset == "paper":
            return WBVIMAConfig()
        if preset == "tiny":
            return WBVIMAConfig(point_hidden_dim=64, embed_dim=96, n_heads=4, down_dims=(32, 64),
                                step_embed_dim=32)
        raise ValueError(f"wbvima: unknown preset {preset!r}; use 'tiny' or 'paper'")

    def encode_obs(self, batch: Batch) -> torch.Tensor:
        """The readout token after the transformer: (B, embed_dim)."""
        c = self.config
        low = torch.tensor(c.point_low, device=batch["point_cloud"].device)
        high = torch.tensor(c.point_high, device=low.device)
        xyz = (batch["point_cloud"] - low) / (high - low) * 2 - 1
        pts = self.pointnet(xyz, batch.get("point_rgb"), batch.get("point_mask"))
        hist = history_features(self, batch)
        B = pts.shape[0]
        proprio = self.proprio_mlp(self.normalizer.normalize_proprio(batch["proprio"]))
        tokens = torch.cat([pts[:, None], proprio[:, None],
                            self.history_proj(hist), self.readout.expand(B, 1, -1)], dim=1) + self.pos
        pad = torch.zeros(tokens.shape[:2], dtype=torch.bool, device=tokens.device)
        pad[:, 2:2 + c.history] = hist[..., -1] < 0.5  # padded history steps are not attended to
        return self.transformer(tokens, src_key_padding_mask=pad)[:, -1]

    def _arm_cond(self, obs_feat: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs_feat, base.flatten(1)], dim=-1)

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict]:
        batch = self.prepare_batch(batch, train=True)
        B = len(batch["proprio"])
        feat = self.encode_obs(batch)
        a = self.normalizer.normalize_action(batch["actions"])
        base, arm = a[..., self.base_idx], a[..., self.arm_idx]
        nb, na = torch.randn_like(base), torch.randn_like(arm)
        tb, ta = self.scheduler.sample_timesteps(B, a.device), self.scheduler.sample_timesteps(B, a.device)
        eps_b = self.base_head(self.scheduler.add_noise(base, nb, tb), tb, feat)
        eps_a = self.arm_head(self.scheduler.add_noise(arm, na, ta), ta, self._arm_cond(feat, base))
        mask = batch.get("action_mask")
        lb, la = masked_mean((eps_b - nb) ** 2, mask), masked_mean((eps_a - na) ** 2, mask)
        loss = (lb * len(self.base_idx) + la * len(self.arm_idx)) / self.config.action_dim
        return loss, {"loss": loss.item(), "base_loss": lb.item(), "arm_loss": la.item()}

    def decode(self, feat: torch.Tensor, base_noise: torch.Tensor, arm_noise: torch.Tensor):
        """Sequential whole-body decoding from given initial noises -> normalised (base, arm) chunks."""
        c, s = self.config, self.scheduler
        base = s.sample(lambda x, t: self.base_head(x, t, feat), base_noise, c.num_inference_steps, "ddim")
        cond = self._arm_cond(feat, base)
        arm = s.sample(lambda x, t: self.arm_head(x, t, cond), arm_noise, c.num_inference_steps, "ddim")
        return base, arm

    def _predict_chunk(self, obs: Batch, generator: torch.Generator | None) -> torch.Tensor:
        B, c = len(obs["proprio"]), self.config
        feat = self.encode_obs(obs)
        base_noise = draw_noise((B, c.horizon, len(self.base_idx)), generator, feat.device)
        arm_noise = draw_noise((B, c.horizon, len(self.arm_idx)), generator, feat.device)
        base, arm = self.decode(feat, base_noise, arm_noise)
        out = torch.empty(B, c.horizon, c.action_dim, device=feat.device)
        out[..., self.base_idx], out[..., self.arm_idx] = base, arm
        return self.normalizer.unnormalize_action(out)
