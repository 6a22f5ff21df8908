import torch

from lerobot_policy_tidal.latency_sampler import pick_misaligned, sample_stages

H, N, K = 16, 4, 4
L = H + (K - 1) * N


def frame_index_batch(batch_size: int, start: int = 0, episode_end: int | None = None):
    """Every value is the frame index it came from, as lerobot's windows would give."""
    obs_offsets = torch.tensor([k * N for k in range(K)])
    act_offsets = torch.arange(L)
    obs_frames = start + obs_offsets
    act_frames = start + act_offsets
    act_pad = torch.zeros(L, dtype=torch.bool)
    if episode_end is not None:
        act_pad = act_frames > episode_end
        act_frames = act_frames.clamp(max=episode_end)
        obs_frames = obs_frames.clamp(max=episode_end)
    image = obs_frames.float().view(1, K, 1, 1, 1).expand(batch_size, K, 3, 2, 2)
    state = obs_frames.float().view(1, K, 1).expand(batch_size, K, 2)
    action = act_frames.float().view(1, L, 1).expand(batch_size, L, 2)
    return {"observation.image": image, "observation.state": state, "action": action,
            "action_is_pad": act_pad.expand(batch_size, L)}


def test_picks_image_at_0_state_at_kN_actions_kN_to_kN_plus_H():
    batch = frame_index_batch(64, start=100)
    stage = sample_stages(64, K, generator=torch.Generator().manual_seed(0))
    s = pick_misaligned(batch, stage=stage, chunk_size=H, n_action_steps=N,
                        intent_keys=["observation.image"], state_keys=["observation.state"])
    for b in range(64):
        k = int(stage[b])
        assert torch.all(s.observations["observation.image"][b] == 100)
        assert torch.all(s.observations["observation.state"][b] == 100 + k * N)
        assert s.actions[b, :, 0].tolist() == list(range(100 + k * N, 100 + k * N + H))
    assert s.valid.all()


def test_all_stages_occur_uniformly():
    stage = sample_stages(40_000, K, generator=torch.Generator().manual_seed(1))
    counts = torch.bincount(stage, minlength=K)
    assert set(stage.tolist()) == set(range(K))
    assert (counts - 10_000).abs().max() < 400


def test_padded_targets_get_zero_weight():
    # Episode ends 20 frames after the window start: targets beyond frame start + 20 are padding.
    batch = frame_index_batch(4, start=0, episode_end=20)
    stage = torch.tensor([0, 1, 2, 3])
    s = pick_misaligned(batch, stage=stage, chunk_size=H, n_action_steps=N,
                        intent_keys=["observation.image"], state_keys=["observation.state"])
    for b, k in enumerate(stage.tolist()):
        frames = torch.arange(k * N, k * N + H)
        assert s.valid[b].tolist() == (frames <= 20).tolist()


def test_aligned_mode_is_stage_zero():
    batch = frame_index_batch(8, start=7)
    stage = sample_stages(8, 1)
    assert stage.tolist() == [0] * 8
    s = pick_misaligned(batch, stage=stage, chunk_size=H, n_action_steps=N,
                        intent_keys=["observation.image"], state_keys=["observation.state"])
    assert torch.all(s.observations["observation.state"] == 7)
    assert s.actions[0, :, 0].tolist() == list(range(7, 7 + H))
