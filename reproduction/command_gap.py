"""How far a position command is from the position it reaches: in a collected dataset, the distance between
action t - 1's tool-centre-point target and the state's position at step t, beside one step's motion. VLASH's
roll-forward takes the last command as the future state, which holds where a command is reached within a step.

    python -m reproduction.command_gap R/data/mixed
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd


def command_gap(root: Path, dims: int = 3) -> dict[str, float]:
    """Median, mean and 90th percentile of |a[t - 1][:dims] - s[t][:dims]|, and the median of
    |s[t][:dims] - s[t - 1][:dims]|, in mm, over consecutive frames of one episode."""
    files = sorted(root.glob("data/*/*.parquet"))
    if not files:
        raise FileNotFoundError(
            f"{root}: no data/*/*.parquet; pass a LeRobotDataset root (e.g. R/data/mixed)"
        )
    frames = pd.concat(
        pd.read_parquet(f, columns=["observation.state", "action", "episode_index"]) for f in files
    )
    state = np.stack(frames["observation.state"].to_numpy())[:, :dims]
    action = np.stack(frames["action"].to_numpy())[:, :dims]
    episode = frames["episode_index"].to_numpy()
    same = episode[1:] == episode[:-1]
    gap = np.linalg.norm(action[:-1] - state[1:], axis=1)[same] * 1000
    step = np.linalg.norm(state[1:] - state[:-1], axis=1)[same] * 1000
    return {
        "gap_median_mm": float(np.median(gap)),
        "gap_mean_mm": float(gap.mean()),
        "gap_p90_mm": float(np.percentile(gap, 90)),
        "step_median_mm": float(np.median(step)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("root", type=Path, help="a LeRobotDataset root")
    for name, value in command_gap(parser.parse_args().root).items():
        print(f"{name}: {value:.1f}")


if __name__ == "__main__":
    main()
