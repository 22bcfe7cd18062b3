"""Conditional flow matching (paper Eqs. 6–7), independent of the velocity network, and the Euler sampler."""

from __future__ import annotations

import math

import torch
from torch import nn

from incom.layout import ActionLayout

PREDICTIONS = ("velocity", "sample")
TIMES = ("uniform", "beta")


def flow_path(a0: torch.Tensor, a1: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """a_t = (1 - t) a0 + t a1 and the constant target velocity u = a1 - a0; t is (B,)."""
    tt = t.view(-1, *([1] * (a1.dim() - 1)))
    return (1 - tt) * a0 + tt * a1, a1 - a0


def branch_mse(pred: torch.Tensor, target: torch.Tensor, layout: ActionLayout, mask: torch.Tensor | None):
    """Eq. 7, sum_k ||.||^2 over {base, arm}: every valid element weighs the same (one mean over all of
    them, so it does not grow with Tp or the action size); ``parts``: each branch's share of the loss."""
    mask = torch.ones(pred.shape[:2], dtype=torch.bool, device=pred.device) if mask is None else mask
    w = mask.float()[..., None]
    denom = (w.sum() * (len(layout.base) + len(layout.arm))).clamp_min(1)
    parts = {name: ((pred[..., list(idx)] - target[..., list(idx)]).pow(2) * w).sum() / denom
             for name, idx in (("base", layout.base), ("arm", layout.arm))}
    return parts["base"] + parts["arm"], parts


def time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of t in [0, 1] (scaled by 1000 like diffusion timesteps)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    ang = 1000 * t.float()[:, None] * freqs
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class FlowHead(nn.Module):
    """Wraps a net ``net(a_t, t, cond, cond_mask)`` (velocity or clean chunk): loss and K-step Euler sampling.

    ``glob`` (B, D), when given, is passed to the net as ``glob=`` (DCFM's global conditioning vector).
    ``prediction``: what the net outputs. ``velocity`` (paper Eq. 7): v, trained against u = a1 - a0.
    ``sample``: the clean chunk a1 (x-prediction), trained by MSE to a1; the sampler turns it into
    v = (a1_hat - a_t) / (1 - t). Same path and sampler, the loss re-weighted by (1 - t)^2: the mean is learnt
    at regression speed.

    ``samples``: (t, noise) draws per encoded observation in training; they share the conditioning (and DCFM's
    keys/values), so the encoder's cost is paid once for several flow-loss terms.

    ``temperature`` scales the sampler's initial noise a0 (1: sample the learned distribution; 0: integrate
    from the prior's mean, a deterministic chunk near the distribution's centre). Training is unaffected.
    ``draws`` (inference): the chunk is the mean of that many samples of one conditioning (k decoder passes).
    ``time``: how training draws t. ``uniform`` (paper Eq. 6 says no more); ``beta``: pi0's choice, the noise
    level 1 - t ~ Beta(1.5, 1) scaled to t <= 0.999, so the noisy end, where a chunk's mean is set, is drawn
    more often (its density at t = 0 is 1.5, at t = 1 zero).
    """

    def __init__(self, net: nn.Module, layout: ActionLayout, horizon: int, steps: int = 10,
                 temperature: float = 1.0, prediction: str = "velocity", samples: int = 1, draws: int = 1,
                 time: str = "uniform"):
        super().__init__()
        if temperature < 0:
            raise ValueError(f"flow temperature must be >= 0, got {temperature}")
        if samples < 1 or draws < 1:
            raise ValueError(f"flow samples and draws per observation must be >= 1, got {samples}, {draws}")
        if prediction not in PREDICTIONS:
            raise ValueError(f"flow prediction must be one of {PREDICTIONS}, got {prediction!r}")
        if time not in TIMES:
            raise ValueError(f"flow time must be one of {TIMES}, got {time!r}")
        self.net, self.layout, self.horizon = net, layout, horizon
        self.steps, self.temperature = steps, temperature
        self.prediction, self.samples, self.draws, self.time = prediction, samples, draws, time

    def loss(self, cond, cond_mask, actions, action_mask=None, generator=None, glob=None):
        k = self.samples
        rep = (lambda x: x if x is None or k == 1 else x.repeat_interleave(k, dim=0))
        actions, action_mask, kw = rep(actions), rep(action_mask), glob_kwargs(rep(glob))
        if hasattr(self.net, "prepare"):
            kw["ctx"] = self.net.prepare(cond, cond_mask, repeats=k)
        else:
            cond, cond_mask = rep(cond), rep(cond_mask)
        B = actions.shape[0]
        a0 = torch.randn(actions.shape, generator=generator, device=actions.device)
        t = self.draw_time(B, generator, actions.device)
        a_t, u = flow_path(a0, actions, t)
        out = self.net(a_t, t, cond, cond_mask, **kw)
        loss, parts = branch_mse(out, u if self.prediction == "velocity" else actions, self.layout,
                                 action_mask)
        return loss, {"loss/flow_base": parts["base"].detach(), "loss/flow_arm": parts["arm"].detach()}

    def draw_time(self, n: int, generator, device) -> torch.Tensor:
        u = torch.rand(n, generator=generator, device=device)
        # Beta(1.5, 1)'s CDF is x^1.5, so x = u^(2/3) is an exact draw that honours the generator.
        return u if self.time == "uniform" else 0.999 * (1 - u.pow(2 / 3))

    @torch.no_grad()
    def sample(self, cond, cond_mask, generator=None, noise=None, glob=None):
        """Euler from a0 ~ N(0, temperature² I) at t=0 to t=1 (``noise`` is used as given, one draw); the
        conditioning is computed once by the caller. With ``draws`` > 1 the mean of that many chunks."""
        k = 1 if noise is not None else self.draws
        if k > 1:
            cond, cond_mask = cond.repeat_interleave(k, 0), cond_mask.repeat_interleave(k, 0)
            glob = None if glob is None else glob.repeat_interleave(k, 0)
        B = cond.shape[0]
        a = noise if noise is not None else self.temperature * torch.randn(
            B, self.horizon, self.layout.dim, generator=generator, device=cond.device)
        out = self.integrate(self._velocity_net(cond, cond_mask, glob), a)
        return out.unflatten(0, (-1, k)).mean(1) if k > 1 else out

    def integrate(self, step, a: torch.Tensor) -> torch.Tensor:
        """K Euler steps from ``a`` with ``step(i, a_t)`` (what ``_velocity_net`` returns)."""
        dt = 1.0 / self.steps
        for i in range(self.steps):
            out = step(i, a)
            v = out if self.prediction == "velocity" else (out - a) / (1 - i * dt)  # t < 1 at each Euler step
            a = a + dt * v
        return a

    def _velocity_net(self, cond, cond_mask, glob):
        """``step(i, a_t)`` = the net at Euler time i / K: the net's own whole-chunk plan when it has one."""
        kw = glob_kwargs(glob)
        if hasattr(self.net, "prepare"):
            kw["ctx"] = self.net.prepare(cond, cond_mask)
        plan = self.net.euler_plan(kw["ctx"], self.steps, glob) if hasattr(self.net, "euler_plan") else None
        if plan is not None:
            return plan
        dt, B = 1.0 / self.steps, cond.shape[0]
        return lambda i, a: self.net(a, torch.full((B,), i * dt, device=cond.device), cond, cond_mask, **kw)


def glob_kwargs(glob: torch.Tensor | None) -> dict:
    # Nets without global conditioning keep the plain (a_t, t, cond, cond_mask) signature.
    return {} if glob is None else {"glob": glob}
