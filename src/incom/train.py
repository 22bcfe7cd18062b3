"""``incom train``: the paper's training protocol on demo folders, through HF ``accelerate`` (CPU, GPUs, AMP).

Defaults follow the paper (App. Table "Training hyperparameters"): Adam, lr 1e-4, 1000 warm-up steps, cosine
decay over the run, batch 64, 100k steps. The loss weights (lambda_scale/align/ent) live in the policy config.
Gradient clipping at norm 1.0 is our choice (the paper does not say). ``--resume`` continues from the newest
checkpoint with the same weights, optimiser, scheduler, EMA, RNG and data position, so a killed and resumed
run ends bit-identical to an uninterrupted one (CPU; also with DataLoader workers when items are deterministic
per index, as ``ManiSkillH5Dataset``'s are).

Multi-GPU: ``accelerate launch -m incom train ...``; ``--batch-size`` is the global batch, split over ranks.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Sampler

from incom.batch import batch_to
from incom.checkpoint import (
    clean_checkpoints,
    latest_checkpoint,
    list_checkpoints,
    resume_point,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from incom.config import parse_overrides, replace
from incom.threads import add_threads_argument, set_threads

PAPER_WARMUP = 1000
# Settings that may change on --resume; every other one must match the run's train_config.json.
RESUME_MUTABLE = {"out", "steps", "save_every", "keep", "log_every", "num_workers", "resume",
                  "mixed_precision", "threads"}
SCALE_NAMES = ("w_S", "w_M", "w_D")


class ResumableBatchSampler(Sampler):
    """Endless batches of indices: epoch ``e`` is a permutation drawn from ``(seed, e)``, global step ``k``
    takes slice ``k mod batches_per_epoch`` of it, and each process its own part: the position is the step.
    ``epochs=True`` yields ``(index, e)`` items, so the dataset can redraw a sample's points each epoch."""

    def __init__(self, n: int, batch_size: int, seed: int, start_step: int = 0, rank: int = 0,
                 world: int = 1, epochs: bool = False):
        if batch_size % world:
            raise ValueError(f"--batch-size {batch_size} is not divisible by the {world} processes")
        if n < batch_size:
            raise ValueError(f"dataset has {n} samples, fewer than --batch-size {batch_size}")
        self.n, self.batch_size, self.seed, self.start_step = n, batch_size, seed, start_step
        self.rank, self.world, self.epochs = rank, world, epochs
        self.per_epoch = n // batch_size  # drop the ragged tail so every step sees a full batch

    def batch_at(self, step: int) -> list[int]:
        epoch, i = divmod(step, self.per_epoch)
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        order = torch.randperm(self.n, generator=g)[i * self.batch_size:(i + 1) * self.batch_size]
        part = self.batch_size // self.world
        mine = order[self.rank * part:(self.rank + 1) * part].tolist()
        return [(i, epoch) for i in mine] if self.epochs else mine

    def __iter__(self):
        step = self.start_step
        while True:
            yield self.batch_at(step)
            step += 1


def build_scheduler(optimizer: torch.optim.Optimizer, steps: int, warmup: int = PAPER_WARMUP):
    """HF cosine-with-warm-up over ``steps``; a run shorter than the warm-up warms up for 10% of its steps."""
    from transformers import get_cosine_schedule_with_warmup
    if steps < warmup:
        print(f"incom train: --steps {steps} < warm-up {warmup}; "
              f"using warm-up {int(0.1 * steps)} (10% of steps)", file=sys.stderr)
        warmup = int(0.1 * steps)
    return get_cosine_schedule_with_warmup(optimizer, num_warmup_steps=warmup, num_training_steps=steps)


def make_optimizer(params, lr: float) -> torch.optim.Optimizer:
    """Adam (the paper's) over parameters or param groups (``Policy.optimizer_groups``): the fused update
    (one kernel for all of it) on CPU and CUDA, where torch has one, else multi-tensor (foreach); same
    arithmetic, same state dict."""
    groups = list(params)
    if groups and not isinstance(groups[0], dict):
        groups = [{"params": groups}]
    tensors = [p for g in groups for p in g["params"]]
    if tensors and all(p.device.type in ("cpu", "cuda") for p in tensors):
        return torch.optim.Adam(groups, lr=lr, fused=True)
    return torch.optim.Adam(groups, lr=lr, foreach=True)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", nargs="+", help="demo folder(s); several train one multi-task policy")
    p.add_argument("--out", required=True, help="run dir (checkpoints/, tb/, train_config.json)")
    p.add_argument("--preset", choices=("tiny", "paper"), default="paper")
    p.add_argument("--policy", default="incom", help="registered policy name")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="policy config override, dotted keys, JSON values (repeatable)")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--batch-size", type=int, default=64, help="global batch (all processes together)")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--warmup", type=int, default=PAPER_WARMUP)
    p.add_argument("--grad-clip", type=float, default=1.0, help="max gradient norm; 0 disables")
    p.add_argument("--ema", type=float, default=None,
                   help="EMA max decay (e.g. 0.999), warmed up as diffusion_policy's; saved weights are EMA")
    p.add_argument("--save-every", type=int, default=5000)
    p.add_argument("--keep", type=int, default=3, help="keep the newest K checkpoints")
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--num-workers", type=int, default=2)
    p.add_argument("--sample-cache-mb", type=float, default=None,
                   help="h5 demos: each loader process keeps this many MB of finished samples (default "
                        "1024); ~0.26 MB a sample with two 128² RGB-D cameras; later epochs skip decoding")
    add_threads_argument(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mixed-precision", choices=("no", "fp16", "bf16"), default=None,
                   help="default: whatever `accelerate launch` / its config says")
    p.add_argument("--find-unused-parameters", action="store_true",
                   help="multi-GPU: let DDP skip parameters a step does not use (slower)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")


def _config_of(args: argparse.Namespace) -> dict:
    return {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "command"}


def _resolve_resume(args: argparse.Namespace) -> argparse.Namespace:
    """On --resume the saved train_config.json wins; a flag given with a different value is an error."""
    path = Path(args.out) / "train_config.json"
    if not args.resume or not path.is_file():
        return args
    saved = json.loads(path.read_text())["args"]
    defaults = argparse.ArgumentParser()
    add_arguments(defaults)
    merged = dict(vars(args))
    for key, old in saved.items():
        new = merged.get(key)
        if key in RESUME_MUTABLE or _same_setting(key, old, new):
            continue
        if new != defaults.get_default(key):
            raise ValueError(f"--resume: {path} has {key}={old!r} but the command gives {new!r}")
        merged[key] = old
    return argparse.Namespace(**merged)


def _same_setting(key: str, old, new) -> bool:
    """``--data`` folders compare as resolved paths (``demos/`` is ``demos``), other settings by value."""
    if key == "data" and old and new:
        return [Path(d).resolve() for d in old] == [Path(d).resolve() for d in new]
    return new == old


def _build_policy(args, ckpt: Path | None):
    from incom.policies import make_policy, policy_class
    from incom.policies.base import Policy
    if ckpt is not None:
        return Policy.load(ckpt / "policy")  # weights come from the checkpoint: no backbone check
    overrides = parse_overrides(args.set)
    _refuse_random_backbone(replace(policy_class(args.policy).preset_config(args.preset), **overrides))
    return make_policy(args.policy, args.preset, **overrides)


def _refuse_random_backbone(config) -> None:
    """Checked on the config before the (88 M-parameter) policy is built: a lora/frozen DINOv2 without
    pretrained weights trains adapters on a random backbone, so it needs ``vision.random_init=true``."""
    vision = getattr(config, "vision", None)
    weightless = getattr(vision, "finetune", None) in ("lora", "frozen") and not vision.pretrained_path
    if weightless and not vision.random_init:
        raise ValueError(f"vision.finetune={vision.finetune} needs the DINOv2 weights: run `huggingface-cli "
                         "download facebook/dinov2-base --local-dir weights/dinov2-base` and pass --set "
                         "vision.pretrained_path=weights/dinov2-base (or --set vision.random_init=true to "
                         "train on a random backbone on purpose)")


def _match_dataset(policy, dataset, args, acc):
    """The proprio size comes from the data unless --set gave one; another action size is a layout error."""
    from incom.policies import make_policy
    action_dim, proprio_dim = getattr(dataset, "action_dim", None), getattr(dataset, "proprio_dim", None)
    if action_dim is not None and action_dim != policy.config.action_dim:
        raise ValueError(f"the data has {action_dim}-D actions but layout {policy.config.layout!r} is "
                         f"{policy.config.action_dim}-D; pass --set layout=NAME (fetch, cobot_magic)")
    overrides = parse_overrides(args.set)
    if proprio_dim in (None, policy.config.proprio_dim) or "proprio_dim" in overrides:
        return policy
    acc.print(f"incom train: proprio_dim {policy.config.proprio_dim} -> {proprio_dim} (from the data)")
    return make_policy(args.policy, args.preset, **{**overrides, "proprio_dim": proprio_dim})


def _build_dataset(args, config):
    from incom import data
    extra = {} if args.sample_cache_mb is None else {"sample_cache_mb": args.sample_cache_mb}
    if config.batch_spec().sample_plan is not None:  # index work once per sample, kept in its cache
        extra["plans"] = True
    dataset = data.make_dataset([Path(d) for d in args.data], config, **extra)
    if not hasattr(dataset, "stats"):
        raise ValueError(f"dataset from {args.data} has no .stats() for normalisation")
    return dataset


def collate_fn(config):
    """The DataLoader ``collate_fn`` for ``config``'s samples: its planner's (merging per-sample plans), else
    None (``default_collate``)."""
    planner = config.batch_spec().sample_plan
    return None if planner is None else planner.collate


def _scalars(loss: torch.Tensor, logs: dict) -> dict[str, float]:
    out = {"loss/total": float(loss.detach())}
    for key, value in logs.items():
        if isinstance(value, torch.Tensor) and key == "w_t" and value.dim() == 2 and value.shape[1] == 3:
            out.update({f"scale/{n}": float(m) for n, m in zip(SCALE_NAMES, value.detach().float().mean(0))})
        elif isinstance(value, (int, float)) or (isinstance(value, torch.Tensor) and value.numel() == 1):
            out[key] = float(value)
    return out


class _Run:
    """The live training objects of one process; ``state()`` / ``load()`` are what a checkpoint holds.
    ``train_seconds``: the training loop's wall-clock over every sitting (None once a checkpoint that predates
    it was resumed), so a resumed run still tells how long it trained."""

    def __init__(self, args, accelerator, policy, ema, optimizer, scheduler, sampler_meta):
        self.args, self.acc, self.policy, self.ema = args, accelerator, policy, ema
        self.optimizer, self.scheduler, self.sampler_meta = optimizer, scheduler, sampler_meta
        self.seconds_before, self.loop_start = 0.0, time.perf_counter()

    def train_seconds(self) -> float | None:
        if self.seconds_before is None:
            return None
        return self.seconds_before + time.perf_counter() - self.loop_start

    def state(self, step: int) -> dict:
        from accelerate.utils import gather_object
        scaler = self.acc.scaler
        return {
            "step": step,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
            # With EMA the policy/ dir holds the averaged weights, so the raw ones travel here.
            "model": self.acc.unwrap_model(self.policy).state_dict() if self.ema is not None else None,
            "scaler": scaler.state_dict() if scaler is not None else None,
            "rng": gather_object([rng_state()]),
            "sampler": self.sampler_meta,
            "args": _config_of(self.args),
            "train_seconds": self.train_seconds(),
        }

    def load(self, state: dict, ckpt: Path) -> None:
        if state["sampler"] != self.sampler_meta:
            raise ValueError(f"{ckpt}: data changed since the checkpoint "
                             f"(saved sampler {state['sampler']}, now {self.sampler_meta})")
        if (state["ema"] is None) != (self.ema is None):
            raise ValueError(f"{ckpt}: --ema differs from the checkpoint's")
        if state["model"] is not None:
            self.policy.load_state_dict(state["model"])
        if self.ema is not None:
            self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.seconds_before = state.get("train_seconds")
        self.scheduler.load_state_dict(state["scheduler"])
        if state["scaler"] is not None and self.acc.scaler is not None:
            self.acc.scaler.load_state_dict(state["scaler"])

    def weights_to_save(self):
        policy = self.acc.unwrap_model(self.policy)
        if self.ema is None:
            return policy
        # AveragedModel averages parameters only; buffers (normaliser, running stats) come from the live one.
        for mine, live in zip(self.ema.module.buffers(), policy.buffers()):
            mine.copy_(live)
        return self.ema.module


EMA_INV_GAMMA, EMA_POWER = 1.0, 0.75  # diffusion_policy's EMAModel defaults


def _ema_decay(updates: int, max_decay: float) -> float:
    """diffusion_policy's EMAModel warm-up for the update after ``updates`` earlier ones: 0 for the first two,
    then min(max_decay, 1 - (1 + (updates - 1) / inv_gamma) ** -power)."""
    step = updates - 1
    if step <= 0:
        return 0.0
    return min(max_decay, 1.0 - (1.0 + step / EMA_INV_GAMMA) ** -EMA_POWER)


def _warmup_ema_fn(max_decay: float):
    @torch.no_grad()
    def update(ema_params: list, live_params: list, n_averaged: torch.Tensor) -> None:
        # n_averaged is an AveragedModel buffer, so the warm-up step count comes back from the checkpoint.
        torch._foreach_lerp_(ema_params, live_params, 1.0 - _ema_decay(int(n_averaged), max_decay))
    return update


def _make_ema(policy, decay: float | None):
    """EMA up to ``decay`` with diffusion_policy's warm-up (inv_gamma 1, power 0.75), not a constant decay."""
    if decay is None:
        return None
    if not 0.0 < decay < 1.0:
        raise ValueError(f"--ema must be in (0, 1), got {decay}")
    from torch.optim.swa_utils import AveragedModel
    return AveragedModel(policy, multi_avg_fn=_warmup_ema_fn(decay), use_buffers=False)


def _write_train_config(args, out: Path) -> None:
    import shlex
    payload = {"args": _config_of(args), "command": shlex.join(sys.argv)}
    tmp = out / ".train_config.json.tmp"
    tmp.write_text(json.dumps(payload, indent=2, default=str))
    tmp.replace(out / "train_config.json")


def main(args: argparse.Namespace) -> int:
    from accelerate import Accelerator, DistributedDataParallelKwargs
    from accelerate.utils import set_seed
    args = _resolve_resume(args)
    out = Path(args.out)
    if not args.data:
        raise ValueError("incom train: --data DIR [DIR ...] is required")
    if not args.resume and list_checkpoints(out):
        raise ValueError(f"{out} already has checkpoints; pass --resume or choose a new --out")
    for flag in ("steps", "save_every", "batch_size", "log_every", "keep"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    set_threads(args.threads)
    acc = Accelerator(mixed_precision=args.mixed_precision,
                      kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=args.find_unused_parameters)])
    set_seed(args.seed, device_specific=True)
    ckpt, state = _resume(out, acc, args.keep) if args.resume else (None, None)
    start = state["step"] if state is not None else 0
    if args.resume:
        acc.print(f"incom train: resuming {ckpt} at step {start}" if ckpt else
                  f"incom train: --resume but no checkpoint in {out}; starting fresh")
    policy = _build_policy(args, ckpt)
    dataset = _build_dataset(args, policy.config)
    if state is None:
        policy = _match_dataset(policy, dataset, args, acc)
        policy.set_normalization(dataset.stats())
    optimizer = make_optimizer(policy.optimizer_groups(args.lr), args.lr)
    scheduler = build_scheduler(optimizer, args.steps, args.warmup)
    ema = _make_ema(policy, args.ema)
    meta = {"seed": args.seed, "n": len(dataset), "batch_size": args.batch_size}
    run = _Run(args, acc, policy, ema, optimizer, scheduler, meta)
    if state is not None:
        run.load(state, ckpt)
    run.policy, run.optimizer = acc.prepare(policy, optimizer)
    if ema is not None:
        ema.to(acc.device)  # averaging on the training device avoids a device-to-host copy every step
    if acc.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        _write_train_config(args, out)
    # The epoch travels with each index (not as dataset state), so DataLoader workers and resume both see it.
    resample = getattr(getattr(policy.config, "points", None), "resample", False)
    sampler = ResumableBatchSampler(len(dataset), args.batch_size, args.seed, start, acc.process_index,
                                    acc.num_processes, epochs=resample)
    # A private generator keeps DataLoader's worker-seed draw off the global RNG that resume restores.
    loader = DataLoader(dataset, batch_sampler=sampler, num_workers=args.num_workers,
                        collate_fn=collate_fn(policy.config), pin_memory=acc.device.type == "cuda",
                        generator=torch.Generator().manual_seed(args.seed * 1_000_003 + start))
    if state is not None:
        _restore_rng(state["rng"], acc, args.seed + start)
    _loop(run, loader, start, out)
    seconds = run.train_seconds()
    took = "?" if seconds is None else f"{seconds:.1f}"
    acc.print(f"incom train: {args.steps} steps done ({took} s of training over every sitting); "
              f"newest checkpoint {latest_checkpoint(out)}")
    return 0


def _resume(out: Path, acc, keep: int) -> tuple[Path | None, dict | None]:
    """The newest intact checkpoint and its trainer state (or none); then, once every process has read its
    own, the main one deletes what killed writes and prunes left."""
    ckpt, state = resume_point(out) or (None, None)
    acc.wait_for_everyone()
    if acc.is_main_process:
        clean_checkpoints(out, keep, protect=ckpt)
    return ckpt, state


def _restore_rng(states: list[dict], acc, fallback_seed: int) -> None:
    if len(states) == acc.num_processes:
        set_rng_state(states[acc.process_index])
        return
    from accelerate.utils import set_seed
    acc.print(f"incom train: checkpoint came from {len(states)} processes, now {acc.num_processes}; "
              f"RNG re-seeded ({fallback_seed}), so the run is no longer bit-exact")
    set_seed(fallback_seed, device_specific=True)


def _loop(run: _Run, loader: DataLoader, start: int, out: Path) -> None:
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm
    args, acc = run.args, run.acc
    writer = SummaryWriter(str(out / "tb")) if acc.is_main_process else None
    bar = tqdm(total=args.steps, initial=start, desc="train", disable=not acc.is_main_process,
               dynamic_ncols=True)
    run.policy.train()
    batches, t0, step = iter(loader), time.perf_counter(), start
    run.loop_start = t0
    while step < args.steps:
        batch = batch_to(next(batches), acc.device)
        loss, logs = run.policy(batch)
        acc.backward(loss)
        grad_norm = (acc.clip_grad_norm_(run.policy.parameters(), args.grad_clip) if args.grad_clip > 0
                     else None)
        run.optimizer.step()
        run.scheduler.step()
        run.optimizer.zero_grad(set_to_none=True)
        if run.ema is not None:
            run.ema.update_parameters(acc.unwrap_model(run.policy))
        step += 1
        bar.update(1)
        if writer is not None and (step % args.log_every == 0 or step == args.steps):
            scalars = _scalars(loss, logs)
            scalars["lr"] = run.scheduler.get_last_lr()[0]
            scalars["perf/steps_per_s"] = (step - start) / (time.perf_counter() - t0)
            if grad_norm is not None:
                scalars["grad_norm"] = float(grad_norm)
            for key, value in scalars.items():
                writer.add_scalar(key, value, step)
            bar.set_postfix({k.split("/")[-1]: f"{v:.4g}" for k, v in scalars.items()
                             if k.startswith("loss/")})
        if step % args.save_every == 0 or step == args.steps:
            _save(run, step, out)
    bar.close()
    if writer is not None:
        writer.close()


def _save(run: _Run, step: int, out: Path) -> None:
    state = run.state(step)  # every process takes part (gathers RNG states)
    if run.acc.is_main_process:
        save_checkpoint(out, step, run.weights_to_save(), state, keep=run.args.keep)
    run.acc.wait_for_everyone()
