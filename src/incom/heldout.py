"""Held-out action error: how far a policy's predicted chunk is from the expert's on demos it never saw.

Much cheaper than rollouts and still informative when a small CPU budget leaves every success rate near zero.
The error is the mean squared error in the policy normaliser's units (each action dimension mapped to
[-1, 1]), over valid target steps only (``action_mask``), reported for the whole action and its base / arm
parts.
"""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from incom.batch import OBS_KEYS


def heldout_error(policy, dataset, *, samples: int = 128, batch_size: int = 16, seed: int = 0) -> dict:
    """MSE of ``policy.predict_action_chunk`` vs the dataset's target chunks on ``samples`` random windows."""
    if len(dataset) == 0:
        raise ValueError("heldout_error: the held-out dataset is empty")
    if samples < 1 or batch_size < 1:
        raise ValueError(f"heldout_error: samples and batch_size must be >= 1, got {samples}, {batch_size}")
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(dataset), generator=g)[:samples].tolist()
    loader = DataLoader(Subset(dataset, idx), batch_size=batch_size, shuffle=False)
    norm, layout = policy.normalizer, policy.layout
    sq, count = torch.zeros(layout.dim), torch.zeros(())
    policy.eval()
    with torch.no_grad():
        for batch in tqdm(loader, desc="held-out error", leave=False, dynamic_ncols=True):
            obs = {k: v.to(policy.device) for k, v in batch.items() if k in OBS_KEYS}
            noise_gen = g if policy.device.type == "cpu" else None  # a CPU generator cannot drive CUDA
            pred = policy.predict_action_chunk(obs, generator=noise_gen)
            target = batch["actions"].to(policy.device)
            if pred.shape != target.shape:
                raise ValueError(f"heldout_error: policy predicted {tuple(pred.shape)}, "
                                 f"targets are {tuple(target.shape)}")
            mask = batch.get("action_mask", torch.ones(pred.shape[:2], dtype=torch.bool)).to(pred)
            err = (norm.normalize_action(pred) - norm.normalize_action(target)) ** 2
            sq += (err * mask[..., None]).sum((0, 1)).cpu()
            count += mask.sum().cpu()
    per_dim = sq / count.clamp_min(1)
    base, arm = list(layout.base), list(layout.arm)
    return {"mse": float(per_dim.mean()), "mse_base": float(per_dim[base].mean()),
            "mse_arm": float(per_dim[arm].mean()), "samples": len(idx), "valid_steps": int(count)}
