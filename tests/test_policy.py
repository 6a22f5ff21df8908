"""TidalPolicy on a real LeRobotDataset: training lowers the loss, checkpoints round-trip exactly."""

import json

import pytest
import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.utils.feature_utils import dataset_to_policy_features
from lerobot.configs.types import FeatureType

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
    dataset = LeRobotDataset("local/synthetic", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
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


@pytest.mark.parametrize("schedule", ["tidal", "open_loop", "replan"])
def test_checkpoint_round_trip_gives_identical_actions(tmp_path, synthetic_dataset, schedule):
    _, policy, dataset, pre, _ = make_policy_and_data(synthetic_dataset, schedule=schedule)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = TidalPolicy.from_pretrained(tmp_path / "ckpt")
    policy.eval()
    obs = {"observation.image": torch.rand(2, 3, 32, 32), "observation.state": torch.randn(2, 2), "task": ["a", "b"]}
    runs = []
    for p in (policy, loaded):
        torch.manual_seed(123)
        p.reset()
        runs.append(torch.stack([p.select_action(obs) for _ in range(20)]))
    assert torch.equal(runs[0], runs[1])
    assert loaded.call_counts.steps == 20


def test_loading_mismatched_shapes_fails_loudly(tmp_path, synthetic_dataset):
    cfg, policy, *_ = make_policy_and_data(synthetic_dataset)
    policy.save_pretrained(tmp_path / "ckpt")
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    config["dim_feedforward"] = 256
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(config))
    with pytest.raises(RuntimeError, match=r"does not match this TidalConfig \(shape mismatch: \['head.blocks.0.mlp.0.bias'"):
        TidalPolicy.from_pretrained(tmp_path / "ckpt")


def test_loading_another_policy_type_fails_loudly(tmp_path, synthetic_dataset):
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    cfg, *_ = make_policy_and_data(synthetic_dataset)
    act = ACTPolicy(ACTConfig(device="cpu", input_features=cfg.input_features, output_features=cfg.output_features,
                              pretrained_backbone_weights=None, dim_model=32, n_heads=2, dim_feedforward=32,
                              n_encoder_layers=1, latent_dim=4, n_vae_encoder_layers=1))
    act.save_pretrained(tmp_path / "act")
    with pytest.raises(TypeError, match="TidalPolicy needs a TidalConfig, got ACTConfig \\(type 'act'\\)"):
        TidalPolicy.from_pretrained(tmp_path / "act")


def test_aligned_training_reads_single_frames(synthetic_dataset):
    cfg, policy, dataset, pre, _ = make_policy_and_data(synthetic_dataset, training_alignment="aligned")
    batch = pre(next(iter(torch.utils.data.DataLoader(dataset, batch_size=4))))
    assert batch["observation.image"].shape == (4, 3, 32, 32) and batch["action"].shape == (4, 16, 2)
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and info["stage_mean"] == 0.0
