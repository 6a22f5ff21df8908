"""The training batches a checkout's lerobot-train would feed TIDAL, written to one file for comparison with
another checkout's (`reproduction.port_check` runs it in each venv, `compare_batches`): the same dataset
indices through the checkout's own dataset windows (`resolve_delta_timestamps` of the default config with the
privileged cue), collation and preprocessor (normalisation with the dataset's statistics), and one training
step's loss and gradient norm of a policy built under a fixed seed. Run with the checkout's venv; it imports
nothing of this repository but the policy plugin, so an older checkout's plugin runs it as it is.

    .venv/bin/python reproduction/port_batches.py --dataset-root DATA --out batches.safetensors
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

INDICES = (0, 1, 37, 250, 999, 1500, 2222, 3001)  # frames spread over the demo dataset's episodes
# The camera under its name in either checkout's datasets.
IMAGE_KEYS = ("observation.image", "observation.images.workspace")


def main() -> None:
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from safetensors.torch import save_file
    from torch.utils.data import default_collate

    try:
        from lerobot.utils.feature_utils import dataset_to_policy_features
    except ImportError:  # LeRobot 0.6
        from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.configs.types import FeatureType

    from lerobot_policy_tidal import TidalConfig, TidalPolicy, make_tidal_pre_post_processors

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset-root", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    meta = LeRobotDatasetMetadata("local/port", root=args.dataset_root)
    features = dataset_to_policy_features(meta.features)
    cfg = TidalConfig(
        device="cpu",
        motion_source="privileged",
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
    )
    deltas = resolve_delta_timestamps(cfg, meta)
    dataset = LeRobotDataset("local/port", root=args.dataset_root, delta_timestamps=deltas)
    pre, _ = make_tidal_pre_post_processors(cfg, dataset_stats=meta.stats)
    batch = pre(default_collate([dataset[i] for i in INDICES if i < len(dataset)]))
    # One training step's loss and gradient of a freshly built policy, under fixed seeds: the policy's
    # training computation, separated from LeRobot's loop around it (data order, optimizer, schedule).
    torch.manual_seed(0)
    policy = TidalPolicy(cfg, dataset_stats=meta.stats, dataset_meta=meta)
    initial = float(sum(p.detach().double().sum() for p in policy.parameters()))
    torch.manual_seed(1)
    loss, _ = policy.forward(batch)
    loss.backward()
    grad_norm = float(
        torch.sqrt(sum((p.grad.double() ** 2).sum() for p in policy.parameters() if p.grad is not None))
    )
    tensors = {
        ("image" if k in IMAGE_KEYS else k): v.contiguous()
        for k, v in batch.items()
        if isinstance(v, torch.Tensor) and (k.startswith("observation.") or k.startswith("action"))
    }
    tasks = batch.get("task")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_file(
        tensors,
        str(args.out),
        metadata={
            "task": json.dumps(list(tasks) if tasks is not None else None),
            "step": json.dumps(
                {"initial_parameter_sum": initial, "loss": float(loss), "grad_norm": grad_norm}
            ),
            "delta_timestamps": json.dumps(
                {("image" if k in IMAGE_KEYS else k): v for k, v in deltas.items()}
            ),
        },
    )


if __name__ == "__main__":
    main()
