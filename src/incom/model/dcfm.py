"""DCFM: Decoupled Coordinated Flow Matching decoder (§3.4, App. Fig. "Comparison of the Action Decoders").

Two parallel transformer branches (base, arm), each with a learnable ``TrendToken``. Every block:
self-attention in the branch, cross-attention to the conditioning c, then each branch's tokens cross-attend to
the other branch's whole sequence (its Trend Token + its action tokens; "cross-attention is applied between
the two branches"), keys/values detached (stop-gradient), then an FFN; ``trend_token=False`` drops the summary
slot. Variants for the ablations: ``shared`` (one decoder, one head), ``sequential`` (base first, arm
conditioned on base's output), ``unidirectional`` (exchange base -> arm only); ``stop_gradient`` and
``trend_token`` switches.
``global_cond``: a (B, D) vector (InCoM passes the proprio embedding) is added to the flow-time embedding of
every token, as diffusion_policy's global_cond; the paper only says "conditioned on c", we also keep it as
a token of c.
``adaln``: every block's self-attention, cross-attention and FFN are modulated by flow time + the global
vector (DiT's adaLN-Zero: shift, scale and a zero-initialised gate per sub-layer), a path that does not
compete with the perception tokens for cross-attention weight.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from incom.layout import ActionLayout
from incom.model.dcfm_plan import euler_plan
from incom.model.flow import time_embedding

MODES = ("dcfm", "shared", "sequential", "unidirectional")


class TrendToken(nn.Module):
    """A learned token before a branch's action tokens; self-attention lets it aggregate the motion trend."""

    def __init__(self, dim: int):
        super().__init__()
        self.token = nn.Parameter(torch.randn(1, 1, dim) * 0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.token.expand(x.shape[0], -1, -1), x], dim=1)


def _heads(x: torch.Tensor, h: int) -> torch.Tensor:
    return x.unflatten(-1, (h, -1)).transpose(1, 2)  # (B, L, D) -> (B, h, L, D/h)


def project_kv(mha: nn.MultiheadAttention, x: torch.Tensor):
    """Keys and values of ``mha`` for context ``x``: computed once per chunk for the fixed conditioning."""
    D, h = mha.embed_dim, mha.num_heads
    k, v = F.linear(x, mha.in_proj_weight[D:], mha.in_proj_bias[D:]).chunk(2, dim=-1)  # one product
    return _heads(k, h), _heads(v, h)


def self_attend(mha: nn.MultiheadAttention, x) -> torch.Tensor:
    """``mha(x, x, x)`` with queries, keys and values from one product (the same state dict)."""
    h = mha.num_heads
    q, k, v = (_heads(p, h) for p in F.linear(x, mha.in_proj_weight, mha.in_proj_bias).chunk(3, dim=-1))
    return mha.out_proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).flatten(2))


def attend(mha: nn.MultiheadAttention, x, kv, key_mask=None) -> torch.Tensor:
    """``mha(x, ctx, ctx)`` from precomputed (k, v) with nn.MultiheadAttention's weights (same state dict)."""
    D, h = mha.embed_dim, mha.num_heads
    q = _heads(F.linear(x, mha.in_proj_weight[:D], mha.in_proj_bias[:D]), h)
    mask = None if key_mask is None else key_mask[:, None, None, :]
    out = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=mask)
    return mha.out_proj(out.transpose(1, 2).flatten(2))


def attend_folded(mha: nn.MultiheadAttention, x, kv, key_mask, repeats: int) -> torch.Tensor:
    """``attend`` for ``repeats`` consecutive rows of ``x`` that share one context: their queries are laid
    side by side instead of the keys/values repeated (queries attend independently, so the same numbers)."""
    if repeats == 1:
        return attend(mha, x, kv, key_mask)
    n, L, D = x.shape
    return attend(mha, x.reshape(n // repeats, repeats * L, D), kv, key_mask).reshape(n, L, D)


def project_kv_blocks(attns: list[nn.MultiheadAttention], x: torch.Tensor) -> list:
    """``[project_kv(m, x) for m in attns]`` as one matrix product (the blocks share the context ``x``)."""
    D, h = attns[0].embed_dim, attns[0].num_heads
    w = torch.cat([m.in_proj_weight[D:] for m in attns])
    b = torch.cat([m.in_proj_bias[D:] for m in attns])
    kv = F.linear(x, w, b).chunk(2 * len(attns), dim=-1)
    return [(_heads(kv[2 * i], h), _heads(kv[2 * i + 1], h)) for i in range(len(attns))]


class Modulation:
    """adaLN shift/scale/gate triples for (self-attn, cross-attn, FFN); identity when ``ada`` is None."""

    def __init__(self, ada: nn.Module | None, cvec: torch.Tensor | None):
        self.parts = ada(cvec)[:, None].chunk(9, dim=-1) if ada is not None else None

    def norm(self, i: int, norm: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
        if self.parts is None:
            return norm(x)
        return norm(x) * (1 + self.parts[3 * i + 1]) + self.parts[3 * i]

    def gate(self, i: int, y: torch.Tensor) -> torch.Tensor:
        return y if self.parts is None else self.parts[3 * i + 2] * y


class BranchBlock(nn.Module):
    """Pre-norm block; ``exchange`` is the inter-branch cross-attention (absent if nothing is exchanged)."""

    def __init__(self, dim: int, heads: int, exchange: bool, adaln: bool = False):
        super().__init__()
        mha = lambda: nn.MultiheadAttention(dim, heads, batch_first=True)
        self.n_self, self.self_attn = nn.LayerNorm(dim), mha()
        self.n_cross, self.cross_attn = nn.LayerNorm(dim), mha()
        if exchange:
            self.n_x, self.n_kv, self.x_attn = nn.LayerNorm(dim), nn.LayerNorm(dim), mha()
        self.n_ff = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 9 * dim)) if adaln else None
        if adaln:  # adaLN-Zero: every sub-layer starts as the identity
            nn.init.zeros_(self.ada[1].weight)
            nn.init.zeros_(self.ada[1].bias)

    def modulation(self, cvec: torch.Tensor | None) -> Modulation:
        return Modulation(self.ada, cvec)

    def attend(self, x, cond_kv, cond_mask, mod: Modulation | None = None, repeats: int = 1):
        """``repeats``: consecutive rows of ``x`` per row of the conditioning (``DCFMDecoder.prepare``)."""
        mod = mod or Modulation(None, None)
        h = mod.norm(0, self.n_self, x)
        x = x + mod.gate(0, self_attend(self.self_attn, h))
        h = mod.norm(1, self.n_cross, x)
        return x + mod.gate(1, attend_folded(self.cross_attn, h, cond_kv, cond_mask, repeats))

    def exchange(self, x, other):
        kv = self.n_kv(other)
        return x + attend(self.x_attn, self.n_x(x), project_kv(self.x_attn, kv))

    def ff(self, x, mod: Modulation | None = None):
        mod = mod or Modulation(None, None)
        return x + mod.gate(2, self.ffn(mod.norm(2, self.n_ff, x)))


class Branch(nn.Module):
    def __init__(self, in_dim: int, dim: int, heads: int, blocks: int, horizon: int, trend: bool,
                 exchange: bool, adaln: bool = False):
        super().__init__()
        self.embed = nn.Linear(in_dim, dim)
        self.pos = nn.Parameter(torch.randn(1, horizon, dim) * 0.02)
        self.trend = TrendToken(dim) if trend else None
        self.blocks = nn.ModuleList(BranchBlock(dim, heads, exchange, adaln) for _ in range(blocks))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, in_dim)

    def start(self, a: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        x = self.embed(a) + self.pos
        x = self.trend(x) if self.trend is not None else x
        return x + temb[:, None]

    def actions(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 1:] if self.trend is not None else x

    def finish(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.norm(self.actions(x)))


class DCFMDecoder(nn.Module):
    """Velocity network v_theta(a_t, t, c) -> (B, Tp, A), base and arm dims placed by the action layout."""

    def __init__(self, layout: ActionLayout, horizon: int, dim: int = 256, heads: int = 8, blocks: int = 4,
                 mode: str = "dcfm", stop_gradient: bool = True, trend_token: bool = True,
                 global_cond: bool = False, adaln: bool = False):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"decoder mode must be one of {MODES}, got {mode!r}")
        self.layout, self.mode, self.stop_gradient = layout, mode, stop_gradient
        self.dim, self.adaln = dim, adaln
        self.time_mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        wants_glob = global_cond or adaln
        self.global_mlp = (nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim)) if wants_glob
                           else None)
        if mode == "shared":
            self.shared = Branch(layout.dim, dim, heads, blocks, horizon, trend=False, exchange=False,
                                 adaln=adaln)
            return
        exchange = mode in ("dcfm", "unidirectional")
        self.base = Branch(len(layout.base), dim, heads, blocks, horizon, trend_token,
                           exchange and mode == "dcfm", adaln)
        self.arm = Branch(len(layout.arm), dim, heads, blocks, horizon, trend_token, exchange, adaln)

    def branches(self) -> list[Branch]:
        return [self.shared] if self.mode == "shared" else [self.base, self.arm]

    def prepare(self, cond: torch.Tensor, cond_mask: torch.Tensor, repeats: int = 1) -> dict:
        """Per-block keys/values of the conditioning, computed once per chunk (the sampler) or once per
        encoded observation and shared by ``repeats`` consecutive flow samples of it (training: never
        repeated, the samples' queries are folded onto them, ``attend_folded``)."""
        kv = {id(b): project_kv_blocks([blk.cross_attn for blk in b.blocks], cond) for b in self.branches()}
        return {"cond": cond, "mask": cond_mask, "kv": kv, "repeats": repeats}

    def euler_plan(self, ctx: dict, steps: int, glob: torch.Tensor | None):
        """The K Euler steps' velocity calls as one batched plan (``dcfm_plan``), None where inapplicable."""
        return euler_plan(self, ctx, steps, glob)

    def forward(self, a_t, t, cond, cond_mask, ctx: dict | None = None, glob: torch.Tensor | None = None):
        ctx = ctx if ctx is not None else self.prepare(cond, cond_mask)
        temb = self.time_mlp(time_embedding(t, self.dim))
        if (glob is None) != (self.global_mlp is None):
            raise ValueError("DCFMDecoder: pass glob exactly when built with global_cond=True or adaln=True "
                             f"(global_cond/adaln={self.global_mlp is not None}, "
                             f"glob given={glob is not None})")
        if glob is not None:
            temb = temb + self.global_mlp(glob)
        cvec = temb if self.adaln else None
        temb = temb.new_zeros(temb.shape) if self.adaln else temb  # adaLN: time feeds the blocks, not tokens
        if self.mode == "shared":
            x = self.shared.start(a_t, temb)
            for blk, kv in zip(self.shared.blocks, ctx["kv"][id(self.shared)]):
                mod = blk.modulation(cvec)
                x = blk.ff(blk.attend(x, kv, ctx["mask"], mod, ctx["repeats"]), mod)
            return self.shared.finish(x)
        xb = self.base.start(a_t[..., list(self.layout.base)], temb)
        xa = self.arm.start(a_t[..., list(self.layout.arm)], temb)
        if self.mode == "sequential":
            xb, xa = self._sequential(xb, xa, ctx, cvec)
        else:
            xb, xa = self._parallel(xb, xa, ctx, cvec)
        vb, va = self.base.finish(xb), self.arm.finish(xa)
        v = vb.new_zeros(a_t.shape)  # vb's dtype: bf16 under autocast
        v[..., list(self.layout.base)], v[..., list(self.layout.arm)] = vb, va
        return v

    def _parallel(self, xb, xa, ctx, cvec):
        kv_b, kv_a, mask, k = ctx["kv"][id(self.base)], ctx["kv"][id(self.arm)], ctx["mask"], ctx["repeats"]
        for bb, ab, kb, ka in zip(self.base.blocks, self.arm.blocks, kv_b, kv_a):
            mb, ma = bb.modulation(cvec), ab.modulation(cvec)
            xb, xa = bb.attend(xb, kb, mask, mb, k), ab.attend(xa, ka, mask, ma, k)
            from_base, from_arm = xb, xa  # the other branch's whole sequence, Trend Token first
            if self.stop_gradient:  # forward info only: no gradient from one branch's loss into the other
                from_base, from_arm = from_base.detach(), from_arm.detach()
            new_xa = ab.exchange(xa, from_base)
            new_xb = bb.exchange(xb, from_arm) if self.mode == "dcfm" else xb
            xb, xa = bb.ff(new_xb, mb), ab.ff(new_xa, ma)
        return xb, xa

    def _sequential(self, xb, xa, ctx, cvec):
        k = ctx["repeats"]
        for blk, kv in zip(self.base.blocks, ctx["kv"][id(self.base)]):
            mod = blk.modulation(cvec)
            xb = blk.ff(blk.attend(xb, kv, ctx["mask"], mod, k), mod)
        base_out = self.base.norm(self.base.actions(xb))  # the arm decoder reads the finished base decoding
        # The memory holds each flow sample's own base decoding, so the conditioning is repeated here.
        memory = torch.cat([ctx["cond"].repeat_interleave(k, 0), base_out], dim=1)
        cond_mask = ctx["mask"].repeat_interleave(k, 0)
        mask = torch.cat([cond_mask, cond_mask.new_ones(base_out.shape[:2])], dim=1)
        for blk in self.arm.blocks:
            mod = blk.modulation(cvec)
            xa = blk.ff(blk.attend(xa, project_kv(blk.cross_attn, memory), mask, mod), mod)
        return xb, xa
