"""The batch schema every policy, dataset, env wrapper and the server share, and its validation.

A batch is a plain ``dict[str, torch.Tensor]`` (LeRobot style) in robot units; policies normalise inside.
Which fields a policy requires is its ``BatchSpec`` (``PolicyConfig.batch_spec``); "optional" below means
"unless the spec needs it". Fields a policy does not need are still checked when present.

=================  ==================  ========  =============================================
key                shape               dtype     meaning
=================  ==================  ========  =============================================
point_cloud        (B, N, 3)           float     points in the robot base frame, metres
point_rgb          (B, N, 3)           float     optional colours in [0, 1]
point_mask         (B, N)              bool      optional, True = real point (False = padding)
images             (B, V, 3, H, W)     uint8     V camera views, in ``spec.cameras`` order
depth              (B, V, H, W)        float     optional, metres >= 0, 0 = invalid
intrinsics         (B, V, 3, 3)        float     optional, pinhole K for the H x W images (fx, fy > 0)
cam_to_base        (B, V, 4, 4)        float     optional, camera (OpenCV convention) to base frame, rigid
proprio            (B, S)              float     proprioception
action_history     (B, H, A)           float     the last H executed actions, oldest first
history_mask       (B, H)              bool      optional, True = real past action
actions            (B, Tp, A)          float     training target only
action_mask        (B, Tp)             bool      optional, True = real future action (False = padding)
target/<key>       (B, K)              float     training only: a privileged value ``spec.targets`` names
=================  ==================  ========  =============================================

Every float field is finite with ``|x| <= MAX_ABS``. A batch may also carry a precomputed *point plan*, the
sparse point encoder's index work for its clouds (``PLAN_PREFIX`` keys, integer tensors: the table in
``incom.model.point_plan``); a pipeline adds it when the policy's ``BatchSpec.sample_plan`` asks for one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NoReturn, Protocol

import torch

from incom.geometry import PointSampling, camera_rig

Batch = dict[str, torch.Tensor]

OBS_KEYS = ("point_cloud", "point_rgb", "point_mask", "images", "depth", "intrinsics", "cam_to_base",
            "proprio", "action_history", "history_mask")
TARGET_KEYS = ("actions", "action_mask")
BOOL_KEYS = ("point_mask", "history_mask", "action_mask")
FLOAT_KEYS = ("point_cloud", "point_rgb", "depth", "intrinsics", "cam_to_base", "proprio", "action_history",
              "actions")
GEOMETRY_KEYS = ("intrinsics", "cam_to_base")
# Robot units (metres, radians, pixels) never come near 1e6; beyond it float32 squares and norms overflow.
MAX_ABS = 1e6
DEFAULT_POINTS = 1024  # the cloud size pipelines fuse for a policy that fixes none
DEFAULT_IMAGE_SIZE = 128  # the image side of example batches for a policy that fixes none
EXAMPLE_PROPRIO = 32  # proprio size of example batches for a spec that takes any
ROTATION_TOL = 1e-2  # calibrations written to a few decimals pass; scaled or sheared matrices do not
PLAN_PREFIX = "point_plan/"  # the keys of a batch's point plan
PLAN_POINTS = PLAN_PREFIX + "points"  # (2, P) (sample, point) of each valid point
TARGET_PREFIX = "target/"  # a privileged training target's key: TARGET_PREFIX + its obs/extra name


class SamplePlanner(Protocol):
    """What a policy asks data pipelines to add to each sample (``BatchSpec.sample_plan``), and how to batch
    such samples (a DataLoader ``collate_fn``)."""

    def __call__(self, sample: Batch) -> Batch: ...

    def collate(self, samples: list[Batch]) -> Batch: ...


@dataclass(frozen=True)
class BatchSpec:
    """The input contract of one policy: what it requires, at which sizes.

    ``needs_*`` name required fields (``needs_camera_geometry``: intrinsics + cam_to_base); the defaults
    are a plain ``PolicyConfig``'s (points + images). ``image_size`` / ``n_points`` are the sizes datasets,
    the evaluator and the server produce (``None``: the policy reads no such input, or takes any size);
    validation does not enforce them, since policies resize images and take any point count.
    ``proprio_dim`` ``None`` means "any size". ``sample_plan``: the per-sample index work the policy can take
    precomputed (InCoM's sparse encoder: ``incom.model.point_plan.PointPlanner``), None for none.
    ``targets``: privileged values (simulator state such as MS-HAB's ``goal_pos_wrt_base``) a training batch
    must carry as ``target/<key>``, (B, K) float; never an input, so evaluation and the server go without.
    """

    action_dim: int
    horizon: int
    history: int
    proprio_dim: int | None = None
    cameras: tuple[str, ...] = ()
    needs_points: bool = True
    needs_point_rgb: bool = False
    needs_images: bool = True
    needs_depth: bool = False
    needs_camera_geometry: bool = False
    image_size: int | None = None
    n_points: int | None = None
    sampling: PointSampling = field(default_factory=PointSampling)  # which pixels a pipeline fuses to points
    sample_plan: SamplePlanner | None = None
    targets: tuple[str, ...] = ()  # privileged obs/extra keys training batches carry as target/<key>

    def __post_init__(self):
        for name in ("image_size", "n_points"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"BatchSpec.{name} must be a positive int or None, got {value!r}")

    @property
    def required(self) -> tuple[str, ...]:
        """The observation fields a batch must carry."""
        flags = (("point_cloud", self.needs_points), ("point_rgb", self.needs_point_rgb),
                 ("images", self.needs_images), ("depth", self.needs_depth),
                 *((k, self.needs_camera_geometry) for k in GEOMETRY_KEYS))
        return ("proprio", "action_history", *(k for k, need in flags if need))

    @property
    def needs_cameras(self) -> bool:
        """Whether any required field comes from the cameras (a proprio-only policy's data skips them)."""
        return any((self.needs_points, self.needs_point_rgb, self.needs_images, self.needs_depth,
                    self.needs_camera_geometry))

    @property
    def cloud_points(self) -> int:
        """Points per cloud a data pipeline fuses: ``n_points``, else ``DEFAULT_POINTS``."""
        return DEFAULT_POINTS if self.n_points is None else self.n_points


def _fail(key: str, what: str) -> NoReturn:
    raise ValueError(f"batch[{key!r}] {what}")


def _check_shape(key: str, t: torch.Tensor, expect: tuple) -> None:
    ok = t.dim() == len(expect) and all(e is None or s == e for s, e in zip(t.shape, expect))
    if not ok:
        want = "(" + ", ".join("*" if e is None else str(e) for e in expect) + ")"
        _fail(key, f"has shape {tuple(t.shape)}, expected {want}")


def _check_dtype(key: str, t: torch.Tensor) -> None:
    if key in FLOAT_KEYS and not t.is_floating_point():
        _fail(key, f"must be a floating-point tensor, got {t.dtype}")
    if key in BOOL_KEYS and t.dtype != torch.bool:
        _fail(key, f"must be bool, got {t.dtype}")
    if key == "images" and t.dtype != torch.uint8:
        _fail(key, f"must be uint8 (0-255), got {t.dtype}")


def _check_magnitude(key: str, t: torch.Tensor) -> None:
    if not torch.isfinite(t).all():
        _fail(key, "contains NaN or Inf")
    peak = t.abs().max().item() if t.numel() else 0.0
    if peak > MAX_ABS:
        _fail(key, f"has values up to {peak:.3g}; robot units stay within {MAX_ABS:g}")


def _check_focal(t: torch.Tensor) -> None:
    if ((t[..., 0, 0] <= 0) | (t[..., 1, 1] <= 0)).any():
        _fail("intrinsics", "must have focal lengths fx, fy > 0 (pinhole K in pixels)")


def _check_rigid(t: torch.Tensor) -> None:
    """A rigid transform: last row 0 0 0 1 and a proper rotation (orthonormal, det +1) in the top-left 3x3."""
    if not t.numel():
        return
    last = t[..., 3, :].double()
    if (last - last.new_tensor([0.0, 0.0, 0.0, 1.0])).abs().max() > 1e-6:
        _fail("cam_to_base", "must have last row 0 0 0 1 (a rigid camera-to-base transform)")
    R = t[..., :3, :3].double()
    off = (R.transpose(-1, -2) @ R - torch.eye(3, dtype=R.dtype)).abs().max()
    if off > ROTATION_TOL or (torch.linalg.det(R) <= 0).any():
        _fail("cam_to_base", "must hold a rotation (orthonormal, det +1) in its top-left 3x3")


def _check_depth(t: torch.Tensor) -> None:
    if (t < 0).any():
        _fail("depth", "has negative values (metres, 0 = invalid)")


def _check_rgb(t: torch.Tensor) -> None:
    if t.numel() and (t.min() < 0 or t.max() > 1):
        _fail("point_rgb", f"must be in [0, 1], got [{t.min().item():.3g}, {t.max().item():.3g}] (not 0-255)")


def _check_image_size(t: torch.Tensor) -> None:
    if 0 in t.shape[-2:]:
        _fail("images", f"has an empty image size {tuple(t.shape[-2:])}")


# Range rules of single fields, run after the dtype and shape checks.
_VALUE_RULES = {"intrinsics": _check_focal, "cam_to_base": _check_rigid, "depth": _check_depth,
                "point_rgb": _check_rgb, "images": _check_image_size}


def _batch_size(batch: Batch) -> int:
    proprio = batch["proprio"]
    if proprio.dim() != 2:
        _fail("proprio", f"has shape {tuple(proprio.shape)}, expected (B, S)")
    if proprio.shape[0] == 0:
        raise ValueError("batch is empty (batch size 0)")
    return proprio.shape[0]


def _expected_shapes(batch: Batch, spec: BatchSpec, B: int) -> dict[str, tuple]:
    """Shape per key; per-point and per-view sizes follow ``point_cloud`` / ``images`` when present."""
    A, H, Tp, V = spec.action_dim, spec.history, spec.horizon, len(spec.cameras) or None
    Vi, Hi, Wi = V, None, None
    if "images" in batch and batch["images"].dim() == 5:
        Vi, Hi, Wi = (batch["images"].shape[i] for i in (1, 3, 4))
    pc = batch.get("point_cloud")
    N = pc.shape[1] if pc is not None and pc.dim() == 3 else None
    return {
        "proprio": (B, spec.proprio_dim), "action_history": (B, H, A), "history_mask": (B, H),
        "actions": (B, Tp, A), "action_mask": (B, Tp), "point_cloud": (B, None, 3),
        "images": (B, V, 3, None, None), "point_rgb": (B, N, 3), "point_mask": (B, N),
        "depth": (B, Vi, Hi, Wi), "intrinsics": (B, Vi, 3, 3), "cam_to_base": (B, Vi, 4, 4),
    }


def _check_not_empty(batch: Batch, B: int) -> None:
    mask = batch.get("point_mask")
    n_valid = mask.sum(1) if mask is not None else torch.full((B,), batch["point_cloud"].shape[1])
    if (n_valid == 0).any():
        _fail("point_cloud", "is empty (no valid points) for sample(s) "
              f"{torch.nonzero(n_valid == 0).flatten().tolist()}")


def _check_plan(batch: Batch, B: int) -> None:
    """A point plan's keys are index tensors, and it plans this batch's valid points, sample by sample."""
    keys = [k for k in batch if k.startswith(PLAN_PREFIX)]
    for key in keys:
        t = batch[key]
        if not isinstance(t, torch.Tensor) or t.is_floating_point() or t.is_complex():
            got = t.dtype if isinstance(t, torch.Tensor) else type(t).__name__
            _fail(key, f"must be an integer tensor (a point plan's indices), got {got}")
    if keys:
        _check_plan_points(batch, B)


def _check_plan_points(batch: Batch, B: int) -> None:
    """The plan's (sample, point) list counts as many points per sample as ``point_mask`` has valid."""
    points, cloud = batch.get(PLAN_POINTS), batch.get("point_cloud")
    if points is None:
        _fail(PLAN_POINTS, "is missing from the batch's point plan")
    if cloud is None or cloud.dim() != 3:
        raise ValueError("batch carries a point plan but no (B, N, 3) point_cloud")
    _check_shape(PLAN_POINTS, points, (2, None))
    rows = points[0].long()
    mask = batch.get("point_mask")
    n_valid = mask.sum(1) if mask is not None else torch.full((B,), cloud.shape[1], device=cloud.device)
    in_range = not rows.numel() or (int(rows.min()) >= 0 and int(rows.max()) < B)
    if not in_range or not torch.equal(torch.bincount(rows, minlength=B).cpu(), n_valid.cpu()):
        _fail(PLAN_POINTS, "does not plan this batch's valid points (a plan made for other points?)")


def _check_targets(batch: Batch, spec: BatchSpec, B: int) -> None:
    """A training batch carries each of ``spec.targets`` as a finite (B, K) float ``target/<key>``."""
    for name in spec.targets:
        key = TARGET_PREFIX + name
        if key not in batch:
            raise ValueError(f"batch is missing the training target {key!r}: the policy trains on the "
                             f"privileged {name!r}, so its demos must record obs/extra/{name}")
        t = batch[key]
        if not isinstance(t, torch.Tensor) or not t.is_floating_point() or t.dim() != 2:
            _fail(key, "must be a (B, K) floating-point tensor")
        _check_shape(key, t, (B, None))
        _check_magnitude(key, t)


def validate_batch(batch: Batch, spec: BatchSpec, *, train: bool = False) -> int:
    """Raise ``ValueError`` naming the first bad field; return the batch size.

    Checks, in order: required fields (``spec.required``, + ``actions`` when ``train``), tensor types, a
    non-empty batch, ``spec.targets`` when ``train``, then per field dtype, shape and values (finite,
    ``|x| <= MAX_ABS``, the range rules in the module table). An empty point cloud is an error only where the
    spec needs points. A point plan's keys must be integer tensors whose points are exactly the batch's valid
    ones, sample by sample.
    """
    if not isinstance(batch, dict):
        raise ValueError(f"batch must be a dict of tensors, got {type(batch).__name__}")  # noqa: TRY004  (contract)
    for key in spec.required + (("actions",) if train else ()):
        if key not in batch:
            raise ValueError(f"batch is missing required field {key!r}")
    for key, t in batch.items():
        if key in OBS_KEYS + TARGET_KEYS and not isinstance(t, torch.Tensor):
            _fail(key, f"must be a torch.Tensor, got {type(t).__name__}")
    B = _batch_size(batch)
    if train:
        _check_targets(batch, spec, B)
    for key, expect in _expected_shapes(batch, spec, B).items():
        if key in batch:
            _check_dtype(key, batch[key])
            _check_shape(key, batch[key], expect)
            if key in FLOAT_KEYS:
                _check_magnitude(key, batch[key])
            _VALUE_RULES.get(key, lambda t: None)(batch[key])
    if spec.needs_points:
        _check_not_empty(batch, B)
    _check_plan(batch, B)
    return B


def example_batch(spec: BatchSpec, B: int = 1, *, image_size: int | None = None, n_points: int | None = None,
                  generator: torch.Generator | None = None, with_targets: bool = False) -> Batch:
    """A valid random batch sized by ``spec`` (training targets too ``with_targets``, ``spec.targets`` as one
    of each sample's points): warm-up, benchmarks.

    Every observation field is present, camera fields where ``spec`` names cameras, so any policy finds what
    it reads: points uniform in a 2 x 2 x 1.5 m box ahead of the base (all valid), random images and colours,
    0.5-2.5 m depth seen by ``geometry.camera_rig``, N(0, 1) proprio, a full history (and chunk) of actions
    in [-1, 1]. Sizes: ``image_size`` (default the spec's, else DEFAULT_IMAGE_SIZE), ``n_points``
    (``spec.cloud_points``), proprio ``spec.proprio_dim`` (EXAMPLE_PROPRIO where any size goes).
    ``generator`` None: seeded 0, so the batch is reproducible.
    """
    g = torch.Generator().manual_seed(0) if generator is None else generator
    V, S, A, H = len(spec.cameras), spec.proprio_dim or EXAMPLE_PROPRIO, spec.action_dim, spec.history
    N = spec.cloud_points if n_points is None else n_points
    img = image_size or spec.image_size or DEFAULT_IMAGE_SIZE
    batch = {"point_cloud": torch.rand(B, N, 3, generator=g) * torch.tensor([2.0, 2.0, 1.5])
             - torch.tensor([0, 1.0, 0]),
             "point_rgb": torch.rand(B, N, 3, generator=g), "point_mask": torch.ones(B, N, dtype=torch.bool)}
    if V:
        batch["images"] = torch.randint(0, 256, (B, V, 3, img, img), generator=g, dtype=torch.uint8)
        batch["depth"] = 0.5 + 2.0 * torch.rand(B, V, img, img, generator=g)
        batch["intrinsics"], batch["cam_to_base"] = camera_rig(B, V, img, img)
    batch["proprio"] = torch.randn(B, S, generator=g)
    batch["action_history"] = torch.rand(B, H, A, generator=g) * 2 - 1
    batch["history_mask"] = torch.ones(B, H, dtype=torch.bool)
    if with_targets:
        batch["actions"] = torch.rand(B, spec.horizon, A, generator=g) * 2 - 1
        batch["action_mask"] = torch.ones(B, spec.horizon, dtype=torch.bool)
        for name in spec.targets:  # a position in the points' box
            batch[TARGET_PREFIX + name] = batch["point_cloud"][:, 0].clone()
    return batch


def cast_floats(batch: Batch, dtype: torch.dtype) -> Batch:
    """A new dict with every floating-point tensor in ``dtype`` (others, and the input, untouched)."""
    return {k: v.to(dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() else v
            for k, v in batch.items()}


def batch_to(batch: Batch, device: torch.device | str) -> Batch:
    """A new dict with every tensor on ``device`` (the input is left untouched)."""
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
