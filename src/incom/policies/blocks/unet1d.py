"""Diffusion Policy's 1D temporal conditional UNet: residual conv blocks, FiLM on (timestep, global cond)."""

from __future__ import annotations

import math
from itertools import pairwise

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000) / (half - 1)))
        args = t.float()[:, None] * freqs[None]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length preserving."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out),
                         nn.Mish())


class CondResBlock1D(nn.Module):
    """Two conv blocks; the condition predicts a per-channel scale and bias (FiLM) applied after the first."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block1(x) * scale + bias
        return self.block2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """``forward(sample (B,T,A), timestep (B,), global_cond (B,C)) -> (B,T,A)`` predicted noise.

    T must be divisible by 2**(len(down_dims) - 1): every level but the last halves the length.
    """

    def __init__(self, action_dim: int, global_cond_dim: int, down_dims: tuple[int, ...] = (256, 512, 1024),
                 step_embed_dim: int = 128, kernel: int = 5, groups: int = 8):
        super().__init__()
        self.levels = len(down_dims)
        self.step_emb = nn.Sequential(SinusoidalPosEmb(step_embed_dim),
                                      nn.Linear(step_embed_dim, 4 * step_embed_dim),
                                      nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim))
        cond_dim = step_embed_dim + global_cond_dim
        dims = (action_dim,) + tuple(down_dims)

        def res(a: int, b: int) -> CondResBlock1D:
            return CondResBlock1D(a, b, cond_dim, kernel, groups)

        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairwise(dims)):
            last = i == self.levels - 1
            self.down.append(nn.ModuleList([res(a, b), res(b, b),
                                            nn.Identity() if last
                                            else nn.Conv1d(b, b, 3, stride=2, padding=1)]))
        self.mid = nn.ModuleList([res(dims[-1], dims[-1]), res(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        for a, b in reversed(list(pairwise(dims[1:]))):
            self.up.append(nn.ModuleList([res(2 * b, a), res(a, a),
                                          nn.ConvTranspose1d(a, a, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel, groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor,
                global_cond: torch.Tensor) -> torch.Tensor:
        T = sample.shape[1]
        if T % (2 ** (self.levels - 1)):
            raise ValueError(f"UNet1D: horizon {T} is not divisible by 2**{self.levels - 1}; "
                             "use fewer down_dims or another horizon")
        cond = torch.cat([self.step_emb(timestep), global_cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for r1, r2, down in self.down:
            x = r2(r1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for block in self.mid:
            x = block(x, cond)
        for r1, r2, up in self.up:
            x = r2(r1(torch.cat([x, skips.pop()], dim=1), cond), cond)
            x = up(x)
        return self.final(x).transpose(1, 2)
