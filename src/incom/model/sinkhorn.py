"""Entropic optimal transport (Sinkhorn–Knopp) with masks, iterated to a tolerance."""

from __future__ import annotations

import torch

MIN_EPS = 0.02  # for costs spanning [0, 1]: exp(-1/eps) and the scalings stay inside float32's range
ACCELERATOR_CHECK_EVERY = 8  # off the CPU each tolerance check is a device-to-host sync: every 8th iteration


def sinkhorn(cost: torch.Tensor, row_mask: torch.Tensor | None = None, col_mask: torch.Tensor | None = None,
             eps: float = 0.05, iters: int = 1000, tol: float = 1e-3,
             check_every: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Transport plan T (B, N, M) with uniform marginals over valid rows/cols (rows sum to 1/N, cols to 1/M),
    and its marginal error: the largest relative row-mass error ``|T.sum(-1) * N - 1|`` over valid rows (the
    columns are exact after every iteration, so this is the whole error).

    Minimises <T, C> - eps * H(T). Iterates until the error is <= ``tol`` or ``iters`` iterations have run:
    flat costs stop after a few, peaked ones need up to hundreds. Multiplicative (not log-domain) updates,
    two batched mat-vecs an iteration, 2-3x cheaper than log-sum-exps on CPU; safe for costs spanning
    at most 1 with eps >= ``MIN_EPS``. Runs in float64 for float64 costs and in float32 otherwise (bf16 cannot
    resolve a 1e-3 tolerance), autocast off; the plan comes back in the cost's dtype. Masked rows/cols get
    zero mass. The error is checked every ``check_every`` iterations and after the last (default: every one
    on the CPU, where a check is free; ``ACCELERATOR_CHECK_EVERY`` elsewhere, where each is a sync): a sparser
    check runs up to ``check_every - 1`` iterations past the tolerance, which only brings the plan closer.
    """
    dtype = torch.float64 if cost.dtype == torch.float64 else torch.float32
    B, N, M = cost.shape
    row_mask = cost.new_ones(B, N, dtype=torch.bool) if row_mask is None else row_mask
    col_mask = cost.new_ones(B, M, dtype=torch.bool) if col_mask is None else col_mask
    row_mask = row_mask & col_mask.any(1, keepdim=True)  # a row with no column to send to gets no mass
    every = _check_every(check_every, cost.device)
    with torch.autocast(cost.device.type, enabled=False):
        c = cost.to(dtype)
        c = c - c.amin(dim=(1, 2), keepdim=True)  # shift: same plan, exp never underflows at the minimum
        kernel = torch.exp(-c / eps) * (row_mask[:, :, None] & col_mask[:, None, :])
        valid, n = row_mask.to(dtype), row_mask.sum(1, keepdim=True).clamp_min(1)
        a, b = valid / n, _uniform(col_mask, dtype)
        tiny = torch.finfo(dtype).tiny
        u, v = torch.ones_like(a), torch.ones_like(b)
        kv = _matvec(kernel, v)
        for i in range(1, iters + 1):
            u = a / kv.clamp_min(tiny)
            v = b / _matvec(kernel.transpose(1, 2), u).clamp_min(tiny)
            kv = _matvec(kernel, v)  # the row masses are u * kv; kv is also the next row update's
            if i % every and i < iters:
                continue
            err = (u * kv * n - valid).abs().amax()  # row mass / (1/n) - 1; masked rows: 0 - 0
            if err <= tol:
                break
        plan = u[:, :, None] * kernel * v[:, None, :]
    return plan.to(cost.dtype), err


def _check_every(check_every: int | None, device: torch.device) -> int:
    if check_every is None:
        return 1 if device.type == "cpu" else ACCELERATOR_CHECK_EVERY
    if isinstance(check_every, bool) or not isinstance(check_every, int) or check_every < 1:
        raise ValueError(f"sinkhorn: check_every must be an int >= 1 (or None for the device's default), "
                         f"got {check_every!r}")
    return check_every


def _matvec(matrix: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
    return (matrix @ vector[..., None]).squeeze(-1)


def _uniform(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """1/n on the n valid entries of each row of ``mask``, 0 on the rest."""
    return mask.to(dtype) / mask.sum(1, keepdim=True).clamp_min(1)
