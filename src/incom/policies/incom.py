"""The InCoM policy: encoders -> DARM -> IDPPM reweighting -> DCFM flow decoder (paper Fig. 2, Eq. 8).

L_total = L_flow + lambda_scale * L_scale + lambda_align * L_align. The observation is encoded once per chunk;
the flow sampler calls only the decoder, K times.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from torch import nn

from incom.batch import TARGET_PREFIX, Batch, BatchSpec
from incom.config import PolicyConfig, TypedConfig, ranged, replace
from incom.geometry import PointSampling
from incom.model.darm import DARM, DARMConfig
from incom.model.dcfm import DCFMDecoder
from incom.model.dense_head import DenseHead
from incom.model.flow import PREDICTIONS, TIMES, FlowHead
from incom.model.idppm import IDPPM, kinematic_activity, kinematic_target, scale_loss
from incom.model.keypoint import UNIT, PointKeypoint, keypoint_loss, planar_jitter
from incom.model.point_plan import PointPlanner, batch_plan
from incom.model.points import TOKEN_SELECTS, SparsePointEncoder
from incom.model.posenc import PositionEncoder
from incom.model.qformer import QFormerFusion
from incom.model.tokens import TokenSet
from incom.model.vision import PAPER_VISION, VisionConfig, VisionEncoder
from incom.policies.base import Policy, register_policy

SCALE_WEIGHTS = ("intent", "fixed_uniform", "single_scale")
FUSIONS = ("darm", "qformer")
DECODERS = ("dcfm", "shared", "sequential", "unidirectional", "dense")


@dataclass
class PointsConfig(TypedConfig):
    """The point path: which pixels become points (``sampling()``, incom.geometry.PointSampling's fields) and
    the sparse encoder. The defaults are the first releases' (uniform draw, Morton token cap), so an older
    config keeps its meaning."""

    n_points: int = ranged(1024, lo=1)
    max_depth: float = ranged(4.0, lo=0, lo_open=True)
    min_z: float | None = None  # ground removal: drop points at or below this base-frame height (m)
    crop: tuple[float, float, float, float, float, float] | None = None  # base-frame box x0 x1 y0 y1 z0 z1
    sampler: str = "uniform"  # uniform | voxel | fps (PointSampling)
    grid: float = ranged(0.02, lo=0, lo_open=True)  # voxel edge of the voxel / fps samplers (m)
    token_select: str = "morton"  # which voxels a level keeps over max_tokens: morton | fps (points.py)
    # The finest this many levels keep the max_tokens voxels nearest the gripper instead (Act3D's fine
    # tokens around the current position); anchor_dims: the proprio's gripper position in the base frame.
    near_levels: int = ranged(0, lo=0, hi=3)
    # Those levels' tokens carry their position relative to the gripper into c (with token_positions), not
    # the base-frame one: what a grasp needs is where the object is from the hand.
    near_relative: bool = False
    anchor_dims: tuple[int, int, int] | None = ranged(None, lo=0)
    voxel_size: float = ranged(0.05, lo=0, lo_open=True)
    channels: tuple[int, int, int] = ranged((32, 64, 128), lo=1)
    max_tokens: int | None = ranged(256, lo=1)
    use_rgb: bool = True
    # Training: each sample's point subset redrawn each epoch, seeded by (index, epoch) so resume stays exact.
    resample: bool = False

    def __post_init__(self):
        super().__post_init__()
        self.sampling()  # checks sampler and crop now, not at the first frame
        if self.token_select not in TOKEN_SELECTS:
            raise ValueError(f"PointsConfig.token_select must be one of {TOKEN_SELECTS}, "
                             f"got {self.token_select!r}")
        if self.near_relative and not self.near_levels:
            raise ValueError("PointsConfig.near_relative places the near levels' tokens from the gripper: "
                             "it needs near_levels > 0")
        PointPlanner(self.voxel_size, self.max_tokens, self.token_select, self.near_levels, self.anchor_dims)

    def sampling(self) -> PointSampling:
        return PointSampling(self.max_depth, self.min_z, self.crop, self.sampler, self.grid)


@dataclass
class InComConfig(PolicyConfig):
    dim: int = ranged(256, lo=1)
    vision: VisionConfig = field(default_factory=VisionConfig)
    points: PointsConfig = field(default_factory=PointsConfig)
    fusion: str = "darm"
    # Fused voxel tokens carry their base-frame 3D position (the shared PositionEncoder) into c: the sparse
    # CNN is translation-equivariant, so without it no token says where it is. The paper is silent on
    # positions in c; DSPv2, whose fusion DARM replaces, adds them. Q-Former queries have no place: none.
    token_positions: bool = True
    # Training only: DrQ random shift of each view by up to this many pixels (depth and principal point move
    # with it); 0 = off. Inference never shifts.
    image_shift: int = ranged(0, lo=0)
    darm: DARMConfig = field(default_factory=DARMConfig)
    qformer_queries: int = ranged(32, lo=1)
    scale_weights: str = "intent"
    history_layers: int = ranged(2, lo=1)
    history_heads: int = ranged(4, lo=1)
    history_tokens: bool = False  # also put the raw action-history tokens into c ("w/o intent modulation")
    # h_t is also a token of c (the paper's c = psi(O_t, a_{t-H:t-1})); False = the history reaches the
    # decoder only via the scale weights, which stops a policy copying its last action (causal confusion).
    intent_token: bool = True
    # Which proprio entries the policy reads (None = all); e.g. qpos + tcp pose without the joint velocities.
    proprio_dims: tuple[int, ...] | None = ranged(None, lo=0)
    kinematic_alpha: float = ranged(1.0, lo=0)  # Eq. 2's balancing coefficient (value not given in the paper)
    decoder: str = "dcfm"
    decoder_blocks: int = ranged(4, lo=1)
    decoder_heads: int = ranged(8, lo=1)
    stop_gradient: bool = True
    trend_token: bool = True
    # The decoder also reads the proprio embedding as a global vector (see DCFMDecoder); False = token only.
    global_cond: bool = False
    # Every DCFM block modulated (adaLN-Zero) by flow time + the proprio and intent embeddings (DCFMDecoder
    # docstring); the dense head adds the same vector to its queries.
    adaln: bool = False
    flow_samples: int = ranged(1, lo=1)  # (t, noise) draws per encoded observation in training (FlowHead)
    flow_steps: int = ranged(10, lo=1)
    # Inference only: scale of the flow sampler's initial noise (FlowHead); 0 = deterministic chunks. 1 (plain
    # flow-matching sampling; the paper says nothing else) by default; the CPU quick start uses 0.
    flow_temperature: float = ranged(1.0, lo=0)
    flow_draws: int = ranged(1, lo=1)  # inference only: the chunk is the mean of this many flow samples
    # What DCFM outputs: the paper's velocity, or the clean chunk (x-prediction; FlowHead docstring).
    flow_prediction: str = "velocity"
    flow_time: str = "uniform"  # how training draws flow time t (FlowHead docstring: uniform or pi0's beta)
    lambda_scale: float = ranged(1.0, lo=0)
    lambda_align: float = ranged(0.01, lo=0)
    lambda_ent: float = ranged(0.1, lo=0)
    # Training only: a privileged obs/extra key (MS-HAB's goal_pos_wrt_base, obj_pose_wrt_base: its first 3
    # entries, the base-frame position) that a soft keypoint over the points (model/keypoint.py) learns to
    # find, weighted keypoint_weight; the decoder reads the keypoint (detached) as a token of c and in its
    # global vector. None = off. Inference needs only the points.
    keypoint_target: str | None = None
    keypoint_weight: float = ranged(1.0, lo=0, lo_open=True)
    keypoint_context: bool = False  # each point scored with the cloud's pooled features too (PointKeypoint)
    keypoint_fourier: int = ranged(0, lo=0)  # sin/cos position features at this many periods (PointKeypoint)
    keypoint_stages: int = ranged(1, lo=1)  # coarse-to-fine: later stages also read positions from the last
    # Weight of the keypoint's near-target term (keypoint.near_target_loss: -log of the weight on the points
    # within keypoint_near_radius m of the target); 0 = the squared error alone (pick.md section 9: it finds
    # a far cube on the probe, and the closed loop then drops it and does not hold still).
    keypoint_near: float = ranged(0.0, lo=0)
    keypoint_near_radius: float = ranged(0.04, lo=0, lo_open=True)
    # Training only: (metres, radians) the keypoint reads each frame's cloud moved by a random planar shift
    # and turn about the base's z up to these, its estimate moved back; (0, 0) = off. Against a place prior:
    # in the closed loop the base stands where no demo stood (pick.md section 10).
    keypoint_jitter: tuple[float, ...] = ranged((0.0, 0.0), lo=0)
    # Training only: (metres, share) the head's copy of the keypoint is moved by Gaussian noise of this
    # sigma per axis and, in this share of frames, replaced by a random point of the cloud; (0, 0) = off.
    # Off: with the closed loop's error as noise the head stops reading the keypoint (pick.md section 12).
    keypoint_noise: tuple[float, ...] = ranged((0.0, 0.0), lo=0)
    # The keypoint's learning rate over the policy's: only its own loss trains it, and at the policy's rate
    # and steps it learns pick's cube far slower than the policy its actions (keypoint_probe.py).
    keypoint_lr_scale: float = ranged(1.0, lo=0, lo_open=True)

    def __post_init__(self):
        super().__post_init__()
        for name, value, allowed in (("scale_weights", self.scale_weights, SCALE_WEIGHTS),
                                     ("fusion", self.fusion, FUSIONS), ("decoder", self.decoder, DECODERS),
                                     ("flow_prediction", self.flow_prediction, PREDICTIONS),
                                     ("flow_time", self.flow_time, TIMES)):
            if value not in allowed:
                raise ValueError(f"InComConfig.{name} must be one of {allowed}, got {value!r}")
        anchor = self.points.anchor_dims  # checked where it is read: a preset's suits its own proprio only
        if self.points.near_levels and max(anchor) >= self.proprio_dim:
            raise ValueError(f"InComConfig.points.anchor_dims {anchor} lie outside the proprio's "
                             f"{self.proprio_dim} entries")
        if len(self.keypoint_jitter) != 2:
            raise ValueError("InComConfig.keypoint_jitter must be (shift metres, turn radians), got "
                             f"{self.keypoint_jitter}")
        if len(self.keypoint_noise) != 2 or self.keypoint_noise[1] > 1:
            raise ValueError("InComConfig.keypoint_noise must be (sigma metres, share in [0, 1]), got "
                             f"{self.keypoint_noise}")
        if self.proprio_dims is not None:
            bad = [i for i in self.proprio_dims if not 0 <= i < self.proprio_dim]
            if bad or not self.proprio_dims or len(set(self.proprio_dims)) != len(self.proprio_dims):
                raise ValueError("InComConfig.proprio_dims must be distinct indices in "
                                 f"[0, {self.proprio_dim}), got {self.proprio_dims}")

    def batch_spec(self) -> BatchSpec:
        """Points (+ colours with ``points.use_rgb``), images and the camera geometry DARM places patches
        with; depth optional (patches without it sit at ``vision.fallback_depth``). Samples may carry the
        sparse encoder's index plan (``sample_plan``), made once per sample by the dataset."""
        p = self.points
        return dataclasses.replace(super().batch_spec(), needs_points=True, needs_point_rgb=p.use_rgb,
                                   needs_images=True, needs_camera_geometry=True,
                                   image_size=self.vision.image_size, n_points=p.n_points,
                                   sampling=p.sampling(),
                                   sample_plan=PointPlanner(p.voxel_size, p.max_tokens, p.token_select,
                                                            p.near_levels, p.anchor_dims),
                                   targets=(self.keypoint_target,) if self.keypoint_target else ())


FETCH_TCP_XYZ = (30, 31, 32)  # Fetch's proprio: qpos 15, qvel 15, then tcp_pose_wrt_base (xyz, quaternion)

PRESETS = {
    # CPU size: a 4-layer 128-d random-init ViT at 84² (fully fine-tuned: random weights have nothing to
    # preserve), levels = layers 2/3/4, 128-d model. Deviations for learning in a CPU budget
    # (benchmarks/results/learning.md): adaLN conditioning of DCFM on the proprio alone (h_t still sets the
    # scale weights; with h_t in it the policy copies its action history), 2 flow draws per encoded
    # observation (4 closed as often, 1.24x slower: train_step.md), x-prediction, sampling at temperature
    # 0.6, 32 voxel tokens a level.
    "tiny": {"dim": 128, "decoder_heads": 4, "proprio_dim": 37, "adaln": True, "flow_samples": 2,
             "intent_token": False, "flow_prediction": "sample", "flow_temperature": 0.6,
             "vision": VisionConfig(hidden_size=128, num_heads=4, num_layers=4, levels=(2, 3, 4),
                                    image_size=84, finetune="full"),
             "points": PointsConfig(channels=(16, 32, 64), max_tokens=32, voxel_size=0.06,
                                    anchor_dims=FETCH_TCP_XYZ)},
    # Paper App. "Policy Implementation Details": DINOv2-base + rsLoRA, 256-d, 4 blocks x 8 heads, H = Tp = 8.
    "paper": {"dim": 256, "proprio_dim": 37, "vision": PAPER_VISION,
              "points": PointsConfig(channels=(64, 128, 256), max_tokens=512, voxel_size=0.04,
                                     anchor_dims=FETCH_TCP_XYZ)},
}


@register_policy("incom")
class InComPolicy(Policy):
    config_class = InComConfig

    @classmethod
    def preset_config(cls, preset: str) -> InComConfig:
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
        return cls.config_class(**PRESETS[preset])

    @classmethod
    def prepare_loaded_config(cls, cfg: InComConfig) -> InComConfig:
        # Weights come from the checkpoint, so the pretrained folder is not needed (or present) at load time.
        return replace(cfg, **{"vision.pretrained_path": None})

    def __init__(self, config: InComConfig):
        super().__init__(config)
        c, D = config, config.dim
        self.vision = VisionEncoder(c.vision)
        self.points = SparsePointEncoder(out_dim=D, channels=c.points.channels,
                                         voxel_size=c.points.voxel_size, use_rgb=c.points.use_rgb,
                                         max_tokens=c.points.max_tokens, token_select=c.points.token_select,
                                         near_levels=c.points.near_levels, anchor_dims=c.points.anchor_dims)
        self.patch_proj = nn.ModuleList(nn.Sequential(nn.Linear(c.vision.hidden_size, D), nn.LayerNorm(D))
                                        for _ in range(3))
        pos = PositionEncoder(D)
        self.fusion = (DARM(D, c.darm, pos) if c.fusion == "darm"
                       else QFormerFusion(D, pos, num_queries=c.qformer_queries))
        self.idppm = IDPPM(c.action_dim, c.vision.hidden_size, D, c.history_layers, c.history_heads,
                           c.history)
        self.level_embed = nn.Parameter(torch.randn(3, D) * 0.02)
        self.proprio_in = nn.Linear(c.proprio_dim if c.proprio_dims is None else len(c.proprio_dims), D)
        self.history_in = nn.Linear(c.action_dim, D) if c.history_tokens else None
        if c.decoder == "dense":
            self.head = DenseHead(self.layout, c.horizon, D, c.decoder_heads, c.decoder_blocks,
                                  c.global_cond or c.adaln)
        else:
            net = DCFMDecoder(self.layout, c.horizon, D, c.decoder_heads, c.decoder_blocks, mode=c.decoder,
                              stop_gradient=c.stop_gradient, trend_token=c.trend_token,
                              global_cond=c.global_cond, adaln=c.adaln)
            self.head = FlowHead(net, self.layout, c.horizon, c.flow_steps, c.flow_temperature,
                                 c.flow_prediction, c.flow_samples, c.flow_draws, c.flow_time)
        self.keypoint = (PointKeypoint(c.points.use_rgb, context=c.keypoint_context,
                                       fourier=c.keypoint_fourier, stages=c.keypoint_stages)
                         if c.keypoint_target else None)
        self.keypoint_in = nn.Linear(3, D) if c.keypoint_target else None
        # The demos' mean target, set by the first training batch: the head reads the keypoint from there.
        self.register_buffer("keypoint_centre", torch.zeros(3) if c.keypoint_target else None)
        self.register_buffer("keypoint_centred", torch.tensor(False) if c.keypoint_target else None)
        self.last_scale_weights: torch.Tensor | None = None
        self.last_keypoint: torch.Tensor | None = None  # the newest chunk's keypoint: evaluation records it

    # --- inputs --------------------------------------------------------------------------------------
    def _normalized(self, batch: Batch) -> dict:
        """New tensors only: the caller's batch is never modified."""
        B, H = batch["action_history"].shape[:2]
        n = self.normalizer
        out = {
            "proprio": n.normalize_proprio(batch["proprio"].float()),
            "action_history": n.normalize_action(batch["action_history"].float()),
            "history_mask": batch.get("history_mask", torch.ones(B, H, dtype=torch.bool, device=self.device)),
        }
        out["action_history"] = out["action_history"] * out["history_mask"][..., None]
        return out

    # --- encoder (once per chunk) --------------------------------------------------------------------
    def encode(self, batch: Batch, norm: dict, with_losses: bool = True) -> dict:
        """Observation + history -> conditioning tokens c (B, L, D), its mask, w_t and auxiliary losses
        (``with_losses=False``: none, for inference)."""
        patch_levels, v_global = self.vision(batch["images"])
        patch_pos = self.vision.patch_positions(batch.get("depth"), batch["intrinsics"].float(),
                                                batch["cam_to_base"].float(),
                                                tuple(batch["images"].shape[-2:]))
        patch_mask = torch.ones(patch_pos.shape[:2], dtype=torch.bool, device=patch_pos.device)
        patches = [TokenSet(proj(f), patch_pos, patch_mask) for proj, f in zip(self.patch_proj, patch_levels)]
        voxels = self.voxel_tokens(batch)
        fused, align, attn = self.fusion(voxels, patches, with_losses)
        origins = self._origins(batch)

        h, logits = self.idppm(norm["action_history"], norm["history_mask"], v_global)
        w = self._level_weights(logits)
        tokens, masks = [], []
        for k, level in enumerate(fused):
            if w[:, k].abs().sum() == 0:  # single_scale drops levels entirely rather than feeding zeros
                continue
            # Scaled by 3·w_k so that uniform weights leave the features unchanged.
            placed = self._placed(level, origins[k])
            tokens.append((placed + self.level_embed[k]) * (3 * w[:, k, None, None]))
            masks.append(level.mask)
        dims = self.config.proprio_dims
        proprio = self.proprio_in(norm["proprio"] if dims is None else norm["proprio"][:, list(dims)])
        extra = [proprio[:, None], h[:, None]] if self.config.intent_token else [proprio[:, None]]
        extra_mask = [torch.ones(h.shape[0], len(extra), dtype=torch.bool, device=h.device)]
        if self.history_in is not None:
            extra.append(self.history_in(norm["action_history"]))
            extra_mask.append(norm["history_mask"])
        cond = torch.cat(tokens + extra, dim=1)
        cond_mask = torch.cat(masks + extra_mask, dim=1)
        glob = self._global_vector(proprio, h)
        enc = {"cond": cond, "cond_mask": cond_mask, "glob": glob, "w": w, "logits": logits, "align": align,
               "attn": attn}
        return enc if self.keypoint is None else self._with_keypoint(batch, enc)

    def keypoint_position(self, batch: Batch) -> torch.Tensor:
        """(B, 3) the soft keypoint (metres, base frame) of a prepared batch's points (keypoint_target)."""
        return self._keypoint_and_weights(batch)[0]

    def _keypoint_and_weights(self, batch: Batch) -> tuple[torch.Tensor, list[torch.Tensor]]:
        if self.keypoint is None:
            raise ValueError("this InCoM has no keypoint: its config sets no keypoint_target")
        rgb = batch["point_rgb"].float() if self.keypoint.use_rgb else None
        xyz, mask = batch["point_cloud"].float(), self._point_mask(batch)
        if not (self.training and any(self.config.keypoint_jitter)):
            return self.keypoint.stage_weights(xyz, rgb, mask)
        moved, back = planar_jitter(xyz, *self.config.keypoint_jitter)
        keypoint, weights = self.keypoint.stage_weights(moved, rgb, mask)
        return back(keypoint), weights

    def _point_mask(self, batch: Batch) -> torch.Tensor:
        mask = batch.get("point_mask")
        if mask is None:
            mask = torch.ones(batch["point_cloud"].shape[:2], dtype=torch.bool, device=self.device)
        return mask

    def optimizer_groups(self, lr: float) -> list[dict]:
        """The keypoint's parameters at ``keypoint_lr_scale`` x ``lr``, the rest at ``lr``."""
        if self.keypoint is None or self.config.keypoint_lr_scale == 1:
            return super().optimizer_groups(lr)
        own = {id(p) for p in self.keypoint.parameters()}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in own]
        return [{"params": rest, "lr": lr},
                {"params": list(self.keypoint.parameters()), "lr": lr * self.config.keypoint_lr_scale}]

    def _with_keypoint(self, batch: Batch, enc: dict) -> dict:
        """``enc`` with the keypoint and its token appended to c (and added to the global vector); the head's
        copy is detached, so only the keypoint loss trains it."""
        kp, weights = self._keypoint_and_weights(batch)
        fed = self.keypoint_in((self._head_keypoint(kp.detach(), batch) - self.keypoint_centre) / UNIT)
        cond = torch.cat((enc["cond"], fed[:, None]), 1)
        cond_mask = torch.cat((enc["cond_mask"], enc["cond_mask"][:, :1].new_ones(len(kp), 1)), 1)
        glob = None if enc["glob"] is None else enc["glob"] + fed
        return {**enc, "cond": cond, "cond_mask": cond_mask, "glob": glob, "keypoint": kp,
                "keypoint_weights": weights}

    def _head_keypoint(self, kp: torch.Tensor, batch: Batch) -> torch.Tensor:
        """The keypoint the head reads: in training with ``keypoint_noise``, moved and partly swapped."""
        sigma, share = self.config.keypoint_noise
        if not (self.training and (sigma or share)):
            return kp
        xyz, mask = batch["point_cloud"].float(), self._point_mask(batch)
        pick = torch.multinomial(mask.float() + 1e-9, 1)[:, 0]  # a valid point of each cloud
        swapped = torch.rand(len(kp), device=kp.device) < share
        kp = torch.where(swapped[:, None], xyz[torch.arange(len(kp), device=kp.device), pick], kp)
        return kp + sigma * torch.randn_like(kp)

    def _keypoint_target(self, batch: Batch) -> torch.Tensor:
        """(B, 3) the batch's privileged position; the first training batch also sets the keypoint centre."""
        key = TARGET_PREFIX + self.config.keypoint_target
        target = batch[key].float()
        if target.shape[1] < 3:
            raise ValueError(f"batch[{key!r}] has {target.shape[1]} entries; a keypoint target starts with "
                             "a base-frame xyz position")
        target = target[:, :3]
        if self.training and not bool(self.keypoint_centred):
            self.keypoint_centre.copy_(target.mean(0))
            self.keypoint_centred.fill_(True)
        return target

    def voxel_tokens(self, batch: Batch) -> list[TokenSet]:
        """The sparse encoder's [S, M, D] token sets of the batch's points (the voxels that reach c), through
        the batch's point plan when it carries one."""
        pts_mask = self._point_mask(batch)
        plan = batch_plan(batch)
        anchor = None if plan is not None else self.points.planner.anchor(batch.get("proprio"))
        return self.points(batch["point_cloud"].float(), batch.get("point_rgb"), pts_mask, plan=plan,
                           anchor=anchor)

    def _origins(self, batch: Batch) -> list[torch.Tensor | None]:
        """Per level, the (B, 3) point c's token positions are measured from: None = the base frame."""
        p = self.config.points
        if not (p.near_levels and p.near_relative):
            return [None] * 3
        anchor = self.points.planner.anchor(batch.get("proprio"))
        return [anchor if k < p.near_levels else None for k in range(3)]

    def _placed(self, level: TokenSet, origin: torch.Tensor | None = None) -> torch.Tensor:
        """A fused level's features, plus its voxels' position encodings with ``token_positions`` (from
        ``origin``, (B, 3), when given)."""
        if not (self.config.token_positions and self.config.fusion == "darm"):
            return level.feats
        pos = level.pos if origin is None else level.pos - origin[:, None]
        return level.feats + self.fusion.pos_encoder(pos) * level.mask[..., None]

    def _global_vector(self, proprio: torch.Tensor, h: torch.Tensor) -> torch.Tensor | None:
        """What DCFM reads besides c: adaLN's proprio (+ h_t unless ``intent_token=False``), global_cond's
        proprio."""
        c = self.config
        if c.adaln:
            return proprio + h if c.intent_token else proprio
        return proprio if c.global_cond else None

    def _level_weights(self, logits: torch.Tensor) -> torch.Tensor:
        mode = self.config.scale_weights
        if mode == "intent":
            return logits.softmax(-1)
        if mode == "fixed_uniform":
            return torch.full_like(logits, 1 / 3)
        return torch.tensor([0.0, 0.0, 1.0], device=logits.device).expand_as(logits)  # single (deep) scale

    # --- training ----------------------------------------------------------------------------------------
    def forward(self, batch: Batch, generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
        batch = self.prepare_batch(batch, train=True)
        c = self.config
        if c.image_shift and self.training:
            from incom.data.augment import random_shift  # incom.data pulls in h5py; policies load without it
            batch = random_shift(batch, c.image_shift, generator)
        norm = self._normalized(batch)
        kp_target = None if self.keypoint is None else self._keypoint_target(batch)
        enc = self.encode(batch, norm)
        target = self.normalizer.normalize_action(batch["actions"].float())
        flow, logs = self.head.loss(enc["cond"], enc["cond_mask"], target, batch.get("action_mask"),
                                    generator, glob=enc["glob"])
        total = flow
        logs["loss/flow"] = flow.detach()
        if c.scale_weights == "intent":
            # Robot units: the kinematic target measures motion, which normalisation would offset and rescale.
            i_base, i_arm = kinematic_activity(batch["action_history"].float(), norm["history_mask"],
                                               self.layout, c.kinematic_alpha)
            w_star = kinematic_target(i_base, i_arm)
            l_scale = scale_loss(enc["logits"], w_star, c.lambda_ent)
            total = total + c.lambda_scale * l_scale
            logs["loss/scale"], logs["w_star"] = l_scale.detach(), w_star
        if enc["align"] is not None:
            total = total + c.lambda_align * enc["align"]
            logs["loss/align"] = enc["align"].detach()
            logs["align/sinkhorn_err"] = self.fusion.sinkhorn_err
        if kp_target is not None:
            total = total + c.keypoint_weight * self._keypoint_loss(batch, enc, kp_target, logs)
        logs["loss/total"] = total.detach()
        logs["w_t"] = enc["w"].detach()
        return total, logs

    def _keypoint_loss(self, batch: Batch, enc: dict, target: torch.Tensor, logs: dict) -> torch.Tensor:
        """``keypoint.keypoint_loss`` of the encoded keypoint, its parts logged."""
        c = self.config
        parts = keypoint_loss(enc["keypoint"], enc["keypoint_weights"], batch["point_cloud"].float(),
                              self._point_mask(batch), target, c.keypoint_near, c.keypoint_near_radius)
        logs["loss/keypoint"] = parts["squared"].detach()
        logs["keypoint/error_m"] = (enc["keypoint"] - target).detach().norm(dim=-1).mean()
        if "near" in parts:
            logs["loss/keypoint_near"] = parts["near"].detach()
        return parts["loss"]

    # --- inference -----------------------------------------------------------------------------------------
    def _predict_chunk(self, obs: Batch, generator: torch.Generator | None,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
        enc = self.encode(obs, self._normalized(obs), with_losses=False)
        self.last_scale_weights = enc["w"].detach()
        self.last_keypoint = enc["keypoint"].detach() if "keypoint" in enc else None
        actions = self.head.sample(enc["cond"], enc["cond_mask"], generator=generator, noise=noise,
                                   glob=enc["glob"])
        return self.normalizer.unnormalize_action(actions.clamp(-1, 1))
