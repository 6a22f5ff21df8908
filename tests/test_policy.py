"""TidalPolicy on a real LeRobotDataset: training lowers the loss, checkpoints round-trip exactly."""

import json

import pytest
import torch
from helpers.weights import assert_same_state_dict, perturb_weights
from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_policy_tidal import TidalConfig, TidalPolicy, make_tidal_pre_post_processors


def make_policy_and_data(root, **overrides):
    meta = LeRobotDatasetMetadata("local/synthetic", root=root)
    features = dataset_to_policy_features(meta.features)
    cfg = TidalConfig(
        device="cpu",
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        **overrides,
    )
    dataset = LeRobotDataset(
        "local/synthetic", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    pre, post = make_tidal_pre_post_processors(cfg, dataset_stats=meta.stats)
    return cfg, TidalPolicy(cfg, dataset_stats=meta.stats), dataset, pre, post


def test_dataset_windows_reach_forward_with_the_expected_shapes(synthetic_dataset):
    cfg, policy, dataset, pre, _ = make_policy_and_data(synthetic_dataset)
    batch = pre(next(iter(torch.utils.data.DataLoader(dataset, batch_size=4))))
    assert batch["observation.image"].shape == (4, 4, 3, 32, 32)  # offsets 0, N, 2N, 3N
    assert batch["observation.state"].shape == (4, 4, 2)
    assert batch["action"].shape == (4, 28, 2) and batch["action_is_pad"].shape == (4, 28)
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and set(info) >= {"loss", "stage_mean", "tau_mean"}
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (4,)


def test_several_stages_per_window_share_one_backbone_pass(synthetic_dataset):
    _, policy, dataset, pre, _ = make_policy_and_data(synthetic_dataset, stages_per_window=4)
    batch = pre(next(iter(torch.utils.data.DataLoader(dataset, batch_size=3))))
    seen = {}
    policy.backbone.register_forward_hook(lambda m, args, out: seen.update(backbone=len(args[1])))
    policy.head.register_forward_hook(lambda m, args, out: seen.update(head=args[0].shape[0]))
    loss, info = policy.forward(batch)
    assert seen == {"backbone": 3, "head": 12} and torch.isfinite(loss)
    assert info["stage_mean"] == 1.5  # each window trains on all four stages, 0..3
    per_window, _ = policy.forward(batch, reduction="none")
    assert per_window.shape == (3,)


def test_training_lowers_the_loss(synthetic_dataset):
    torch.manual_seed(0)
    _, policy, dataset, pre, _ = make_policy_and_data(synthetic_dataset)
    loader = torch.utils.data.DataLoader(dataset, batch_size=16, shuffle=True, drop_last=True)
    batches = [pre(b) for b in loader]  # 160 frames -> 10 batches, reused over epochs
    optim = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    losses = []
    for step in range(150):
        loss, _ = policy.forward(batches[step % len(batches)])
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(loss.item())
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < 0.6 * first, (first, last)


def test_one_euler_step_from_noise_lands_on_an_overfit_chunk():
    """4 fixed (observation, chunk) pairs, 600 Adam steps of the flow loss: x0 + v(x0, 0) is the demonstrated
    chunk.

    Untrained, the zero-initialised head returns x0 itself: error E(x0 - x1)^2 = 1 + E x1^2 (1.63 on these
    draws). Trained, 0.006-0.008 over torch seeds 0-2; the bound is 0.03. A reversed flow target learns v = x0
    - x1 and samples 2 x0 - x1, error 4 (1 + E x1^2).
    """
    torch.manual_seed(0)
    batch_size, horizon = 4, 8
    cfg = TidalConfig(
        device="cpu",
        chunk_size=horizon,
        n_action_steps=2,
        latency_stages=1,
        training_alignment="aligned",
        dim_model=32,
        n_heads=2,
        n_head_layers=1,
        dim_feedforward=64,
        backbone_dim=32,
        backbone_layers=1,
        backbone_heads=2,
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
            "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
    )
    assert cfg.resolved_flow_steps == 1
    policy = TidalPolicy(cfg)
    g = torch.Generator().manual_seed(1)
    state = torch.randn(batch_size, 2, generator=g)
    t = torch.linspace(0, 1, horizon)
    shape = torch.stack([torch.sin(3 * t), torch.cos(2 * t)], -1)  # (H, 2), a curved chunk
    # one per state
    chunks = state[:, None] + shape[None] * torch.tensor([1.0, -1.0, 0.5, -0.5])[:, None, None]
    batch = {
        "observation.image": torch.rand(batch_size, 3, 32, 32, generator=g),
        "observation.state": state,
        "action": chunks,
        "action_is_pad": torch.zeros(batch_size, horizon, dtype=torch.bool),
        "task": ["a"] * 4,
    }

    def one_step_error() -> float:
        repeats = 16  # 16 noise draws per observation
        obs = {k: v.repeat(repeats, *[1] * (v.dim() - 1)) for k, v in batch.items() if torch.is_tensor(v)}
        torch.manual_seed(5)
        sample = policy.eval().predict_action_chunk(
            {**obs, "task": batch["task"] * repeats}, continue_schedule=False
        )
        policy.train()
        return (sample - obs["action"]).pow(2).mean().item()

    untrained = one_step_error()
    assert untrained > 1.0
    optim = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    decay = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=600)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a model this small gains nothing from more, and more thrash on a busy machine
    try:
        for _ in range(600):
            loss, _ = policy.forward(batch)
            optim.zero_grad()
            loss.backward()
            optim.step()
            decay.step()
    finally:
        torch.set_num_threads(threads)
    trained = one_step_error()
    assert trained < 0.03, (untrained, trained)


@pytest.mark.parametrize("schedule", ["tidal", "open_loop", "replan"])
def test_checkpoint_round_trip_gives_identical_actions(tmp_path, synthetic_dataset, schedule):
    _, policy, dataset, pre, _ = make_policy_and_data(synthetic_dataset, inference_schedule=schedule)
    perturb_weights(policy, seed=0)  # fresh, the zero-initialised head gives the same actions for any weights
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = TidalPolicy.from_pretrained(tmp_path / "ckpt")
    assert_same_state_dict(policy, loaded)
    other = perturb_weights(TidalPolicy.from_pretrained(tmp_path / "ckpt"), seed=1)
    policy.eval()
    obs = {
        "observation.image": torch.rand(2, 3, 32, 32),
        "observation.state": torch.randn(2, 2),
        "task": ["a", "b"],
    }
    runs = []
    for p in (policy, loaded, other):
        torch.manual_seed(123)
        p.reset()
        runs.append(torch.stack([p.select_action(obs) for _ in range(20)]))
    assert torch.equal(runs[0], runs[1])
    assert (runs[0] - runs[2]).abs().max() > 0.05  # the same noise, other weights: other actions
    assert loaded.call_counts.steps == 20


def test_a_deep_copy_acts_with_its_own_weights(synthetic_dataset):
    import copy

    _, policy, *_ = make_policy_and_data(synthetic_dataset)
    perturb_weights(policy, seed=0)
    clone = perturb_weights(copy.deepcopy(policy), seed=1)
    obs = {
        "observation.image": torch.rand(2, 3, 32, 32),
        "observation.state": torch.randn(2, 2),
        "task": ["a", "b"],
    }
    runs = []
    for p in (policy.eval(), clone.eval()):
        torch.manual_seed(123)
        p.reset()
        runs.append(torch.stack([p.select_action(obs) for _ in range(8)]))
    assert (runs[0] - runs[1]).abs().max() > 0.05  # the copy's inference loop runs the copy, not the original
    assert clone.call_counts.steps == 8 and policy.call_counts.steps == 8


def test_loading_mismatched_shapes_fails_loudly(tmp_path, synthetic_dataset):
    cfg, policy, *_ = make_policy_and_data(synthetic_dataset)
    policy.save_pretrained(tmp_path / "ckpt")
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    config["dim_feedforward"] = 256
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(config))
    with pytest.raises(
        RuntimeError,
        match=r"does not fit this policy \(head.blocks.0.mlp.0.bias: file \(384,\), policy "
        r"\(256,\);.*other features or dimensions than the checkpoint",
    ):
        TidalPolicy.from_pretrained(tmp_path / "ckpt")


def test_a_checkpoint_of_another_action_size_names_both_sizes(tmp_path, synthetic_dataset):
    cfg, policy, *_ = make_policy_and_data(synthetic_dataset)
    policy.save_pretrained(tmp_path / "ckpt")
    config = PreTrainedConfig.from_pretrained(tmp_path / "ckpt")
    config.output_features = {
        "action": PolicyFeature(FeatureType.ACTION, (4,))
    }  # built for another env's action
    with pytest.raises(
        RuntimeError, match=r"the checkpoint predicts 2-d actions, this policy was built for 4-d ones"
    ):
        TidalPolicy.from_pretrained(tmp_path / "ckpt", config=config)


def test_loading_another_policy_type_fails_loudly(tmp_path, synthetic_dataset):
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    cfg, *_ = make_policy_and_data(synthetic_dataset)
    act = ACTPolicy(
        ACTConfig(
            device="cpu",
            input_features=cfg.input_features,
            output_features=cfg.output_features,
            pretrained_backbone_weights=None,
            dim_model=32,
            n_heads=2,
            dim_feedforward=32,
            n_encoder_layers=1,
            latent_dim=4,
            n_vae_encoder_layers=1,
        )
    )
    act.save_pretrained(tmp_path / "act")
    with pytest.raises(
        TypeError,
        match="got ACTConfig: this is a checkpoint of policy type 'act', not a TIDAL one. Load it with its "
        "own",
    ):
        TidalPolicy.from_pretrained(tmp_path / "act")


def test_aligned_training_reads_single_frames(synthetic_dataset):
    cfg, policy, dataset, pre, _ = make_policy_and_data(synthetic_dataset, training_alignment="aligned")
    batch = pre(next(iter(torch.utils.data.DataLoader(dataset, batch_size=4))))
    assert batch["observation.image"].shape == (4, 3, 32, 32) and batch["action"].shape == (4, 16, 2)
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and info["stage_mean"] == 0.0


def test_backbone_compute_repeats_runs_the_backbone_that_often_outside_training_and_keeps_its_result():
    """The wall-clock league's stand-in for a heavier backbone: real compute, the same intent, training
    untouched."""
    from pathlib import Path

    from lerobot_policy_tidal import TidalPolicy

    policy = TidalPolicy.from_pretrained(Path(__file__).parent / "fixtures" / "replay" / "checkpoint").eval()
    size = policy.config.input_features[policy.image_keys[0]].shape[-1]
    obs = {key: torch.rand(1, 3, size, size) for key in policy.image_keys}
    calls = []
    policy.backbone.register_forward_hook(lambda *_: calls.append(1))
    with torch.no_grad():
        once = policy.encode_intent(obs)
        policy.config.backbone_compute_repeats = 3
        thrice = policy.encode_intent(obs)
        assert len(calls) == 4
        torch.testing.assert_close(thrice, once)
        policy.train()
        policy.encode_intent(obs)
    assert len(calls) == 5  # one forward in training, whatever the setting
