"""Temporally misaligned training samples (paper §III-B, Eq. 3, "Dynamic Latency Injection").

From lerobot's windows (every `observation.*` key at the same offsets, actions at [0, L)), pick per
sample a stage k ~ U{0..K-1}: image at offset 0 (the frozen intent), state at kN, target actions
[kN, kN + H), and for the motion cue (§III-C) the frame pair (kN - N, kN). Padded targets get zero
loss weight. `aligned` mode is K = 1 (k = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


def observation_offsets(n_action_steps: int, stages: int, with_motion: bool) -> list[int]:
    """Frame offsets of the observation window: kN for each stage, plus kN - N for the motion pairs."""
    offsets = {k * n_action_steps for k in range(stages)}
    if with_motion:
        offsets |= {(k - 1) * n_action_steps for k in range(stages)}
    return sorted(offsets)


@dataclass
class MisalignedSample:
    stage: Tensor  # (B,) latency stage k
    intent: dict[str, Tensor]  # camera key -> (B, C, H, W) at offset 0
    state: dict[str, Tensor]  # state key -> (B, D) at offset kN
    motion: dict[str, tuple[Tensor, Tensor]]  # camera key -> frames at (kN - N, kN)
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
    offsets: list[int],
    chunk_size: int,
    n_action_steps: int,
    intent_keys: list[str],
    state_keys: list[str],
    motion_keys: tuple[str, ...] = (),
    action_key: str = "action",
) -> MisalignedSample:
    """Gather the stage-k inputs per sample. `batch[key]` has the window at dim 1: (B, len(offsets), ...),
    except for `offsets == [0]`, which lerobot delivers without a window dimension."""
    if offsets == [0]:
        batch = {**batch, **{key: batch[key][:, None] for key in {*intent_keys, *state_keys, *motion_keys}}}
    rows = torch.arange(stage.shape[0], device=stage.device)
    position = {offset: i for i, offset in enumerate(offsets)}
    lookup = torch.full((max(offsets) - min(offsets) + 1,), -1, dtype=torch.long, device=stage.device)
    for offset, i in position.items():
        lookup[offset - min(offsets)] = i

    def at(offset: Tensor) -> Tensor:  # (B,) frame offsets -> (B,) window positions
        return lookup[offset - min(offsets)]

    now = stage * n_action_steps  # (B,)
    intent = {key: batch[key][:, position[0]] for key in intent_keys}
    state = {key: batch[key][rows, at(now)] for key in state_keys}
    motion = {
        key: (batch[key][rows, at(now - n_action_steps)], batch[key][rows, at(now)]) for key in motion_keys
    }

    idx = now[:, None] + torch.arange(chunk_size, device=stage.device)[None]  # (B, H)
    actions = batch[action_key][rows[:, None], idx]  # (B, H, A)
    pad = batch.get(f"{action_key}_is_pad")
    valid = torch.ones_like(idx, dtype=torch.bool) if pad is None else ~pad[rows[:, None], idx]
    return MisalignedSample(stage, intent, state, motion, actions, valid)
