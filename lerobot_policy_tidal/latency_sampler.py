"""Temporally misaligned training samples (paper §III-B, Eq. 3, "Dynamic Latency Injection").

From lerobot's windows (every `observation.*` key at the same offsets, actions at [0, L)), pick per
sample a stage k ~ U{0..K-1} (or several distinct stages of one window, which share its intent): image at
offset 0 (the frozen intent), state at o_k = kN, target actions [o_k, o_k + H), and for the motion cue
(§III-C) the frame pair (p_k, o_k), p_k = kN - N.
Trained for a deployment latency, o_k and p_k are the frames that deployment observes instead
(`deployment_offsets`). Padded targets get zero loss weight. `aligned` mode is K = 1 (k = 0).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import torch
from chunk_timing import observation_steps
from torch import Tensor


def deployment_offsets(
    held: Sequence[int], n_action_steps: int, stages: int, refresh_steps: int
) -> tuple[list[int], list[int]]:
    """(o_k, p_k) for k < stages: the frames stage k's micro step and its micro-cam partner observe, counted
    from the macro call's frame, when call i holds held[i % len(held)] steps (all 0: o_k = kN, p_k = kN - N).

    Read in the second macro cycle of an episode, where the partner of stage 0 (the last micro step of the
    previous cycle) exists and the timeline has reached its steady state.
    """
    start = refresh_steps
    steps = observation_steps(held, start + stages * n_action_steps + 1)
    state = [steps[start + k * n_action_steps] - steps[start] for k in range(stages)]
    partner = [steps[start + (k - 1) * n_action_steps] - steps[start] for k in range(stages)]
    return state, partner


def observation_offsets(
    state_offsets: Sequence[int], partner_offsets: Sequence[int], with_motion: bool
) -> list[int]:
    """Frame offsets of the observation window: every stage's state, plus the motion partners."""
    offsets = set(state_offsets)
    if with_motion:
        offsets |= set(partner_offsets)
    return sorted(offsets)


@dataclass
class MisalignedSample:
    """M stage samples drawn from B windows (M = B x stages per window); `window[m]` is sample m's window."""

    stage: Tensor  # (M,) latency stage k
    window: Tensor  # (M,) the batch row (window) each stage sample comes from
    intent: dict[str, Tensor]  # camera key -> (B, C, H, W) at offset 0, one per window
    state: dict[str, Tensor]  # state key -> (M, D) at offset o_k
    motion: dict[str, tuple[Tensor, Tensor]]  # camera key -> (M, ...) frames at (p_k, o_k)
    actions: Tensor  # (M, H, A) target chunk a[o_k, o_k + H)
    valid: Tensor  # (M, H) bool, False where the target action is padding


def sample_stages(
    batch_size: int,
    num_stages: int,
    device=None,
    generator: torch.Generator | None = None,
    per_window: int = 1,
) -> Tensor:
    """(batch_size * per_window,) stages: per_window distinct k ~ U{0..num_stages-1} per window,
    window-major."""
    if per_window == 1:
        return torch.randint(0, num_stages, (batch_size,), device=device, generator=generator)
    scores = torch.rand(batch_size, num_stages, device=device, generator=generator)
    return scores.argsort(dim=1)[:, :per_window].reshape(-1)


def pick_misaligned(
    batch: dict[str, Tensor],
    *,
    stage: Tensor,
    offsets: list[int],
    chunk_size: int,
    state_offsets: Sequence[int],
    partner_offsets: Sequence[int],
    intent_keys: list[str],
    state_keys: list[str],
    motion_keys: tuple[str, ...] = (),
    action_key: str = "action",
) -> MisalignedSample:
    """Gather the stage-k inputs of each stage sample. `batch[key]` has the window at dim 1: (B, len(offsets),
    ...), except for `offsets == [0]`, which lerobot delivers without a window dimension. `stage` holds
    M = B x s stages, s per window, window-major (`sample_stages(..., per_window=s)`)."""
    if offsets == [0]:
        batch = {**batch, **{key: batch[key][:, None] for key in {*intent_keys, *state_keys, *motion_keys}}}
    windows = batch[action_key].shape[0]
    if stage.shape[0] % windows:
        raise ValueError(f"{stage.shape[0]} stages do not split evenly over {windows} windows")
    rows = torch.arange(windows, device=stage.device).repeat_interleave(stage.shape[0] // windows)  # (M,)
    position = {offset: i for i, offset in enumerate(offsets)}
    lookup = torch.full((max(offsets) - min(offsets) + 1,), -1, dtype=torch.long, device=stage.device)
    for offset, i in position.items():
        lookup[offset - min(offsets)] = i

    def at(offset: Tensor) -> Tensor:  # (M,) frame offsets -> (M,) window positions
        return lookup[offset - min(offsets)]

    now = torch.tensor(list(state_offsets), device=stage.device)[stage]  # (M,) o_k
    before = torch.tensor(list(partner_offsets), device=stage.device)[stage]  # (M,) p_k
    intent = {key: batch[key][:, position[0]] for key in intent_keys}
    state = {key: batch[key][rows, at(now)] for key in state_keys}
    motion = {key: (batch[key][rows, at(before)], batch[key][rows, at(now)]) for key in motion_keys}

    idx = now[:, None] + torch.arange(chunk_size, device=stage.device)[None]  # (M, H)
    actions = batch[action_key][rows[:, None], idx]  # (M, H, A)
    pad = batch.get(f"{action_key}_is_pad")
    valid = torch.ones_like(idx, dtype=torch.bool) if pad is None else ~pad[rows[:, None], idx]
    return MisalignedSample(stage, rows, intent, state, motion, actions, valid)


def roll_forward_offsets(batch_size: int, max_delay: int, device=None) -> Tensor:
    """VLASH's training offsets: o ~ U{0..max_delay} per sample, the steps from a chunk's image to its first
    action. (B,)"""
    return torch.randint(0, max_delay + 1, (batch_size,), device=device)


def roll_forward(
    sample: MisalignedSample,
    actions: Tensor,
    pad: Tensor | None,
    offsets: Tensor,
    *,
    chunk_size: int,
    state_key: str,
    state_dims: Sequence[int],
    action_dims: Sequence[int],
    to_state: Callable[[Tensor], Tensor],
) -> MisalignedSample:
    """`sample` (stage 0) with VLASH's roll-forward: targets a[o, o + H) of its window, and the state's
    `state_dims` replaced by `to_state(a[o - 1][action_dims])` (the command in the state's normalised units)
    where o > 0. `actions`, `pad`: the batch's (B, L, A) window and its padding."""
    rows = sample.window
    idx = offsets[:, None] + torch.arange(chunk_size, device=offsets.device)[None]  # (M, H)
    targets = actions[rows[:, None], idx]
    valid = torch.ones_like(idx, dtype=torch.bool) if pad is None else ~pad[rows[:, None], idx]
    state = sample.state[state_key].clone()
    dims = torch.tensor(list(state_dims), device=state.device)
    command = to_state(actions[rows, (offsets - 1).clamp_min(0)][:, list(action_dims)])  # (M, len(dims))
    state[:, dims] = torch.where((offsets > 0)[:, None], command.to(state), state[:, dims])
    return replace(sample, state={**sample.state, state_key: state}, actions=targets, valid=valid)
