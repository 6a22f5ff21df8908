"""Temporally misaligned training samples (paper §III-B, Eq. 3, "Dynamic Latency Injection").

From lerobot's windows (every `observation.*` key at offsets [0, N, ..., (K-1)N], actions at
[0, L)), pick per sample a stage k ~ U{0..K-1}: image at offset 0 (the frozen intent), state at kN,
target actions [kN, kN + H). Padded frames get zero loss weight. `aligned` mode is K = 1 (k = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class MisalignedSample:
    stage: Tensor  # (B,) latency stage k
    observations: dict[str, Tensor]  # key -> (B, ...) at offset kN (or 0 for intent keys)
    actions: Tensor  # (B, H, A) target chunk a[kN, kN + H)
    valid: Tensor  # (B, H) bool, False where the target action is padding


def sample_stages(
    batch_size: int, num_stages: int, device=None, generator: torch.Generator | None = None
) -> Tensor:
    return torch.randint(0, num_stages, (batch_size,), device=device, generator=generator)


def pick_misaligned(
    batch: dict[str, Tensor],
    *,
    stage: Tensor,
    chunk_size: int,
    n_action_steps: int,
    intent_keys: list[str],
    state_keys: list[str],
    action_key: str = "action",
) -> MisalignedSample:
    """Gather image@0 (`intent_keys`), state@kN (`state_keys`) and actions [kN, kN + H) per sample.

    `batch[key]` has a window dimension at dim 1: observations (B, K, ...), actions (B, L, A).
    """
    rows = torch.arange(stage.shape[0], device=stage.device)
    obs = {key: batch[key][:, 0] for key in intent_keys}
    for key in state_keys:
        obs[key] = batch[key][rows, stage]

    start = stage * n_action_steps  # (B,)
    idx = start[:, None] + torch.arange(chunk_size, device=stage.device)[None]  # (B, H)
    actions = batch[action_key][rows[:, None], idx]  # (B, H, A)
    pad = batch.get(f"{action_key}_is_pad")
    valid = torch.ones_like(idx, dtype=torch.bool) if pad is None else ~pad[rows[:, None], idx]
    return MisalignedSample(stage=stage, observations=obs, actions=actions, valid=valid)
