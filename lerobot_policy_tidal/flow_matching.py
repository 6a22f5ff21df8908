"""Horizon-weighted, time-biased conditional flow matching (paper §III-B, Eq. 4).

Convention of the paper (and GR00T): noise x0 at tau = 0, data x1 at tau = 1, OT path
psi_tau = (1 - tau) x0 + tau x1, target velocity x1 - x0: LeRobot's `FlowConvention.NOISE_AT_ZERO`, whose
Euler integrator (with its real-time-chunking guidance hook) samples the chunks.
"""

from __future__ import annotations

from typing import Callable

import torch
from lerobot.policies.common.flow_matching import FlowConvention
from lerobot.policies.common.flow_matching import euler_integrate as lerobot_euler_integrate
from torch import Tensor

VelocityField = Callable[
    [Tensor, Tensor], Tensor
]  # (x_tau (B, H, A), tau (B,) or per action (B, H)) -> v (B, H, A)


def sample_flow_time(
    batch_size: int,
    *,
    mode: str,
    alpha: float = 5.0,
    beta: float = 1.0,
    device: torch.device | str = "cpu",
) -> Tensor:
    """tau in [0, 1], shape (B,). `beta`: tau = 1 - u, u ~ Beta(alpha, beta), mass near the noise source."""
    if mode == "uniform":
        return torch.rand(batch_size, device=device)
    if mode == "beta":
        concentration = torch.tensor([float(alpha), float(beta)], device=device)
        u = torch.distributions.Beta(concentration[0], concentration[1]).sample((batch_size,))
        return 1.0 - u
    raise ValueError(f"Unknown flow-time sampling {mode!r}; use 'beta' or 'uniform'.")


def interpolate(x0: Tensor, x1: Tensor, tau: Tensor) -> Tensor:
    """psi_tau(x0, x1) = (1 - tau) x0 + tau x1, with tau of shape (B,)."""
    tau = tau.view(-1, *([1] * (x0.dim() - 1)))
    return (1.0 - tau) * x0 + tau * x1


def horizon_weights(
    chunk_size: int, prefix: int, prefix_weight: float, tail_weight: float, device=None
) -> Tensor:
    """w_i = prefix_weight for i < prefix (the executed part of the chunk), tail_weight otherwise. (H,)"""
    w = torch.full((chunk_size,), float(tail_weight), device=device)
    w[:prefix] = prefix_weight
    return w


def flow_matching_loss(
    v_pred: Tensor, x0: Tensor, x1: Tensor, weights: Tensor, per_sample: bool = False
) -> Tensor:
    """Weighted mean of ||v - (x1 - x0)||^2 over action dims; `weights` (B, H) already holds the pad mask.

    Normalised by the total weight so that padded steps neither count nor dilute the loss. With
    `per_sample`, one such mean per sample, (B,), for lerobot's `reduction="none"`.
    """
    per_step = (v_pred - (x1 - x0)).pow(2).mean(dim=-1) * weights  # (B, H)
    if per_sample:
        return per_step.sum(-1) / weights.sum(-1).clamp_min(1e-8)
    return per_step.sum() / weights.sum().clamp_min(1e-8)


def sample_prefix_mask(batch_size: int, chunk_size: int, max_delay: int, device=None) -> Tensor:
    """Training-time RTC's clean prefix: d ~ U{0..max_delay} per sample, True on the actions i < d. (B, H)
    bool

    LeRobot's rule for pi05 (whose sampler is private to its module); `make_flow_matching_inputs` then gives
    those actions flow time 1 (clean) and the loss leaves them out.
    """
    delays = torch.randint(0, max_delay + 1, (batch_size,), device=device)
    return torch.arange(chunk_size, device=device)[None] < delays[:, None]


def clean_prefix(previous: Tensor | None, delay: int | None, max_delay: int, like: Tensor) -> dict:
    """Training-time RTC at inference: `euler_integrate`'s hard_prefix and hard_prefix_mask, which clamp the
    chunk's first `delay` actions (those that play while it computes) to `previous`, the previous chunk's
    actions from this chunk's observation on. {} without a previous chunk or a delay. `like`: the noise (B, H,
    A).
    """
    if previous is None or not delay:
        return {}
    if delay > max_delay:
        raise ValueError(
            f"Trained RTC: this chunk's inference delay is {delay} control steps, and the checkpoint was "
            "trained "
            f"with clean prefixes of at most rtc_training_max_delay={max_delay}. Retrain with "
            f"--policy.rtc_training_max_delay>={delay}, shorten the delay, or use "
            "--policy.rtc_config.mode=guided."
        )
    if previous.shape[1] < delay:
        raise ValueError(
            f"Trained RTC: the previous chunk has {previous.shape[1]} actions left, fewer than the "
            f"delay ({delay}) it must cover."
        )
    mask = torch.zeros(like.shape, dtype=torch.bool, device=like.device)
    mask[:, :delay] = True
    prefix = torch.zeros_like(like)
    prefix[:, :delay] = previous[:, :delay].to(like)  # a (1, T, A) prefix broadcasts over the batch
    return {"hard_prefix": prefix, "hard_prefix_mask": mask}


def euler_integrate(velocity: VelocityField, x0: Tensor, num_steps: int, **rtc) -> Tensor:
    """Integrate dx/dtau = v(x, tau) from tau = 0 to 1 in `num_steps` equal Euler steps (LeRobot's
    integrator).

    With one step this is exactly x0 + v(x0, 0), the micro loop's one-step flow map (Alg. 1 line 14).
    `rtc` are LeRobot's real-time-chunking arguments (`rtc_processor`, `rtc_enabled`, `inference_delay`,
    `prev_chunk_left_over`, `execution_horizon`): the velocity is then guided towards the previous chunk; or
    `clean_prefix`'s `hard_prefix` and `hard_prefix_mask` (trained RTC): the prefix is clamped at flow time 1.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    return lerobot_euler_integrate(velocity, x0, num_steps, convention=FlowConvention.NOISE_AT_ZERO, **rtc)
