import pytest
import torch

from lerobot_policy_tidal.latency_sampler import (
    deployment_offsets,
    observation_offsets,
    pick_misaligned,
    sample_stages,
)

H, N, K = 16, 4, 4
L = H + (K - 1) * N


def paused(stages: int) -> tuple[list[int], list[int]]:
    """Stage offsets with no time passing while the policy computes: kN and kN - N."""
    return deployment_offsets([0], N, stages, H)


def offsets_for(stages: int, with_motion: bool) -> list[int]:
    return observation_offsets(*paused(stages), with_motion=with_motion)


def frame_index_batch(batch_size: int, offsets: list[int], start: int = 0, episode_end: int | None = None):
    """Every value is the frame index it came from, clamped to the episode as lerobot's windows are."""
    obs_frames = start + torch.tensor(offsets)
    act_frames = start + torch.arange(L)
    act_pad = torch.zeros(L, dtype=torch.bool)
    if episode_end is not None:
        act_pad = act_frames > episode_end
        act_frames = act_frames.clamp(max=episode_end)
        obs_frames = obs_frames.clamp(max=episode_end)
    obs_frames = obs_frames.clamp(min=0)  # before the episode start lerobot repeats frame 0
    T = len(offsets)
    return {
        "observation.image": obs_frames.float().view(1, T, 1, 1, 1).expand(batch_size, T, 3, 2, 2),
        "observation.state": obs_frames.float().view(1, T, 1).expand(batch_size, T, 2),
        "action": act_frames.float().view(1, L, 1).expand(batch_size, L, 2),
        "action_is_pad": act_pad.expand(batch_size, L),
    }


def pick(batch, stage, offsets, motion=False, stages=K):
    state_offsets, partner_offsets = paused(stages)
    return pick_misaligned(
        batch,
        stage=stage,
        offsets=offsets,
        chunk_size=H,
        state_offsets=state_offsets,
        partner_offsets=partner_offsets,
        intent_keys=["observation.image"],
        state_keys=["observation.state"],
        motion_keys=("observation.image",) if motion else (),
    )


def test_offsets():
    assert offsets_for(K, with_motion=False) == [0, 4, 8, 12]
    assert offsets_for(K, with_motion=True) == [-4, 0, 4, 8, 12]
    assert offsets_for(1, with_motion=True) == [-4, 0]


@pytest.mark.parametrize("motion", [False, True])
def test_picks_image_at_0_state_at_kN_actions_kN_to_kN_plus_H(motion):
    offsets = offsets_for(K, with_motion=motion)
    batch = frame_index_batch(64, offsets, start=100)
    stage = sample_stages(64, K, generator=torch.Generator().manual_seed(0))
    s = pick(batch, stage, offsets, motion)
    for b in range(64):
        k = int(stage[b])
        assert torch.all(s.intent["observation.image"][b] == 100)
        assert torch.all(s.state["observation.state"][b] == 100 + k * N)
        assert s.actions[b, :, 0].tolist() == list(range(100 + k * N, 100 + k * N + H))
    assert s.valid.all()


def test_motion_frames_are_kN_minus_N_and_kN():
    offsets = offsets_for(K, with_motion=True)
    batch = frame_index_batch(K, offsets, start=50)
    s = pick(batch, torch.arange(K), offsets, motion=True)
    previous, current = s.motion["observation.image"]
    for k in range(K):
        assert torch.all(previous[k] == 50 + k * N - N) and torch.all(current[k] == 50 + k * N)


def test_motion_pair_at_episode_start_is_identical_frames():
    offsets = offsets_for(K, with_motion=True)
    s = pick(frame_index_batch(1, offsets, start=0), torch.tensor([0]), offsets, motion=True)
    previous, current = s.motion["observation.image"]
    assert torch.equal(previous, current)  # frame -N is padded with frame 0: ΔI = 0, as at inference start


def test_all_stages_occur_uniformly():
    stage = sample_stages(40_000, K, generator=torch.Generator().manual_seed(1))
    counts = torch.bincount(stage, minlength=K)
    assert set(stage.tolist()) == set(range(K))
    assert (counts - 10_000).abs().max() < 400


def test_several_stages_per_window_are_distinct_stages_of_that_window():
    offsets = offsets_for(K, with_motion=True)
    starts = [100, 200, 300, 400, 500]
    windows = [frame_index_batch(1, offsets, start=start) for start in starts]
    batch = {key: torch.cat([w[key] for w in windows]) for key in windows[0]}
    stage = sample_stages(len(starts), K, generator=torch.Generator().manual_seed(0), per_window=3)
    s = pick(batch, stage, offsets, motion=True)
    assert s.intent["observation.image"].shape[0] == len(starts)  # one intent image per window
    assert s.window.tolist() == [b for b in range(len(starts)) for _ in range(3)]
    previous, current = s.motion["observation.image"]
    for m, (b, k) in enumerate(zip(s.window.tolist(), stage.tolist())):
        start = starts[b]
        assert torch.all(s.state["observation.state"][m] == start + k * N)
        assert s.actions[m, :, 0].tolist() == list(range(start + k * N, start + k * N + H))
        assert torch.all(previous[m] == start + k * N - N) and torch.all(current[m] == start + k * N)
    for b in range(len(starts)):
        assert len(set(stage[3 * b : 3 * b + 3].tolist())) == 3  # drawn without replacement


def test_every_stage_per_window_is_each_stage_once():
    stage = sample_stages(50, K, generator=torch.Generator().manual_seed(2), per_window=K).view(50, K)
    assert all(sorted(row) == list(range(K)) for row in stage.tolist())
    stage = sample_stages(20_000, K, generator=torch.Generator().manual_seed(3), per_window=2)
    assert (torch.bincount(stage, minlength=K) - 10_000).abs().max() < 400  # each stage equally likely


def test_padded_targets_get_zero_weight():
    # The episode ends 20 frames after the window start: targets beyond frame 20 are padding.
    offsets = offsets_for(K, with_motion=False)
    s = pick(frame_index_batch(4, offsets, start=0, episode_end=20), torch.tensor([0, 1, 2, 3]), offsets)
    for k in range(K):
        frames = torch.arange(k * N, k * N + H)
        assert s.valid[k].tolist() == (frames <= 20).tolist()


def test_aligned_mode_is_stage_zero():
    offsets = offsets_for(1, with_motion=False)
    assert offsets == [0]
    stage = sample_stages(8, 1)
    assert stage.tolist() == [0] * 8
    batch = frame_index_batch(8, offsets, start=7)
    batch = {k: v[:, 0] if k.startswith("observation") else v for k, v in batch.items()}  # lerobot: no window
    s = pick(batch, stage, offsets, stages=1)
    assert s.intent["observation.image"].shape == (8, 3, 2, 2)
    assert torch.all(s.state["observation.state"] == 7)
    assert s.actions[0, :, 0].tolist() == list(range(7, 7 + H))
