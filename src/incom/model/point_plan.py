"""The sparse point encoder's index work as data: a *plan*, computed once per sample, merged per batch.

Everything :class:`~incom.model.points.SparsePointEncoder` does that depends only on a sample's points (and
the encoder's voxel size, token cap and token selection) and not on its weights: the level-0 voxels and which
point is in which, each level's 3³ kernel map, each stride-2 down-sampling map and each level's kept token
sites. :class:`PointPlanner` computes it for a batch (``plan``) or for one dataset sample (``__call__``, a
plan of batch size 1 added to the sample, so it lands in the dataset's sample cache), and ``collate`` merges
per-sample plans into the batch's, equal to the plan computed on the batch. The step is then gathers,
matmuls and ``index_add`` only. A plan is flat int64 (int16/int32 in a dataset sample) and bool tensors under
``PLAN_PREFIX`` keys, so it travels in a batch dict (``batch_to``, DataLoader workers) and ``validate_batch``
knows it:

===================  ============  ==========================================================================
key (+ level l)      shape         meaning
===================  ============  ==========================================================================
points               (2, P)        (sample, point) of each valid point, in ``point_mask.nonzero()`` order
point_voxel          (P,)          its level-0 voxel
voxel_points         (L0,)         valid points per level-0 voxel (the mean-pooling divisor)
coords{l}            (L_l, 4)      level-l voxels (sample, x, y, z), sorted by key (samples in order)
pairs{l}             (2, M_l)      (in, out) voxels of the level's 3³ kernel map, grouped by kernel offset
offset_pairs{l}      (26,)         pairs per offset (dense order, centre skipped)
down{l}              (2, L_l)      (level l+1 voxel, kernel tap) of each level-l voxel, for l < 2
tokens{l}            (B, T_l)      the level's kept token voxels per sample (``select_sites``), padding 0
token_mask{l}        (B, T_l)      bool, True = a kept voxel
===================  ============  ==========================================================================

Pure index code with no weights, in the model layer so that the encoder builds the same plan itself when a
batch has none (inference); the data layer never imports it: it gets the planner from the policy's
``BatchSpec.sample_plan``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn.utils.rnn import pad_sequence
from torch.utils.data import default_collate

from incom.batch import PLAN_POINTS, PLAN_PREFIX, Batch
from incom.model.sparse_conv import DOWN, SparseTensor, cell_map, kernel_pairs, pool_points, voxel_map

LEVELS, KERNEL, STRIDE = 3, 3, 2  # the encoder's pyramid: 3 levels of 3³ convs, stride-2 down-sampling
TOKEN_SELECTS = ("morton", "fps")
_MORTON_BITS = 16
POINT_VOXEL, VOXEL_POINTS = PLAN_PREFIX + "point_voxel", PLAN_PREFIX + "voxel_points"


def level_key(name: str, level: int) -> str:
    """The plan key of one level's ``name`` (coords, pairs, offset_pairs, down, tokens, token_mask)."""
    return f"{PLAN_PREFIX}{name}{level}"


PLAN_KEYS = (PLAN_POINTS, POINT_VOXEL, VOXEL_POINTS,
             *(level_key(n, lv) for lv in range(LEVELS)
               for n in ("coords", "pairs", "offset_pairs", "tokens", "token_mask")),
             *(level_key("down", lv) for lv in range(LEVELS - 1)))


# --- token sites (the cap on tokens per level) ------------------------------------------------------------
def _spread_bits(v: torch.Tensor) -> torch.Tensor:
    """Put bit i of a 16-bit int64 at bit 3i (the standard magic-number Morton spread)."""
    v = v & 0xFFFF
    v = (v | (v << 16)) & 0x0000FF0000FF
    v = (v | (v << 8)) & 0x00F00F00F00F
    v = (v | (v << 4)) & 0x0C30C30C30C3
    return (v | (v << 2)) & 0x249249249249


def morton_keys(coords: torch.Tensor) -> torch.Tensor:
    """(L, 4) (batch, x, y, z) -> int64 keys sorting batch-major, then along a Z-order curve."""
    s = coords[:, 1:] + (1 << (_MORTON_BITS - 1))
    code = (_spread_bits(s[:, 0]) << 2) | (_spread_bits(s[:, 1]) << 1) | _spread_bits(s[:, 2])
    return (coords[:, 0] << (3 * _MORTON_BITS)) | code


def _padded_sites(coords: torch.Tensor, B: int, order: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, n_max) site indices of each sample in ``order`` (sites grouped by sample), and their validity."""
    counts = torch.bincount(coords[:, 0], minlength=B)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(int(counts.max()), device=coords.device)
    valid = slot[None, :] < counts[:, None]
    return order[(starts[:, None] + slot).clamp(max=order.numel() - 1)], valid


def _farthest_slots(pos: torch.Tensor, valid: torch.Tensor, k: int) -> torch.Tensor:
    """(B, k) slots of (B, n, 3) positions chosen by batched farthest-point sampling from slot 0."""
    B = pos.shape[0]
    rows = torch.arange(B, device=pos.device)
    dist = torch.full(valid.shape, float("inf"), device=pos.device).masked_fill(~valid, -1.0)
    chosen = torch.zeros(B, k, dtype=torch.int64, device=pos.device)
    for i in range(1, k):
        d = ((pos - pos[rows, chosen[:, i - 1]][:, None]) ** 2).sum(-1)
        dist = torch.minimum(dist, d.masked_fill(~valid, -1.0))
        chosen[:, i] = dist.argmax(1)
    return chosen


def _capped_sites(coords: torch.Tensor, sites: torch.Tensor, valid: torch.Tensor, L: int,
                  mode: str) -> torch.Tensor:
    """(B, L) sites of each sample: all of them under the cap, else the ``mode`` subset of L."""
    counts = valid.sum(1)
    over = counts > L
    if not bool(over.any()):
        return sites[:, :L]
    if mode == "fps":
        slots = _farthest_slots(coords[sites][..., 1:].float(), valid, L)
    else:
        slots = torch.arange(L, device=coords.device)[None, :] * counts[:, None] // L  # ranks j * n / L
    return torch.where(over[:, None], sites.gather(1, slots), sites[:, :L])


def select_sites(coords: torch.Tensor, B: int, cap: int | None, mode: str,
                 near: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, L) site indices of the tokens each sample keeps at one level (at most ``cap``), and their validity.

    A sample with at most ``cap`` sites keeps them all, in key order; one over the cap keeps an evenly spaced
    subset of its Morton order (``morton``) or a farthest-point subset of its sites (``fps``). ``near``
    (B, 3), the anchor in voxel units of this level: instead, the ``cap`` sites nearest it, nearest first.
    Padding slots hold 0, so a batch's selection equals its samples' selections merged (``collate``).
    """
    with torch.no_grad():
        if near is not None:
            return _nearest_sites(coords, B, cap, near)
        # Morton order is batch-major (as the sites are): each sample's sites stay together.
        order = (torch.argsort(morton_keys(coords)) if mode == "morton"
                 else torch.arange(coords.shape[0], device=coords.device))
        sites, valid = _padded_sites(coords, B, order)
        L = sites.shape[1] if cap is None else min(sites.shape[1], cap)
        kept = _capped_sites(coords, sites, valid, L, mode)
        return torch.where(valid[:, :L], kept, 0), valid[:, :L]


def _nearest_sites(coords: torch.Tensor, B: int, cap: int | None,
                   near: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``select_sites`` by distance from voxel centres to each sample's anchor (voxel units)."""
    b = coords[:, 0]
    dist = (coords[:, 1:].to(near.dtype) + 0.5 - near[b]).norm(dim=-1)
    order = torch.argsort(dist, stable=True)
    order = order[torch.argsort(b[order], stable=True)]  # samples in order, each nearest first
    sites, valid = _padded_sites(coords, B, order)
    L = sites.shape[1] if cap is None else min(sites.shape[1], cap)
    return torch.where(valid[:, :L], sites[:, :L], 0), valid[:, :L]


# --- the plan of a batch -----------------------------------------------------------------------------------
def check_cloud(point_cloud: torch.Tensor, point_mask: torch.Tensor | None) -> torch.Tensor:
    """Raise unless (B, N, 3) ``point_cloud`` with a (B, N) bool mask has a valid point in every sample;
    return the mask (all True for None)."""
    if point_cloud.dim() != 3 or point_cloud.shape[-1] != 3:
        raise ValueError(f"point_cloud must be (B, N, 3), got {tuple(point_cloud.shape)}")
    B, N = point_cloud.shape[:2]
    if point_mask is None:
        point_mask = torch.ones(B, N, dtype=torch.bool, device=point_cloud.device)
    if point_mask.shape != (B, N) or point_mask.dtype != torch.bool:
        raise ValueError(f"point_mask must be ({B}, {N}) bool, "
                         f"got {tuple(point_mask.shape)} {point_mask.dtype}")
    empty = (~point_mask.any(dim=1)).nonzero().flatten().tolist()
    if empty:
        raise ValueError(f"point_cloud is empty for sample {empty[0]} (no point with point_mask True)")
    return point_mask


def _compact(t: torch.Tensor) -> torch.Tensor:
    """int64 indices in the smallest of int16 / int32 that holds them: a quarter to half of what the sample
    cache would hold (a sample's voxel coordinates and site indices are small); merged back as int64."""
    if t.dtype != torch.int64 or not t.numel():
        return t
    lo, hi = t.aminmax()
    small = torch.iinfo(torch.int16)
    return t.to(torch.int16 if small.min <= int(lo) and int(hi) <= small.max else torch.int32)


def batch_plan(batch: Batch) -> Batch | None:
    """The plan a batch carries (its ``PLAN_PREFIX`` keys), or None."""
    plan = {k: v for k, v in batch.items() if k.startswith(PLAN_PREFIX)}
    return plan or None


@dataclass(frozen=True)
class PointPlanner:
    """The index plan of a :class:`SparsePointEncoder` with these settings (no weights, picklable).

    ``plan`` works on the float32 points the encoder sees (``InComPolicy`` casts them so); a plan made from
    other points gives other voxels, so a batch's plan must come from its own ``point_cloud``.
    ``near_levels``: the finest this many levels keep the tokens nearest an anchor (the gripper's base-frame
    position, proprio entries ``anchor_dims``) instead of ``token_select``'s; the coarser ones keep the scene.
    """

    voxel_size: float
    max_tokens: int | None
    token_select: str = "morton"
    near_levels: int = 0
    anchor_dims: tuple[int, ...] | None = None

    def __post_init__(self):
        if self.token_select not in TOKEN_SELECTS:
            raise ValueError(f"token_select must be one of {TOKEN_SELECTS}, got {self.token_select!r}")
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {self.voxel_size}")
        if self.max_tokens is not None and self.max_tokens < 1:
            raise ValueError(f"max_tokens must be >= 1 or None, got {self.max_tokens}")
        if not 0 <= self.near_levels <= LEVELS:
            raise ValueError(f"near_levels must be in [0, {LEVELS}], got {self.near_levels}")
        if self.near_levels and (self.anchor_dims is None or len(self.anchor_dims) != 3):
            raise ValueError("near_levels > 0 needs anchor_dims: the 3 proprio entries of the gripper's "
                             f"base-frame position, got {self.anchor_dims}")

    @property
    def token_key(self) -> tuple:
        """Where a SparseTensor's index-map cache keeps its kept token sites."""
        return ("tokens", self.max_tokens, self.token_select, self.near_levels)

    def anchor(self, proprio: torch.Tensor | None) -> torch.Tensor | None:
        """(B, 3) anchor of a (B, P) raw proprio (None when no level is near-selected)."""
        if not self.near_levels:
            return None
        if proprio is None:
            raise ValueError("near_levels > 0 selects tokens near the gripper: the batch needs its proprio")
        if proprio.shape[-1] <= max(self.anchor_dims):
            raise ValueError(f"anchor_dims {self.anchor_dims} lie outside the proprio's {proprio.shape[-1]} "
                             "entries")
        return proprio[..., list(self.anchor_dims)].float()

    def plan(self, point_cloud: torch.Tensor, point_mask: torch.Tensor | None,
             anchor: torch.Tensor | None = None) -> Batch:
        """The plan (module table) of a (B, N, 3) cloud and its (B, N) mask (None: every point valid);
        ``anchor`` (B, 3) in metres, needed with ``near_levels``."""
        mask = check_cloud(point_cloud, point_mask)
        B = point_cloud.shape[0]
        if self.near_levels and (anchor is None or anchor.shape != (B, 3)):
            raise ValueError(f"near_levels > 0 needs a ({B}, 3) anchor, got "
                             f"{None if anchor is None else tuple(anchor.shape)}")
        with torch.no_grad():
            coords, points, inverse, counts = voxel_map(point_cloud, mask, self.voxel_size)
            plan = {PLAN_POINTS: points, POINT_VOXEL: inverse, VOXEL_POINTS: counts}
            for level in range(LEVELS):
                near = (anchor.to(point_cloud.device) / (self.voxel_size * STRIDE ** level)
                        if level < self.near_levels else None)
                plan |= self._level(coords, B, level, near)
                if level + 1 < LEVELS:
                    coords, out_idx, tap = cell_map(coords, STRIDE)
                    plan[level_key("down", level)] = torch.stack((out_idx, tap))
        return plan

    def _level(self, coords: torch.Tensor, B: int, level: int, near: torch.Tensor | None) -> Batch:
        in_idx, out_idx, counts = kernel_pairs(coords, KERNEL)
        sites, valid = select_sites(coords, B, self.max_tokens, self.token_select, near)
        return {level_key("coords", level): coords, level_key("pairs", level): torch.stack((in_idx, out_idx)),
                level_key("offset_pairs", level): torch.tensor(counts, device=coords.device),
                level_key("tokens", level): sites, level_key("token_mask", level): valid}

    def __call__(self, sample: Batch) -> Batch:
        """One unbatched dataset sample (a new dict) with its plan (batch size 1, int16 or int32) added; a
        sample without a point cloud comes back as it is. Raises ValueError for a cloud without a point."""
        if "point_cloud" not in sample:
            return dict(sample)
        mask = sample.get("point_mask")
        if mask is not None and not bool(mask.any()):
            raise ValueError("point_cloud is empty (no point with point_mask True)")
        cloud = sample["point_cloud"].float()[None]
        proprio = sample.get("proprio")
        anchor = self.anchor(None if proprio is None else proprio[None])
        plan = self.plan(cloud, None if mask is None else mask[None], anchor)
        return {**sample, **{k: _compact(v) for k, v in plan.items()}}

    @staticmethod
    def collate(samples: list[Batch]) -> Batch:
        """A DataLoader ``collate_fn``: ``default_collate`` of the fields, and the samples' plans merged
        (``merge_plans``); samples without plans are just ``default_collate``'d."""
        planned = [any(k.startswith(PLAN_PREFIX) for k in s) for s in samples]
        if not any(planned):
            return default_collate(samples)
        if not all(planned):
            raise ValueError("collate: some samples carry a point plan and some do not")
        rest = [{k: v for k, v in s.items() if not k.startswith(PLAN_PREFIX)} for s in samples]
        return default_collate(rest) | merge_plans([batch_plan(s) for s in samples])

    def tensor(self, plan: Batch, feats: torch.Tensor) -> SparseTensor:
        """Level 0 of the (B, N, C) point ``feats`` mean-pooled as ``plan`` says, carrying the plan's index
        maps of every level in its cache (the encoder's convs and token cap then look nothing up)."""
        missing = [k for k in PLAN_KEYS if k not in plan]
        if missing:
            raise ValueError(f"the batch's point plan lacks {missing}")
        plan = {k: v if v.dtype == torch.bool else v.long() for k, v in plan.items()}  # int16 too
        pooled = pool_points(feats, plan[PLAN_POINTS], plan[POINT_VOXEL], plan[VOXEL_POINTS])
        return SparseTensor(plan[level_key("coords", 0)], pooled, 1, feats.shape[0], self._maps(plan))

    def _maps(self, plan: Batch) -> dict:
        """Level 0's index-map cache; each level's links to the next through its down-sampling entry."""
        maps: dict = {}
        for level in reversed(range(LEVELS)):
            pairs = plan[level_key("pairs", level)]
            level_maps = {KERNEL: (pairs[0], pairs[1], plan[level_key("offset_pairs", level)].tolist()),
                          self.token_key: (plan[level_key("tokens", level)],
                                           plan[level_key("token_mask", level)])}
            if level + 1 < LEVELS:
                down = plan[level_key("down", level)]
                level_maps[(DOWN, STRIDE)] = (plan[level_key("coords", level + 1)], down[0], down[1], maps)
            maps = level_maps
        return maps

    def sites(self, x: SparseTensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``select_sites`` of one level, cached on ``x`` (a planned tensor has it already)."""
        if self.token_key not in x.kmaps:
            if self.near_levels:
                raise ValueError("near_levels > 0: token sites come from a plan made with the anchor")
            x.kmaps[self.token_key] = select_sites(x.coords, x.batch_size, self.max_tokens, self.token_select)
        return x.kmaps[self.token_key]


# --- merging plans -----------------------------------------------------------------------------------------
# Vectorised over the plans (one cat per key, offsets by repeat_interleave): it runs in the loader every step.
def _exclusive(sizes: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Exclusive cumulative sum: where each of ``sizes`` starts."""
    return torch.cumsum(sizes, dim) - sizes


def _sizes(tensors: list[torch.Tensor], dim: int) -> torch.Tensor:
    return torch.tensor([t.shape[dim] for t in tensors])


def _spread(starts: torch.Tensor, sizes: torch.Tensor) -> torch.Tensor:
    """Each plan's start, repeated over its ``sizes`` entries: the offset of every concatenated entry."""
    return torch.repeat_interleave(starts, sizes)


def _merge_rows(tensors: list[torch.Tensor], starts: torch.Tensor) -> torch.Tensor:
    """(2, n_i) maps whose first row indexes a per-plan range (sample or site) -> one (2, sum n_i) map."""
    merged = torch.cat(tensors, dim=1).long()  # a new tensor: the plans' own are never written to
    merged[0] += _spread(starts, _sizes(tensors, 1)).to(merged.device)
    return merged


def _merge_pairs(pairs: list[torch.Tensor], counts: list[torch.Tensor],
                 starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Kernel maps of consecutive sub-batches -> the batch's: one segment per offset, sub-batches in order."""
    C = torch.stack(counts).cpu().long()  # (plans, offsets) pair counts
    merged = torch.cat(pairs, dim=1).long() + _spread(starts, C.sum(1)).to(pairs[0].device)
    # Output segment (offset k, plan i) is plan i's slice of offset k: its j-th pair sits at plan i's start +
    # offset k's start in plan i + j in ``merged``, and at offset k's start + earlier plans' k pairs + j out.
    delta = _exclusive(C.sum(1))[:, None] + _exclusive(C, 1) - _exclusive(C.sum(0))[None] - _exclusive(C, 0)
    src = (_spread(delta.t().flatten(), C.t().flatten()) + torch.arange(merged.shape[1])).to(merged.device)
    # row by row: index_select along dim 1 of a (2, M) tensor is several times slower
    return torch.stack([row.index_select(0, src) for row in merged]), C.sum(0).to(counts[0].device)


def _merge_tokens(tokens: list[torch.Tensor], masks: list[torch.Tensor],
                  starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B_i, T_i) token sites (padding 0) and masks -> (B, max T_i), site indices offset per plan."""
    rows = [row for t in tokens for row in t.unbind(0)]
    mask = pad_sequence([row for m in masks for row in m.unbind(0)], batch_first=True)
    offset = _spread(starts, _sizes(tokens, 0)).to(rows[0].device)
    return torch.where(mask, pad_sequence(rows, batch_first=True) + offset[:, None], 0), mask


def _merge_level(plans: list[Batch], level: int, samples: torch.Tensor, sites: torch.Tensor) -> Batch:
    key = lambda name: level_key(name, level)
    coords = [p[key("coords")] for p in plans]
    merged = torch.cat(coords).long()
    merged[:, 0] += _spread(samples, _sizes(coords, 0)).to(merged.device)
    pairs, counts = _merge_pairs([p[key("pairs")] for p in plans], [p[key("offset_pairs")] for p in plans],
                                 sites)
    tokens, mask = _merge_tokens([p[key("tokens")] for p in plans], [p[key("token_mask")] for p in plans],
                                 sites)
    return {key("coords"): merged, key("pairs"): pairs, key("offset_pairs"): counts, key("tokens"): tokens,
            key("token_mask"): mask}


def merge_plans(plans: list[Batch]) -> Batch:
    """The plans of consecutive sub-batches (e.g. one per sample) -> the plan of their concatenation, equal to
    ``PointPlanner.plan`` of the concatenated batch: site and sample indices offset, kernel-map pairs
    regrouped so each offset is one contiguous segment (as the submanifold conv reads them); int64 indices
    whatever the parts hold."""
    samples = _exclusive(_sizes([p[level_key("tokens", 0)] for p in plans], 0))
    sites = [_exclusive(_sizes([p[level_key("coords", lv)] for p in plans], 0)) for lv in range(LEVELS)]
    voxels = [p[POINT_VOXEL] for p in plans]
    out = {PLAN_POINTS: _merge_rows([p[PLAN_POINTS] for p in plans], samples),
           POINT_VOXEL: torch.cat(voxels).long() + _spread(sites[0], _sizes(voxels, 0)).to(voxels[0].device),
           VOXEL_POINTS: torch.cat([p[VOXEL_POINTS] for p in plans]).long()}
    for level in range(LEVELS):
        out |= _merge_level(plans, level, samples, sites[level])
        if level + 1 < LEVELS:
            key = level_key("down", level)
            out[key] = _merge_rows([p[key] for p in plans], sites[level + 1])
    return out
