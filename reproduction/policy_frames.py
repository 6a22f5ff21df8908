"""Closed-loop episodes of a trained policy as a LeRobotDataset, for φ_motion's pretraining only:

    python -m reproduction.policy_frames --policy-path CKPT --root DIR --tiers static,easy,hard \
        --episodes 50 --first 0 --image-size 32 [--episode-length N]

Oracle episodes show the arm only where the oracle puts it; a policy's own episodes show the scene where
the policy puts it (near misses, late turns, failures), which is what φ_motion sees once a policy drives.
Episode i (i = first, first + 1, ...) runs tier i mod len(tiers), paused physics, env seed
`seeds.policy_seed(i)`, every episode kept (failures too); labels are the env's true target state, as in
oracle episodes. LeRobot records a policy only on a robot (`lerobot-record`), so this drives its
`lerobot_eval.rollout` (the evaluation's own loop and processors) and writes what it returns.

A dataset is written in one go and finalized at the end: a root that does not hold all its episodes is
rewritten from its first. Each episode seeds Python, NumPy and torch with its env seed before it starts (the
flow noise of the policy's calls is drawn from torch's generator, whose seed at start-up differs between
processes), so episode i's frames are the same whichever process records it, alone or among others.
"""

import argparse
import json
import shutil
from pathlib import Path

from chunk_timing import CONTROL

from reproduction.seeds import policy_seed

REPO_ID = "local/policy_frames"


def complete(root: Path, episodes: int) -> bool:
    info = root / "meta" / "info.json"
    return info.is_file() and json.loads(info.read_text())["total_episodes"] == episodes


def record(
    policy_path: Path,
    root: Path,
    tiers: list[str],
    episodes: int,
    first: int,
    image_size: int,
    episode_length: int | None = None,
) -> int:
    """Writes the episodes to `root`; returns how many succeeded."""
    import numpy as np
    import torch
    from gym_intercept.collect import READ_BACKEND, dataset_features
    from gym_intercept.lerobot_config import CAMERA_KEY, InterceptEnvConfig
    from gym_intercept.tiers import get_tier
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout
    from lerobot.utils.random_utils import set_seed
    from tqdm import tqdm

    from lerobot_policy_tidal import TidalPolicy

    policy = TidalPolicy.from_pretrained(policy_path).eval()
    if (
        policy.config.image_features
        and next(iter(policy.config.image_features.values())).shape[-1] != image_size
    ):
        raise ValueError(f"--image-size {image_size} is not the size {policy_path} was trained on.")
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(policy_path))
    envs = {}
    for tier in tiers:
        cfg = InterceptEnvConfig(
            task=tier, image_size=image_size, protocol="paused", episode_length=episode_length
        )
        env = next(iter(next(iter(make_env(cfg, n_envs=1).values())).values()))
        envs[tier] = (env, *make_env_pre_post_processors(cfg, policy.config))
    shutil.rmtree(root, ignore_errors=True)
    dataset = LeRobotDataset.create(
        REPO_ID,
        fps=int(CONTROL.fps),
        features=dataset_features(image_size, False),
        root=root,
        robot_type="panda",
        use_videos=False,
        video_backend=READ_BACKEND,
    )
    successes = 0
    with torch.no_grad():
        for i in tqdm(range(first, first + episodes), desc=f"policy episodes {root.name}"):
            tier = tiers[i % len(tiers)]
            env, env_pre, env_post = envs[tier]
            set_seed(policy_seed(i))
            data = rollout(
                env, policy, env_pre, env_post, pre, post, seeds=[policy_seed(i)], return_observations=True
            )
            steps = int(data["done"][0].long().argmax()) + 1
            successes += int(data["success"][0, :steps].any())
            obs = data["observation"]
            # rollout returns the image as float in [0, 1], channels first; the dataset stores uint8 HWC
            images = (obs[CAMERA_KEY][0, :steps] * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
            for t in range(steps):
                dataset.add_frame(
                    {
                        CAMERA_KEY: images[t],
                        **{
                            key: obs[key][0, t].numpy().astype(np.float32)
                            for key in (
                                "observation.state",
                                "observation.contact",
                                "observation.environment_state",
                            )
                        },
                        "action": data["action"][0, t].numpy().astype(np.float32),
                        "task": get_tier(tier).description,
                    }
                )
            dataset.save_episode()
    dataset.finalize()
    for env, _, _ in envs.values():
        env.close()
    return successes


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model directory")
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--tiers", required=True, help="comma-separated tiers, taken in turn")
    parser.add_argument("--episodes", type=int, required=True)
    parser.add_argument("--first", type=int, default=0, help="index of the first episode (its seed and tier)")
    parser.add_argument("--image-size", type=int, required=True)
    parser.add_argument(
        "--episode-length", type=int, default=None, help="simulated steps; default: the tier's"
    )
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if complete(args.root, args.episodes):
        print(f"{args.root} already holds {args.episodes} episodes; nothing to do.")
        return
    ok = record(
        args.policy_path,
        args.root,
        args.tiers.split(","),
        args.episodes,
        args.first,
        args.image_size,
        args.episode_length,
    )
    print(f"{args.root}: {args.episodes} episodes, {ok} successes.")


if __name__ == "__main__":
    main()
