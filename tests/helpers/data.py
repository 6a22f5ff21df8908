"""A tiny synthetic LeRobotDataset on disk."""

from pathlib import Path

import numpy as np


def write_synthetic_dataset(
    root: Path, episodes: int = 4, frames: int = 40, image_size: int = 32, fps: int = 50
):
    """A point moving on a line: the image shows it, the state is its position, the action its next
    position."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.image": {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    }
    ds = LeRobotDataset.create("local/synthetic", fps=fps, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        start, vel = rng.uniform(-1, 1, 2), rng.uniform(-0.05, 0.05, 2)
        for t in range(frames):
            pos = start + vel * t
            img = np.zeros((image_size, image_size, 3), dtype=np.uint8)
            px = np.clip(((pos + 2) / 4 * image_size).astype(int), 0, image_size - 1)
            img[px[1], px[0]] = 255
            ds.add_frame(
                {
                    "observation.image": img,
                    "observation.state": pos.astype(np.float32),
                    "action": (pos + vel).astype(np.float32),
                    "task": "follow the point",
                }
            )
        ds.save_episode()
    ds.finalize()
    return root
