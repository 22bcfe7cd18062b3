"""Sparse voxel convolution in plain PyTorch (MinkowskiEngine-style), checked against dense ``F.conv3d``.

MinkowskiEngine does not build here and spconv's CPU path is broken, so this is a small gather-matmul-scatter
implementation. Voxels are addressed by an int64 key ``batch | x | y | z`` (16 bits per axis, offset so
negative coordinates work). Neighbours are looked up in a dense int32 table over the batch's bounding box when
it is small (the usual case; ~2x faster than a binary search), else with ``torch.searchsorted`` on the sorted
keys; the kernel map is cached on the :class:`SparseTensor` so every submanifold conv at one level reuses it.
The index work (:func:`voxel_map`, :func:`kernel_pairs`, :func:`cell_map`) is split from the products, so a
caller can compute it ahead of the step (``incom.model.point_plan``) and hand it in through that cache.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import torch
from torch import nn

_BITS = 16
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
# |x|,|y|,|z| bound; the margin keeps key(c) + key(offset) from spilling into the next field
COORD_LIMIT = _OFFSET - 8
MAX_BATCH = 1 << (63 - 3 * _BITS)


@dataclass
class SparseTensor:
    """Features on occupied voxels. ``coords`` (L, 4) int64 = (batch, x, y, z) at this level's resolution.

    ``stride`` is the voxel size relative to the base grid (1, 2, 4 ...). ``kmaps`` caches index maps of
    these coords (shared by tensors with the same coords): kernel maps by kernel size, down-sampling maps by
    ``(DOWN, stride)``, and whatever else a caller keys there; never compare or print it.
    """

    coords: torch.Tensor
    feats: torch.Tensor
    stride: int
    batch_size: int
    kmaps: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.coords.dim() != 2 or self.coords.shape[1] != 4 or self.coords.dtype != torch.int64:
            raise ValueError(f"SparseTensor.coords must be (L, 4) int64, got {tuple(self.coords.shape)} "
                             f"{self.coords.dtype}")
        if self.feats.dim() != 2 or self.feats.shape[0] != self.coords.shape[0]:
            raise ValueError(f"SparseTensor.feats must be (L, C) with L = {self.coords.shape[0]}, "
                             f"got {tuple(self.feats.shape)}")
        if not 0 < self.batch_size <= MAX_BATCH:
            raise ValueError(f"SparseTensor.batch_size must be in 1..{MAX_BATCH}, got {self.batch_size}")

    def with_feats(self, feats: torch.Tensor) -> SparseTensor:
        """Same sites (and kernel-map cache), new features."""
        return SparseTensor(self.coords, feats, self.stride, self.batch_size, self.kmaps)


def check_coords(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Raise if a coordinate won't fit the keys; return the per-axis (min, max) of (b, x, y, z)."""
    lo, hi = coords.aminmax(dim=0)
    if int(lo[1:].min()) < -COORD_LIMIT or int(hi[1:].max()) > COORD_LIMIT:
        raise ValueError(f"voxel coordinates exceed +-{COORD_LIMIT}: "
                         "use a larger voxel_size or recentre the cloud")
    if int(lo[0]) < 0 or int(hi[0]) >= MAX_BATCH:
        raise ValueError(f"batch indices must be in 0..{MAX_BATCH - 1}, got {int(lo[0])}..{int(hi[0])}")
    return lo, hi


def encode_keys(coords: torch.Tensor) -> torch.Tensor:
    """(L, 4) int64 coords -> (L,) int64 keys, ordered batch-major, then x, y, z (sorting groups samples)."""
    if coords.numel():
        check_coords(coords)
    s = coords[:, 1:] + _OFFSET
    return (coords[:, 0] << (3 * _BITS)) | (s[:, 0] << (2 * _BITS)) | (s[:, 1] << _BITS) | s[:, 2]


def decode_keys(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`encode_keys`."""
    return torch.stack((keys >> (3 * _BITS), ((keys >> (2 * _BITS)) & _MASK) - _OFFSET,
                        ((keys >> _BITS) & _MASK) - _OFFSET, (keys & _MASK) - _OFFSET), dim=1)


def voxel_map(points: torch.Tensor, mask: torch.Tensor | None,
              voxel_size: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The occupied voxels ``floor(p / voxel_size)`` of the unmasked (B, N, 3) ``points``, and who is in each.

    Returns (coords (L, 4) sorted by key (batch-major), points (2, P) = (sample, point) of each unmasked point
    in ``mask.nonzero()`` order, inverse (P,) = its voxel, counts (L,) = points per voxel). A sample with no
    valid point simply has no sites.
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
    B, N = points.shape[:2]
    if mask is None:
        mask = torch.ones(B, N, dtype=torch.bool, device=points.device)
    if mask.shape != (B, N) or mask.dtype != torch.bool:
        raise ValueError(f"mask must be ({B}, {N}) bool, got {tuple(mask.shape)} {mask.dtype}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    b, n = mask.nonzero(as_tuple=True)
    p = points[b, n]
    if not torch.isfinite(p).all():
        raise ValueError("points contain NaN or Inf at unmasked positions")
    xyz = torch.floor(p / voxel_size).to(torch.int64)
    keys, inverse = torch.unique(encode_keys(torch.cat((b[:, None], xyz), dim=1)), return_inverse=True)
    counts = torch.bincount(inverse, minlength=keys.numel())
    return decode_keys(keys), torch.stack((b, n)), inverse, counts


def pool_points(feats: torch.Tensor, points: torch.Tensor, inverse: torch.Tensor,
                counts: torch.Tensor) -> torch.Tensor:
    """(L, C) mean of the (B, N, C) point ``feats`` in each voxel of a :func:`voxel_map`."""
    f = feats[points[0], points[1]]
    pooled = f.new_zeros(counts.numel(), f.shape[1]).index_add_(0, inverse, f)
    return pooled / counts.to(f.dtype)[:, None]


def voxelize(points: torch.Tensor, feats: torch.Tensor, mask: torch.Tensor | None,
             voxel_size: float) -> SparseTensor:
    """Mean-pool unmasked (B, N, C) point features into occupied voxels ``floor(p / voxel_size)``.

    Sites come out sorted by key (batch-major). A sample with no valid point simply has no sites.
    """
    if points.dim() == 3 and (feats.dim() != 3 or feats.shape[:2] != points.shape[:2]):
        raise ValueError(f"feats must be ({points.shape[0]}, {points.shape[1]}, C), got {tuple(feats.shape)}")
    coords, pts, inverse, counts = voxel_map(points, mask, voxel_size)
    pooled = pool_points(feats, pts, inverse, counts)
    return SparseTensor(coords, pooled, stride=1, batch_size=points.shape[0])


def _kernel_offsets(kernel_size: int, device: torch.device) -> torch.Tensor:
    """(k³, 3) offsets in dense-weight order (x slowest, z fastest), centred: d - k // 2."""
    r = range(kernel_size)
    return torch.tensor(list(itertools.product(r, r, r)), dtype=torch.int64, device=device) - kernel_size // 2


def _lookup_dense(coords: torch.Tensor, off: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                  cells_limit: int) -> torch.Tensor | None:
    """(K, L) index of the site at ``coords + off`` (-1 if empty) via a dense table over the padded
    bounding box.

    Returns None when the box is too large (far-flung outliers); the table is a flat int32 array of
    ``n_batches * box`` cells, padded by the kernel radius so every query stays in bounds and in its sample.
    """
    r = int(off.abs().max())
    size = (hi[1:] - lo[1:] + 1 + 2 * r).tolist()
    cells = (int(hi[0]) + 1) * size[0] * size[1] * size[2]
    if cells > cells_limit:
        return None
    st = torch.tensor([size[0] * size[1] * size[2], size[1] * size[2], size[2], 1], device=coords.device)
    local = torch.cat((coords[:, :1], coords[:, 1:] - lo[1:] + r), dim=1)
    flat = (local * st).sum(dim=1)
    table = torch.full((cells,), -1, dtype=torch.int32, device=coords.device)
    sites = torch.arange(coords.shape[0], dtype=torch.int32, device=coords.device)
    table[flat] = sites
    if not torch.equal(table[flat], sites):
        raise ValueError("SparseTensor.coords contain duplicate sites")
    return table[flat[None, :] + (off * st[1:]).sum(dim=1)[:, None]].long()


def _lookup_sorted(coords: torch.Tensor, off: torch.Tensor) -> torch.Tensor:
    """:func:`_lookup_dense` for any extent: a binary search of neighbour keys in the sorted site keys."""
    keys = encode_keys(coords)
    order = torch.argsort(keys)
    sorted_keys = keys[order]
    if bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
        raise ValueError("SparseTensor.coords contain duplicate sites")
    deltas = (off[:, 0] << (2 * _BITS)) + (off[:, 1] << _BITS) + off[:, 2]
    query = keys[None, :] + deltas[:, None]
    pos = torch.searchsorted(sorted_keys, query).clamp_(max=keys.numel() - 1)
    return torch.where(sorted_keys[pos] == query, order[pos], -1)


DENSE_TABLE_CELLS = 1 << 24  # 64 MB of int32 at most; beyond it the binary search is used


def kernel_pairs(coords: torch.Tensor, kernel_size: int) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """Neighbour pairs of a submanifold conv on (L, 4) ``coords``, grouped by kernel offset (centre excluded).

    Returns (in_idx, out_idx, counts): for offset k (dense order, centre skipped) the pairs are the slice
    ``sum(counts[:k]) : sum(counts[:k + 1])``, in ascending ``out_idx``; feature ``in_idx`` contributes to
    site ``out_idx``.
    """
    off = _kernel_offsets(kernel_size, coords.device)
    off = off[(off != 0).any(dim=1)]
    if coords.shape[0] == 0:
        empty = coords.new_zeros(0)
        return empty, empty, [0] * off.shape[0]
    lo, hi = check_coords(coords)
    nbr = _lookup_dense(coords, off, lo, hi, DENSE_TABLE_CELLS)
    if nbr is None:
        nbr = _lookup_sorted(coords, off)
    k_idx, out_idx = (nbr >= 0).nonzero(as_tuple=True)  # row-major: grouped by offset
    counts = torch.bincount(k_idx, minlength=off.shape[0]).tolist()
    return nbr[k_idx, out_idx], out_idx, counts


def kernel_map(x: SparseTensor, kernel_size: int) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """:func:`kernel_pairs` of ``x.coords``, cached on ``x``."""
    if kernel_size not in x.kmaps:
        x.kmaps[kernel_size] = kernel_pairs(x.coords, kernel_size)
    return x.kmaps[kernel_size]


DOWN = "down"  # SparseTensor.kmaps key (DOWN, stride): a down-sampling map of these coords


def cell_map(coords: torch.Tensor, stride: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The stride-``stride`` cells of (L, 4) ``coords``: (cell coords (M, 4) sorted by key, out_idx (L,) =
    each site's cell, tap (L,) = its position inside the cell, ``(x * s + y) * s + z``)."""
    xyz = coords[:, 1:]
    cell = torch.div(xyz, stride, rounding_mode="floor")
    local = xyz - cell * stride  # position inside the cell = kernel tap, in [0, s)³
    tap = (local[:, 0] * stride + local[:, 1]) * stride + local[:, 2]
    keys, out_idx = torch.unique(encode_keys(torch.cat((coords[:, :1], cell), dim=1)), return_inverse=True)
    return decode_keys(keys), out_idx, tap


def down_map(x: SparseTensor, stride: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """:func:`cell_map` of ``x.coords`` and the index-map cache of the cells, cached on ``x``."""
    if (DOWN, stride) not in x.kmaps:
        x.kmaps[(DOWN, stride)] = (*cell_map(x.coords, stride), {})
    return x.kmaps[(DOWN, stride)]


def _init_weight(weight: torch.Tensor, bias: torch.Tensor | None, fan_in: int) -> None:
    """Same bounds as ``nn.Conv3d``'s default init (kaiming-uniform a=sqrt(5)): U(-1/sqrt(fan_in), +)."""
    bound = 1 / math.sqrt(fan_in)
    nn.init.uniform_(weight, -bound, bound)
    if bias is not None:
        nn.init.uniform_(bias, -bound, bound)


def _segments(counts: list[int], centre: int) -> list[tuple[int, int, int]]:
    """(kernel tap, start, end) of each non-empty pair slice; ``counts`` skips the centre tap."""
    taps = [k for k in range(len(counts) + 1) if k != centre]
    ends = list(itertools.accumulate(counts))
    return [(k, e - c, e) for k, c, e in zip(taps, counts, ends) if c]


class _SubmanifoldConvFn(torch.autograd.Function):
    """Gather -> per-tap matmul -> scatter-add, with a hand-written backward that re-gathers instead of saving
    the (pairs, C) gathered features, so a conv costs O(L * C) saved memory and a handful of autograd nodes.
    """

    @staticmethod
    # index_add_ needs one dtype; CPU autocast
    @torch.amp.custom_fwd(device_type="cpu", cast_inputs=torch.float32)
    def forward(ctx, feats, weight, in_idx, out_idx, segments, centre):
        out = feats @ weight[centre]
        if segments:
            gathered = feats.index_select(0, in_idx)
            y = feats.new_empty(in_idx.numel(), weight.shape[2])
            for k, a, b in segments:
                torch.mm(gathered[a:b], weight[k], out=y[a:b])
            out.index_add_(0, out_idx, y)
        ctx.save_for_backward(feats, weight, in_idx, out_idx)
        ctx.segments, ctx.centre = segments, centre
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        feats, weight, in_idx, out_idx = ctx.saved_tensors
        segments, centre = ctx.segments, ctx.centre
        need_feats, need_weight = ctx.needs_input_grad[:2]
        grad_out = grad_out.contiguous()
        grad_feats = grad_out @ weight[centre].t() if need_feats else None
        grad_weight = None
        if need_weight:
            grad_weight = torch.zeros_like(weight)
            torch.mm(feats.t(), grad_out, out=grad_weight[centre])
        if segments:
            gathered = feats.index_select(0, in_idx) if need_weight else None
            grad_y = grad_out.index_select(0, out_idx)
            grad_g = grad_y.new_empty(in_idx.numel(), weight.shape[1]) if need_feats else None
            for k, a, b in segments:
                if need_weight:
                    torch.mm(gathered[a:b].t(), grad_y[a:b], out=grad_weight[k])
                if need_feats:
                    torch.mm(grad_y[a:b], weight[k].t(), out=grad_g[a:b])
            if need_feats:
                grad_feats.index_add_(0, in_idx, grad_g)
        return grad_feats, grad_weight, None, None, None, None


class SubmanifoldConv3d(nn.Module):
    """k³ convolution evaluated only at the input's occupied sites; empty neighbours contribute zero.

    ``weight`` is (k³, in, out) in dense order; equals ``F.conv3d(grid, dense_weight(), padding=k // 2)`` at
    the occupied sites.
    """

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int = 3, bias: bool = True):
        super().__init__()
        if kernel_size % 2 != 1:
            raise ValueError(f"SubmanifoldConv3d kernel_size must be odd, got {kernel_size}")
        self.in_ch, self.out_ch, self.kernel_size = in_ch, out_ch, kernel_size
        self.weight = nn.Parameter(torch.empty(kernel_size ** 3, in_ch, out_ch))
        self.bias = nn.Parameter(torch.empty(out_ch)) if bias else None
        _init_weight(self.weight, self.bias, in_ch * kernel_size ** 3)

    def dense_weight(self) -> torch.Tensor:
        k = self.kernel_size
        return self.weight.reshape(k, k, k, self.in_ch, self.out_ch).permute(4, 3, 0, 1, 2)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.feats.shape[1] != self.in_ch:
            raise ValueError(f"SubmanifoldConv3d expects {self.in_ch} channels, got {x.feats.shape[1]}")
        centre = self.kernel_size ** 3 // 2
        in_idx, out_idx, counts = kernel_map(x, self.kernel_size)
        out = _SubmanifoldConvFn.apply(x.feats.contiguous(), self.weight, in_idx, out_idx,
                                       _segments(counts, centre), centre)
        if self.bias is not None:
            out = out + self.bias
        return x.with_feats(out)


class SparseConv3d(nn.Module):
    """Strided downsampling conv with ``kernel_size == stride`` (non-overlapping cells, as MinkowskiEngine's
    usual 2/2 downsampler): output sites = unique(floor(coord / stride)); equals dense
    ``F.conv3d(stride=stride)`` at those sites when the dense grid's origin is a multiple of ``stride``.
    """

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int = 2, stride: int = 2, bias: bool = True):
        super().__init__()
        if kernel_size != stride or stride < 2:
            raise ValueError(f"SparseConv3d supports kernel_size == stride >= 2, got {kernel_size}, {stride}")
        self.in_ch, self.out_ch, self.kernel_size, self.stride = in_ch, out_ch, kernel_size, stride
        self.weight = nn.Parameter(torch.empty(kernel_size ** 3, in_ch, out_ch))
        self.bias = nn.Parameter(torch.empty(out_ch)) if bias else None
        _init_weight(self.weight, self.bias, in_ch * kernel_size ** 3)

    def dense_weight(self) -> torch.Tensor:
        k = self.kernel_size
        return self.weight.reshape(k, k, k, self.in_ch, self.out_ch).permute(4, 3, 0, 1, 2)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.feats.shape[1] != self.in_ch:
            raise ValueError(f"SparseConv3d expects {self.in_ch} channels, got {x.feats.shape[1]}")
        s, K = self.stride, self.kernel_size ** 3
        coords, out_idx, tap, kmaps = down_map(x, s)
        # Each (cell, tap) slot holds exactly one input voxel, so a copy (not a sum) builds the im2col matrix.
        cols = x.feats.new_zeros(coords.shape[0] * K, self.in_ch).index_copy(0, out_idx * K + tap, x.feats)
        out = cols.reshape(coords.shape[0], K * self.in_ch) @ self.weight.reshape(K * self.in_ch, self.out_ch)
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(coords, out, x.stride * s, x.batch_size, kmaps)
