"""Pretrain φ_motion (paper §III-C) to predict the target's position and velocity `--horizon` steps ahead.

    python -m lerobot_policy_tidal.cli.pretrain_motion --dataset-root DIR --out motion.safetensors

Writes the weights `TidalConfig.motion_pretrained_path` loads and a .json report of held-out errors beside them.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812

from lerobot_policy_tidal.motion import MotionPredictor


def _motion_dataset(root: Path, camera: str, lag: int, horizon: int, episodes: list[int] | None):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/motion", root=root)
    if "observation.environment_state" not in meta.features:
        raise ValueError(
            f"{root} has no `observation.environment_state`: motion pretraining needs the privileged target "
            "position/velocity labels that `python -m gym_intercept.collect` records."
        )
    fps = meta.fps
    delta = {camera: [-lag / fps, 0.0], "observation.environment_state": [0.0, horizon / fps]}
    return meta, LeRobotDataset("local/motion", root=root, delta_timestamps=delta, episodes=episodes)


def pretrain(args: argparse.Namespace) -> dict:
    """Train φ_motion, report held-out MSE against the zero-motion and constant-velocity baselines."""
    from safetensors.torch import save_file
    from tqdm import tqdm

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    torch.manual_seed(args.seed)
    root = Path(args.dataset_root)
    meta = LeRobotDatasetMetadata("local/motion", root=root)
    n_eps = meta.total_episodes
    n_val = max(1, round(n_eps * args.val_fraction))
    if n_eps < 2:
        raise ValueError(f"{root} has {n_eps} episode(s); pretraining needs >= 2 (one is held out).")
    train_eps, val_eps = list(range(n_eps - n_val)), list(range(n_eps - n_val, n_eps))
    camera = args.camera or next(k for k, f in meta.features.items() if f["dtype"] in ("image", "video"))
    _, train_ds = _motion_dataset(root, camera, args.lag, args.horizon, train_eps)
    _, val_ds = _motion_dataset(root, camera, args.lag, args.horizon, val_eps)
    # Batches are full (drop_last), so a split smaller than one batch would yield no batch at all.
    if len(train_ds) < args.batch_size:
        raise ValueError(
            f"{root}: the training split ({len(train_eps)} of {n_eps} episodes) has {len(train_ds)} frames, "
            f"fewer than --batch-size={args.batch_size}. Pass --batch-size <= {len(train_ds)} or collect more episodes."
        )

    stats = meta.stats["observation.environment_state"]
    idx = torch.tensor(args.label_indices)
    mean = torch.as_tensor(stats["mean"], dtype=torch.float32)[idx]
    std = torch.as_tensor(stats["std"], dtype=torch.float32)[idx].clamp_min(1e-6)

    def unpack(batch):
        frames = batch[camera]
        frames = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames  # video frames are uint8
        env = batch["observation.environment_state"]  # (B, 2, E): now, now + horizon
        return frames[:, 0], frames[:, 1], env[:, 0, idx], env[:, 1, idx]

    model = MotionPredictor(args.motion_dim, args.image_size, label_dim=len(args.label_indices))
    optim = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    loader = torch.utils.data.DataLoader(
        train_ds, batch_size=args.batch_size, shuffle=True, drop_last=True, num_workers=args.num_workers
    )
    step = 0
    with tqdm(total=args.steps, desc="motion pretraining") as bar:
        while step < args.steps:
            start = step
            for batch in loader:
                prev, curr, _, future = unpack(batch)
                loss = model.pretrain_loss(prev, curr, (future - mean) / std)
                optim.zero_grad()
                loss.backward()
                optim.step()
                step += 1
                bar.update(1)
                bar.set_postfix(loss=f"{loss.item():.3f}")
                if step >= args.steps:
                    break
            if step == start:
                raise RuntimeError(f"a pass over the training split yielded no batch of {args.batch_size} frames")

    # Held-out errors, all in label units normalised by the dataset std.
    model.eval()
    dt = args.horizon / meta.fps
    errors = {"motion_predictor": 0.0, "zero_motion": 0.0, "constant_velocity": 0.0}
    count = 0
    with torch.no_grad():
        for batch in torch.utils.data.DataLoader(val_ds, batch_size=256):
            prev, curr, now, future = unpack(batch)
            target = (future - mean) / std
            pred = model.pretrain_head(model(prev, curr))
            # Zero motion: no motion information, so the best constant guess (the label mean, 0 here).
            zero = torch.zeros_like(target)
            # Constant velocity from the true current state (a privileged reference, not a competitor).
            cv = now.clone()
            n_pos = len(args.label_indices) // 2
            cv[:, :n_pos] = now[:, :n_pos] + now[:, n_pos:] * dt
            cv = (cv - mean) / std
            for name, p in (("motion_predictor", pred), ("zero_motion", zero), ("constant_velocity", cv)):
                errors[name] += F.mse_loss(p, target, reduction="sum").item() / target.shape[1]
            count += target.shape[0]
    report = {name: err / count for name, err in errors.items()}
    report.update(val_frames=count, train_episodes=len(train_eps), val_episodes=len(val_eps), steps=args.steps)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(model.state_dict(), str(out))
    out.with_suffix(".json").write_text(json.dumps({**report, "args": vars(args)}, indent=2))
    return report


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description="Pretrain φ_motion on a collected interception dataset.")
    parser.add_argument("--dataset-root", required=True, help="LeRobotDataset root written by gym_intercept.collect")
    parser.add_argument("--out", required=True, help="output .safetensors (a .json report is written beside it)")
    parser.add_argument("--camera", default=None, help="image key (default: the first camera)")
    parser.add_argument("--lag", type=int, default=4, help="frame-difference lag δ (= N)")
    parser.add_argument("--horizon", type=int, default=4, help="predict the target this many steps ahead")
    parser.add_argument("--label-indices", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5],
                        help="environment_state entries to predict: positions first, then velocities")
    parser.add_argument("--motion-dim", type=int, default=64)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--batch-size", type=int, default=64,
                        help="frames per step; an error if the training split has fewer frames than this")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--val-fraction", type=float, default=0.2)
    parser.add_argument("--num-workers", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if len(args.label_indices) % 2:
        parser.error("--label-indices must list as many velocity entries as position entries")
    report = pretrain(args)
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    main()
