"""DINOv2 (transformers) + rsLoRA (peft) -> 3 levels of 2D patch tokens, global token, 3D patch positions."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from incom.config import TypedConfig, ranged
from incom.geometry import backproject

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# download it once: huggingface-cli download facebook/dinov2-base --local-dir DIR
HF_ID = "facebook/dinov2-base"


@dataclass
class VisionConfig(TypedConfig):
    """Backbone architecture (so a saved policy rebuilds without the weights folder) and fine-tuning mode."""

    hidden_size: int = ranged(192, lo=1)
    num_layers: int = ranged(6, lo=1)
    num_heads: int = ranged(3, lo=1)
    mlp_ratio: int = ranged(4, lo=1)
    patch_size: int = ranged(14, lo=1)
    image_size: int = ranged(112, lo=1)
    # shallow, mid, deep (hidden_states index; 0 = embeddings)
    levels: tuple[int, int, int] = ranged((2, 4, 6), lo=0)
    pretrained_path: str | None = None  # local folder of facebook/dinov2-base; None = random init
    finetune: str = "lora"  # lora (rsLoRA, paper) | full | frozen
    # incom train refuses lora/frozen without pretrained_path (adapters on noise) unless this says it is meant
    random_init: bool = False
    lora_r: int = ranged(16, lo=1)
    lora_alpha: int = ranged(16, lo=1)
    lora_dropout: float = ranged(0.1, lo=0, hi=1)
    fallback_depth: float = ranged(1.0, lo=0, lo_open=True)  # metres along a ray where a patch has no depth


PAPER_VISION = VisionConfig(hidden_size=768, num_layers=12, num_heads=12, image_size=224, levels=(4, 8, 12))
"""DINOv2-base, layers 4/8/12 (paper App. "Policy Implementation Details")."""


def build_backbone(cfg: VisionConfig) -> nn.Module:
    from transformers import Dinov2Config, Dinov2Model

    if cfg.pretrained_path:
        model = Dinov2Model.from_pretrained(cfg.pretrained_path, local_files_only=True)
        got = (model.config.hidden_size, model.config.num_hidden_layers, model.config.patch_size)
        if got != (cfg.hidden_size, cfg.num_layers, cfg.patch_size):
            raise ValueError(f"DINOv2 at {cfg.pretrained_path} has (hidden, layers, patch) {got}, "
                             f"config says {(cfg.hidden_size, cfg.num_layers, cfg.patch_size)}")
    else:
        model = Dinov2Model(Dinov2Config(
            hidden_size=cfg.hidden_size, num_hidden_layers=cfg.num_layers, num_attention_heads=cfg.num_heads,
            intermediate_size=cfg.hidden_size * cfg.mlp_ratio, patch_size=cfg.patch_size,
            image_size=cfg.image_size))
    if max(cfg.levels) > cfg.num_layers:
        raise ValueError(f"vision levels {cfg.levels} exceed the backbone's {cfg.num_layers} layers")
    if cfg.finetune == "lora":
        from peft import LoraConfig, get_peft_model

        lora = LoraConfig(r=cfg.lora_r, lora_alpha=cfg.lora_alpha, lora_dropout=cfg.lora_dropout,
                          use_rslora=True, target_modules="all-linear")
        model = get_peft_model(model, lora)
    elif cfg.finetune == "frozen":
        model.requires_grad_(False)
    elif cfg.finetune != "full":
        raise ValueError(f"vision.finetune must be lora, full or frozen, got {cfg.finetune!r}")
    return model


class VisionEncoder(nn.Module):
    """Images (B, V, 3, H, W) uint8 -> per level (B, V*P, C) patch tokens and a (B, C) global token.

    The global token v_global is the deep level's CLS token averaged over views.
    """

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = build_backbone(cfg)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def grid(self) -> int:
        return self.cfg.image_size // self.cfg.patch_size

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        x = images.flatten(0, 1).float() / 255.0
        size = self.grid * self.cfg.patch_size
        if x.shape[-2:] != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        return (x - self.mean) / self.std

    def forward(self, images: torch.Tensor, output_attentions: bool = False):
        B, V = images.shape[:2]
        out = self.backbone(pixel_values=self.preprocess(images), output_hidden_states=True,
                            output_attentions=output_attentions)
        norm = self._layernorm()
        levels = []
        for idx in self.cfg.levels:
            h = norm(out.hidden_states[idx])
            levels.append(h[:, 1:].reshape(B, V * (h.shape[1] - 1), h.shape[-1]))
        deep = norm(out.hidden_states[self.cfg.levels[-1]])
        v_global = deep[:, 0].reshape(B, V, -1).mean(1)
        return (levels, v_global, out.attentions) if output_attentions else (levels, v_global)

    def _layernorm(self) -> nn.Module:
        model = self.backbone.get_base_model() if hasattr(self.backbone, "get_base_model") else self.backbone
        return model.layernorm

    def patch_positions(self, depth: torch.Tensor | None, intrinsics: torch.Tensor, cam_to_base: torch.Tensor,
                        image_hw: tuple[int, int]) -> torch.Tensor:
        """Back-project each patch centre into the base frame -> (B, V*P, 3), as PETR/DSPv2 do.

        Patch depth = mean valid depth inside the patch; patches without valid depth (or no depth input at
        all) sit at ``fallback_depth`` metres along their ray.
        """
        g = self.grid
        H, W = image_hw
        B, V = intrinsics.shape[:2]
        if depth is None:
            patch_depth = torch.full((B, V, g, g), self.cfg.fallback_depth, device=intrinsics.device)
        else:
            valid = (depth > 0).float()
            total = F.adaptive_avg_pool2d((depth * valid).flatten(0, 1), g)
            count = F.adaptive_avg_pool2d(valid.flatten(0, 1), g)
            patch_depth = torch.where(count > 0, total / count.clamp_min(1e-6),
                                      torch.full_like(total, self.cfg.fallback_depth)).view(B, V, g, g)
        scale = torch.tensor([g / W, g / H, 1.0], device=intrinsics.device).view(3, 1)
        K = intrinsics * scale  # pixel grid of the patch map, same optical axis
        pts = backproject(patch_depth, K, cam_to_base)  # (B, V, g, g, 3)
        return pts.reshape(B, V * g * g, 3)

    @torch.no_grad()
    def patch_attention(self, images: torch.Tensor, query_patches) -> torch.Tensor:
        """Head-averaged attention from query patches to all patches at each S/M/D level -> (levels, V, Q, P).

        ``images`` (V, 3, H, W) uint8 are one observation's views; ``query_patches`` are Q row-major patch
        indices. A level's map is the attention of the layer producing that hidden state; its CLS column is
        dropped and each row renormalised, so every map is a distribution over the P patches. Runs once with
        eager attention (sdpa returns no weights) in eval mode, then restores the previous implementation
        and mode.
        """
        if images.dim() != 4:
            raise ValueError(f"patch_attention: images must be (V, 3, H, W), got shape {tuple(images.shape)}")
        if min(self.cfg.levels) < 1:
            raise ValueError(f"patch_attention: level 0 is the embeddings, no attention layer "
                             f"({self.cfg.levels})")
        P = self.grid ** 2
        q = torch.as_tensor(query_patches, dtype=torch.long, device=images.device)
        if q.dim() != 1 or q.numel() == 0 or q.min() < 0 or q.max() >= P:
            raise ValueError(f"patch_attention: query_patches must be indices in [0, {P}), got {q.tolist()}")
        model = self.backbone.get_base_model() if hasattr(self.backbone, "get_base_model") else self.backbone
        previous, was_training = model.config._attn_implementation, self.training
        model.set_attn_implementation("eager")
        self.eval()
        try:
            _, _, attentions = self(images.unsqueeze(0), output_attentions=True)
        finally:
            model.set_attn_implementation(previous)
            self.train(was_training)
        maps = []
        for idx in self.cfg.levels:
            att = attentions[idx - 1].float().mean(1)  # (V, 1+P, 1+P), heads averaged
            if att.shape[-1] != P + 1:
                raise ValueError(f"patch_attention: layer {idx} attends over {att.shape[-1]} tokens, "
                                 f"expected 1+{P}")
            att = att[:, 1:, 1:][:, q]
            maps.append(att / att.sum(-1, keepdim=True))
        return torch.stack(maps)
