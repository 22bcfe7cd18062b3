"""DDPM noise schedule with DDPM (ancestral) and DDIM samplers, in plain torch (diffusers-compatible maths).

Matches the settings Diffusion Policy and BRS use: ``squaredcos_cap_v2`` betas, epsilon prediction,
``clip_sample`` to [-1, 1], DDPM ``fixed_small`` variance, DDIM with ``set_alpha_to_one`` and eta = 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch


def squared_cosine_betas(num_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Nichol & Dhariwal's cosine schedule: beta_t = 1 - abar(t+1)/abar(t),
    abar(s) = cos²((s/T + .008)/1.008 · π/2)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")

    def abar(s: float) -> float:
        return math.cos((s / num_steps + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - abar(i + 1) / abar(i), max_beta) for i in range(num_steps)]
    return torch.tensor(betas, dtype=torch.float64)


def draw_noise(shape: tuple, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    """Standard normal noise from ``generator`` (on its own device, so CPU seeds work for CUDA models)."""
    gen_device = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=gen_device).to(device)


class NoiseScheduler:
    """Forward noising ``add_noise`` and the reverse samplers ``sample(..., method="ddpm"|"ddim")``.

    ``denoise_fn(x_t, t)`` receives ``t`` as a (B,) long tensor and must return the predicted noise.
    """

    def __init__(self, num_train_steps: int = 100, clip_sample: bool = True, clip_value: float = 1.0):
        self.num_train_steps = num_train_steps
        self.clip_sample = clip_sample
        self.clip_value = clip_value
        self.betas = squared_cosine_betas(num_train_steps)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)

    def _abar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """alphas_cumprod at integer steps ``t`` (1.0 for t < 0), broadcast to ``like``'s rank."""
        t = torch.as_tensor(t, device=like.device).long()
        table = self.alphas_cumprod.to(like.device)
        a = torch.where(t >= 0, table[t.clamp_min(0)], torch.ones((), dtype=table.dtype, device=like.device))
        return a.to(like.dtype).reshape(a.shape + (1,) * (like.dim() - a.dim()))

    def sample_timesteps(self, batch_size: int, device: torch.device) -> torch.Tensor:
        return torch.randint(0, self.num_train_steps, (batch_size,), device=device)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a = self._abar(t, x0)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def predict_x0(self, x_t: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a = self._abar(t, x_t)
        return (x_t - (1 - a).sqrt() * eps) / a.sqrt()

    def _clip(self, x0: torch.Tensor) -> torch.Tensor:
        return x0.clamp(-self.clip_value, self.clip_value) if self.clip_sample else x0

    def ddpm_step(self, eps: torch.Tensor, t: int, x_t: torch.Tensor,
                  generator: torch.Generator | None = None) -> torch.Tensor:
        """x_{t-1} ~ q(x_{t-1} | x_t, x0_hat) with the posterior ("fixed_small") variance."""
        abar_t, abar_prev = self._abar(torch.tensor(t), x_t), self._abar(torch.tensor(t - 1), x_t)
        alpha_t = abar_t / abar_prev
        x0 = self._clip(self.predict_x0(x_t, eps, torch.tensor(t)))
        mean = (abar_prev.sqrt() * (1 - alpha_t) * x0 + alpha_t.sqrt() * (1 - abar_prev) * x_t) / (1 - abar_t)
        if t == 0:
            return mean
        var = ((1 - abar_prev) / (1 - abar_t) * (1 - alpha_t)).clamp_min(1e-20)
        return mean + var.sqrt() * draw_noise(x_t.shape, generator, x_t.device)

    def ddim_step(self, eps: torch.Tensor, t: int, t_prev: int, x_t: torch.Tensor) -> torch.Tensor:
        """Deterministic DDIM (eta = 0) jump from step t to t_prev (t_prev < 0 means alpha_bar = 1)."""
        x0 = self._clip(self.predict_x0(x_t, eps, torch.tensor(t)))
        # Re-derive eps from the clipped x0, as diffusers does, so the update stays consistent.
        abar_t, abar_prev = self._abar(torch.tensor(t), x_t), self._abar(torch.tensor(t_prev), x_t)
        eps = (x_t - abar_t.sqrt() * x0) / (1 - abar_t).sqrt()
        return abar_prev.sqrt() * x0 + (1 - abar_prev).sqrt() * eps

    def inference_timesteps(self, num_steps: int) -> list[int]:
        """diffusers' "leading" spacing: (0, k, 2k, ...) * reversed, k = T // num_steps."""
        if not 1 <= num_steps <= self.num_train_steps:
            raise ValueError(f"num_inference_steps must be in [1, {self.num_train_steps}], got {num_steps}")
        ratio = self.num_train_steps // num_steps
        return [i * ratio for i in reversed(range(num_steps))]

    def sample(self, denoise_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x_T: torch.Tensor,
               num_steps: int, method: str = "ddpm",
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Run the reverse process from noise ``x_T``; DDPM uses ``generator`` for its per-step noise."""
        if method not in ("ddpm", "ddim"):
            raise ValueError(f"unknown sampler {method!r}; use 'ddpm' or 'ddim'")
        steps = self.inference_timesteps(num_steps)
        if method == "ddpm" and num_steps != self.num_train_steps:
            raise ValueError(f"DDPM sampling needs all {self.num_train_steps} steps, got {num_steps}; "
                             "use 'ddim'")
        x = x_T
        for i, t in enumerate(steps):
            eps = denoise_fn(x, torch.full((x.shape[0],), t, device=x.device, dtype=torch.long))
            if method == "ddpm":
                x = self.ddpm_step(eps, t, x, generator)
            else:
                x = self.ddim_step(eps, t, steps[i + 1] if i + 1 < len(steps) else -1, x)
        return x
