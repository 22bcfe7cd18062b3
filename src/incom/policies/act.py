"""ACT baseline (Zhao et al. 2023): CVAE transformer predicting action chunks, temporal ensembling at runtime.

Choices: depth is a fourth input channel of the (shared, from-scratch) ResNet; the action history is one
extra encoder token next to proprio; positional embeddings are added once at the input (DETR adds them in
every layer); one decoder layer, as the original effectively used (lerobot's note); z = 0 at inference.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from incom.batch import Batch, BatchSpec
from incom.config import PolicyConfig, ranged
from incom.policies.base import Policy, register_policy
from incom.policies.blocks.resnet import ResNetConfig, RGBDResNet, rgbd_views
from incom.policies.dp import history_features, masked_mean


def sine_1d(n: int, dim: int, device: torch.device) -> torch.Tensor:
    """Transformer sinusoidal table (n, dim)."""
    pos = torch.arange(n, device=device, dtype=torch.float32)[:, None]
    freqs = torch.exp(torch.arange(0, dim, 2, device=device, dtype=torch.float32)
                      * (-math.log(10000.0) / dim))
    table = torch.zeros(n, dim, device=device)
    table[:, 0::2], table[:, 1::2] = torch.sin(pos * freqs), torch.cos(pos * freqs)
    return table


def sine_2d(h: int, w: int, dim: int, device: torch.device) -> torch.Tensor:
    """DETR-style 2D table (h*w, dim): half the channels encode the row, half the column."""
    rows = sine_1d(h, dim // 2, device)[:, None].expand(h, w, dim // 2)
    cols = sine_1d(w, dim // 2, device)[None].expand(h, w, dim // 2)
    return torch.cat([rows, cols], dim=-1).reshape(h * w, dim)


class TemporalEnsembler:
    """ACT's temporal ensembling: the action for the current step averages what every chunk still covering it
    predicted, weighted exp(-m * i) with i = 0 for the oldest prediction (the original's convention)."""

    def __init__(self, horizon: int, m: float = 0.01):
        self.horizon, self.m = horizon, m
        self.chunks: list[torch.Tensor] = []  # oldest first; chunk k was predicted len-1-k calls ago

    def reset(self) -> None:
        self.chunks = []

    def update(self, chunk: torch.Tensor) -> torch.Tensor:
        """Add the chunk (B, Tp, A) predicted now; return the ensembled action (B, A) for now."""
        if chunk.dim() != 3 or chunk.shape[1] != self.horizon:
            raise ValueError(f"temporal ensembling: chunk has shape {tuple(chunk.shape)}, "
                             f"expected (B, {self.horizon}, A)")
        if self.chunks and self.chunks[-1].shape != chunk.shape:
            raise ValueError(f"temporal ensembling: chunk shape {tuple(chunk.shape)} differs from the "
                             f"previous {tuple(self.chunks[-1].shape)}; call reset() between episodes")
        self.chunks = (self.chunks + [chunk])[-self.horizon:]
        n = len(self.chunks)
        preds = torch.stack([c[:, n - 1 - k] for k, c in enumerate(self.chunks)])  # (n, B, A)
        w = torch.exp(-self.m * torch.arange(n, dtype=chunk.dtype, device=chunk.device))
        return (w[:, None, None] * preds).sum(0) / w.sum()


@dataclass
class ACTConfig(PolicyConfig):
    vision: ResNetConfig = field(default_factory=ResNetConfig)
    dim_model: int = ranged(512, lo=1)
    n_heads: int = ranged(8, lo=1)
    dim_feedforward: int = ranged(3200, lo=1)
    n_encoder_layers: int = ranged(4, lo=1)
    n_decoder_layers: int = ranged(1, lo=1)
    n_vae_encoder_layers: int = ranged(4, lo=1)
    latent_dim: int = ranged(32, lo=1)
    dropout: float = ranged(0.1, lo=0, hi=1)
    kl_weight: float = ranged(10.0, lo=0)
    ensemble_coeff: float = ranged(0.01, lo=0)  # m in exp(-m i)

    def batch_spec(self) -> BatchSpec:
        """Images at the ResNet's size (depth optional: zeros = "no depth"); no points or camera geometry."""
        return dataclasses.replace(super().batch_spec(), needs_points=False, needs_images=True,
                                   image_size=self.vision.image_size)


def _encoder(c: ACTConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(c.dim_model, c.n_heads, c.dim_feedforward, c.dropout, batch_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


@register_policy("act")
class ACTPolicy(Policy):
    config_class = ACTConfig

    def __init__(self, config: ACTConfig):
        super().__init__(config)
        c, D, A = config, config.dim_model, config.action_dim
        self.backbone = RGBDResNet(c.vision)
        self.img_proj = nn.Conv2d(self.backbone.out_channels, D, 1)
        self.cam_embed = nn.Parameter(torch.zeros(len(c.cameras), D))
        self.proprio_proj = nn.Linear(c.proprio_dim, D)
        self.history_proj = nn.Linear(c.history * (A + 1), D)
        self.latent_proj = nn.Linear(c.latent_dim, D)
        self.prefix_pos = nn.Parameter(torch.zeros(3, D))  # latent, proprio, history tokens
        self.encoder = _encoder(c, c.n_encoder_layers)
        dec = nn.TransformerDecoderLayer(D, c.n_heads, c.dim_feedforward, c.dropout, batch_first=True)
        self.decoder = nn.TransformerDecoder(dec, c.n_decoder_layers)
        self.queries = nn.Parameter(torch.randn(c.horizon, D) * 0.02)
        self.action_head = nn.Linear(D, A)
        # CVAE encoder q(z | proprio, action chunk), training only.
        self.vae_cls = nn.Parameter(torch.randn(1, 1, D) * 0.02)
        self.vae_proprio = nn.Linear(c.proprio_dim, D)
        self.vae_action = nn.Linear(A, D)
        self.vae_encoder = _encoder(c, c.n_vae_encoder_layers)
        self.vae_out = nn.Linear(D, 2 * c.latent_dim)
        self.ensembler = TemporalEnsembler(c.horizon, c.ensemble_coeff)

    @classmethod
    def preset_config(cls, preset: str) -> ACTConfig:
        if preset == "paper":
            return ACTConfig()
        if preset == "tiny":
            return ACTConfig(vision=ResNetConfig(widths=(16, 32, 64), blocks=(1, 1, 1), image_size=64,
                                                 stem_pool=True),
                             dim_model=128, n_heads=4, dim_feedforward=512, n_encoder_layers=2,
                             n_vae_encoder_layers=2)
        raise ValueError(f"act: unknown preset {preset!r}; use 'tiny' or 'paper'")

    def reset(self) -> None:
        self.ensembler.reset()

    def _posterior(self, proprio: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor | None):
        B, Tp, D = actions.shape[0], actions.shape[1], self.config.dim_model
        tokens = torch.cat([self.vae_cls.expand(B, 1, D), self.vae_proprio(proprio)[:, None],
                            self.vae_action(actions)], dim=1)
        tokens = tokens + sine_1d(Tp + 2, D, tokens.device)
        pad = None
        if mask is not None:
            pad = torch.cat([torch.zeros(B, 2, dtype=torch.bool, device=mask.device), ~mask], dim=1)
        out = self.vae_encoder(tokens, src_key_padding_mask=pad)[:, 0]
        mu, logvar = self.vae_out(out).chunk(2, dim=-1)
        return mu, logvar

    def _decode(self, batch: Batch, proprio: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Normalised action chunk (B, Tp, A) given the latent z."""
        v, D = self.config.vision, self.config.dim_model
        views = rgbd_views(batch["images"], batch.get("depth"), v.image_size, v.depth_max)
        B, V = views.shape[:2]
        fmap = self.img_proj(self.backbone(views.flatten(0, 1)))  # (B*V, D, h, w)
        h, w = fmap.shape[-2:]
        img = fmap.flatten(2).transpose(1, 2).reshape(B, V, h * w, D)
        img = img + sine_2d(h, w, D, img.device) + self.cam_embed[None, :, None]
        prefix = torch.stack([self.latent_proj(z), self.proprio_proj(proprio),
                              self.history_proj(history_features(self, batch).flatten(1))], dim=1)
        memory = self.encoder(torch.cat([prefix + self.prefix_pos, img.flatten(1, 2)], dim=1))
        out = self.decoder(self.queries.expand(B, -1, -1), memory)
        return self.action_head(out)

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict]:
        batch = self.prepare_batch(batch, train=True)
        proprio = self.normalizer.normalize_proprio(batch["proprio"])
        target = self.normalizer.normalize_action(batch["actions"])
        mask = batch.get("action_mask")
        mu, logvar = self._posterior(proprio, target, mask)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        l1 = masked_mean(F.l1_loss(self._decode(batch, proprio, z), target, reduction="none"), mask)
        kld = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        loss = l1 + self.config.kl_weight * kld
        return loss, {"loss": loss.item(), "l1": l1.item(), "kld": kld.item()}

    def _predict_chunk(self, obs: Batch, generator: torch.Generator | None) -> torch.Tensor:
        """Deterministic: z is the prior mean, so ``generator`` is unused."""
        B = len(obs["proprio"])
        proprio = self.normalizer.normalize_proprio(obs["proprio"])
        z = torch.zeros(B, self.config.latent_dim, device=proprio.device)
        return self.normalizer.unnormalize_action(self._decode(obs, proprio, z))

    @torch.no_grad()
    def select_action(self, obs: Batch) -> torch.Tensor:
        """One action (B, A) per control step: a fresh chunk every call, temporally ensembled."""
        return self.ensembler.update(self.predict_action_chunk(obs))
