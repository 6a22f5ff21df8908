"""φ_motion's held-out error by tier, and on the first 4 frames of an episode (where ΔI = 0).

    python docs/results/quick_tuning/motion_error_by_tier.py DATASET_ROOT WEIGHTS.safetensors

The held-out episodes are the pretraining CLI's (the last 20 %, here 60 of 300); episode i of the mixed
dataset is tier ("static", "easy", "hard")[i % 3] (the collector alternates tiers, and every attempt of
the quick dataset succeeded). Every 7th frame is scored; errors are in label standard deviations.
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

from lerobot_policy_tidal.motion import MotionPredictor, load_motion_weights

TIERS = ("static", "easy", "hard")


def main(root: str, weights: str) -> None:
    args = json.loads(Path(weights).with_suffix(".json").read_text())["args"]
    meta = LeRobotDatasetMetadata("local/m", root=root)
    held_out = list(range(meta.total_episodes - 60, meta.total_episodes))
    lag, horizon = args["lag"] / meta.fps, args["horizon"] / meta.fps
    ds = LeRobotDataset(
        "local/m",
        root=root,
        episodes=held_out,
        delta_timestamps={"observation.image": [-lag, 0.0], "observation.environment_state": [0.0, horizon]},
    )
    stats = meta.stats["observation.environment_state"]
    mean, std = (torch.tensor(stats[k][:6]).float() for k in ("mean", "std"))
    net = MotionPredictor(64, args["image_size"], 6, with_frame=args.get("input") == "difference_and_frame")
    load_motion_weights(net, weights)
    net.eval()
    errors = {t: [] for t in TIERS}
    start = {t: [] for t in TIERS}
    with torch.no_grad():
        for i in range(0, len(ds), 7):
            item = ds[i]
            tier = TIERS[int(item["episode_index"]) % 3]
            frames = item["observation.image"]
            target = (item["observation.environment_state"][1, :6] - mean) / std
            error = ((net.pretrain_head(net(frames[0:1], frames[1:2]))[0] - target) ** 2).numpy()
            errors[tier].append(error)
            if int(item["frame_index"]) < args["lag"]:
                start[tier].append(error)
    print(f"| tier | frames | position MSE | velocity MSE | first {args['lag']} frames of an episode |")
    print("|---|---|---|---|---|")
    for tier in TIERS:
        e = np.array(errors[tier])
        print(
            f"| {tier} | {len(e)} | {e[:, :3].mean():.3f} | {e[:, 3:].mean():.3f} | "
            f"{np.mean(start[tier]):.3f} |"
        )


if __name__ == "__main__":
    main(*sys.argv[1:3])
