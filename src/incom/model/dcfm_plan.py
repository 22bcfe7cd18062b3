"""DCFM's Euler fast path: the velocity network of a whole chunk in fewer, larger ops (inference only).

Exact rewrites of ``DCFMDecoder.forward`` (equal up to float rounding; tested against it):
- the base and arm branches have the same shapes, so each block runs both as one batched product (their
  weights are stacked once and cached until a parameter changes);
- the flow times are fixed by the step count, so the time MLP, the global MLP and every block's adaLN
  modulation for all K steps come from one product per chunk.
Only mode ``dcfm`` with Trend Tokens takes this path; other decoders keep the generic per-step call.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from incom.model.flow import time_embedding


def _linear(mods: list) -> tuple[torch.Tensor, torch.Tensor]:
    """Stacked (2, in, out) weights and (2, 1, out) biases of two ``nn.Linear``s, laid out for ``baddbmm``."""
    return (torch.stack([m.weight.t() for m in mods]).contiguous(),
            torch.stack([m.bias for m in mods])[:, None])


def _in_proj(attns: list, part: slice) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows ``part`` of two ``nn.MultiheadAttention`` input projections, stacked like ``_linear``."""
    w = torch.stack([a.in_proj_weight[part].t() for a in attns]).contiguous()
    return w, torch.stack([a.in_proj_bias[part] for a in attns])[:, None]


def _norm(mods: list) -> tuple[torch.Tensor, torch.Tensor]:
    return (torch.stack([m.weight for m in mods])[:, None, None],
            torch.stack([m.bias for m in mods])[:, None, None])


def _stack_block(bb, ab, D: int) -> dict:
    pair = (bb, ab)
    return {
        "n_self": _norm([b.n_self for b in pair]), "qkv": _in_proj([b.self_attn for b in pair], slice(None)),
        "o_self": _linear([b.self_attn.out_proj for b in pair]),
        "n_cross": _norm([b.n_cross for b in pair]),
        "q_cross": _in_proj([b.cross_attn for b in pair], slice(D)),
        "o_cross": _linear([b.cross_attn.out_proj for b in pair]),
        "n_x": _norm([b.n_x for b in pair]), "q_x": _in_proj([b.x_attn for b in pair], slice(D)),
        "n_kv": _norm([b.n_kv for b in pair]), "kv_x": _in_proj([b.x_attn for b in pair], slice(D, None)),
        "o_x": _linear([b.x_attn.out_proj for b in pair]),
        "n_ff": _norm([b.n_ff for b in pair]), "ff1": _linear([b.ffn[0] for b in pair]),
        "ff2": _linear([b.ffn[2] for b in pair]),
    }


def _stack(dec) -> dict:
    D = dec.dim
    blocks = [_stack_block(bb, ab, D) for bb, ab in zip(dec.base.blocks, dec.arm.blocks)]
    ada = None
    if dec.adaln:  # base blocks then arm blocks, each 9·D outputs, as one (D, 2·n·9·D) product
        lins = [b.ada[1] for br in (dec.base, dec.arm) for b in br.blocks]
        ada = torch.cat([m.weight for m in lins]).t().contiguous(), torch.cat([m.bias for m in lins])
    return {"blocks": blocks, "ada": ada}


def stacked_weights(dec) -> dict:
    """``_stack(dec)``, recomputed only when a parameter is replaced or changed in place (optimiser, load)."""
    key = tuple((p.data_ptr(), p._version) for p in dec.parameters())
    cached = getattr(dec, "_plan_cache", None)
    if cached is None or cached[0] != key:
        with torch.no_grad():
            cached = (key, _stack(dec))
        dec._plan_cache = cached
    return cached[1]


def _bmm(x: torch.Tensor, wb: tuple) -> torch.Tensor:
    """(2, B, L, in) @ stacked weights -> (2, B, L, out)."""
    S, B, L, _ = x.shape
    return torch.baddbmm(wb[1], x.reshape(S, B * L, -1), wb[0]).view(S, B, L, -1)


def _ln(x: torch.Tensor, wb: tuple, mod: tuple | None = None) -> torch.Tensor:
    y = F.layer_norm(x, x.shape[-1:]) * wb[0] + wb[1]
    return y if mod is None else y * (1 + mod[1]) + mod[0]


def _heads(x: torch.Tensor, h: int) -> torch.Tensor:
    S, B, L, D = x.shape
    return x.reshape(S * B, L, h, D // h).transpose(1, 2)


def _merge(x: torch.Tensor, S: int) -> torch.Tensor:
    SB, h, L, d = x.shape
    return x.transpose(1, 2).reshape(S, SB // S, L, h * d)


class EulerPlan:
    """``plan(i, a_t)`` = ``dec(a_t, t_i, cond, cond_mask, glob=glob)``, K fixed Euler times t_i = i / K."""

    def __init__(self, dec, ctx: dict, steps: int, glob: torch.Tensor | None):
        self.dec, self.w, self.h = dec, stacked_weights(dec), dec.base.blocks[0].self_attn.num_heads
        dt = 1.0 / steps
        t = torch.tensor([i * dt for i in range(steps)], device=ctx["cond"].device)  # sampler's exact floats
        temb = dec.time_mlp(time_embedding(t, dec.dim))[:, None]  # (K, 1, D)
        cvec = (temb + dec.global_mlp(glob)[None] if glob is not None
                else temb.expand(-1, ctx["cond"].shape[0], -1))
        self.tok = None if dec.adaln else cvec  # without adaLN, flow time (+ global) is added to the tokens
        self.mods = self._modulations(cvec, len(self.w["blocks"])) if dec.adaln else None
        self.kv = [tuple(torch.cat(pair) for pair in zip(kb, ka))
                   for kb, ka in zip(ctx["kv"][id(dec.base)], ctx["kv"][id(dec.arm)])]
        mask = ctx["mask"][:, None, None, :]
        # sdpa turns a bool mask into this additive one at every call; once per chunk is enough.
        self.mask = (torch.zeros(mask.shape, device=mask.device).masked_fill(~mask, float("-inf"))
                     .repeat(2, 1, 1, 1))
        dev = ctx["cond"].device
        self.idx = [torch.tensor(i, device=dev) for i in (dec.layout.base, dec.layout.arm)]

    def _modulations(self, cvec: torch.Tensor, n_blocks: int) -> torch.Tensor:
        """(K, blocks, 9, 2, B, 1, D): [step][block][shift/scale/gate of the 3 sub-layers][base, arm]."""
        K, B, D = cvec.shape
        w, b = self.w["ada"]
        out = torch.addmm(b, F.silu(cvec).reshape(K * B, D), w).view(K, B, 2, n_blocks, 9, D)
        return out.permute(0, 3, 4, 2, 1, 5).unsqueeze(-2)

    def _start(self, i: int, a: torch.Tensor) -> torch.Tensor:
        x = torch.stack([br.trend(br.embed(a.index_select(-1, idx)) + br.pos)
                         for br, idx in zip((self.dec.base, self.dec.arm), self.idx)])
        return x if self.tok is None else x + self.tok[i][None, :, None]

    def _block(self, x: torch.Tensor, w: dict, kv: tuple, m) -> torch.Tensor:
        S, h = x.shape[0], self.h
        q, k, v = _bmm(_ln(x, w["n_self"], _shift_scale(m, 0)), w["qkv"]).chunk(3, dim=-1)
        att = F.scaled_dot_product_attention(_heads(q, h), _heads(k, h), _heads(v, h))
        x = x + _gate(m, 2, _bmm(_merge(att, S), w["o_self"]))
        q = _heads(_bmm(_ln(x, w["n_cross"], _shift_scale(m, 1)), w["q_cross"]), h)
        att = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=self.mask)
        x = x + _gate(m, 5, _bmm(_merge(att, S), w["o_cross"]))
        q = _heads(_bmm(_ln(x, w["n_x"]), w["q_x"]), h)
        k, v = _bmm(_ln(x.flip(0), w["n_kv"]), w["kv_x"]).chunk(2, dim=-1)  # each branch reads the other
        att = F.scaled_dot_product_attention(q, _heads(k, h), _heads(v, h))
        x = x + _bmm(_merge(att, S), w["o_x"])
        y = _bmm(F.gelu(_bmm(_ln(x, w["n_ff"], _shift_scale(m, 2)), w["ff1"])), w["ff2"])
        return x + _gate(m, 8, y)

    def __call__(self, i: int, a: torch.Tensor) -> torch.Tensor:
        x = self._start(i, a)
        for j, (w, kv) in enumerate(zip(self.w["blocks"], self.kv)):
            x = self._block(x, w, kv, None if self.mods is None else self.mods[i, j])
        vb, va = self.dec.base.finish(x[0]), self.dec.arm.finish(x[1])
        return vb.new_zeros(a.shape).index_copy_(-1, self.idx[0], vb).index_copy_(-1, self.idx[1], va)


def _shift_scale(m: torch.Tensor | None, sub: int) -> tuple | None:
    return None if m is None else (m[3 * sub], m[3 * sub + 1])


def _gate(m: torch.Tensor | None, j: int, y: torch.Tensor) -> torch.Tensor:
    return y if m is None else m[j] * y


def euler_plan(dec, ctx: dict, steps: int, glob: torch.Tensor | None) -> EulerPlan | None:
    """The fast path for ``dec`` when it applies (``dcfm`` mode with Trend Tokens, no autograd), else None."""
    if dec.mode != "dcfm" or dec.base.trend is None or torch.is_grad_enabled():
        return None
    if (glob is None) != (dec.global_mlp is None):
        raise ValueError("DCFMDecoder: pass glob exactly when built with global_cond=True or adaln=True")
    return EulerPlan(dec, ctx, steps, glob)
