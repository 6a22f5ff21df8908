"""Run the project's and LeRobot's CLIs as subprocesses in tests, and train the tiny deployable checkpoint."""

import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent

# The head of a `python -c` script in which `lerobot_policy_tidal` cannot be imported (the env must stand
# alone).
BLOCK_TIDAL = """
import importlib.abc
import sys


class BlockTidal(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "lerobot_policy_tidal":
            raise ImportError(f"{name} is blocked in this test")


sys.meta_path.insert(0, BlockTidal())
"""


def run(*cmd, timeout: float) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, (
        f"{cmd[0]} exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    )
    return proc


def train_tiny_checkpoint(root: Path, *, collect_timeout: float, train_timeout: float) -> Path:
    """A real 5-step `lerobot-train` of a tiny TIDAL on two collected oracle episodes at 32 px.

    motion_source=none: lerobot-rollout hands a policy only `observation.state` and the camera frames
    (`observation.images.workspace`), so a checkpoint that reads the contact or the cube state cannot be
    deployed.
    """
    run(
        sys.executable,
        "-m",
        "gym_intercept.collect",
        "--task",
        "easy",
        "--episodes",
        "2",
        "--root",
        root / "data",
        "--image-size",
        "32",
        "--no-video",
        timeout=collect_timeout,
    )
    run(
        BIN / "lerobot-train",
        "--policy.type=tidal",
        "--policy.backbone_dim=32",
        "--policy.backbone_layers=1",
        "--policy.dim_model=32",
        "--policy.n_head_layers=1",
        "--policy.dim_feedforward=64",
        "--policy.motion_source=none",
        "--dataset.repo_id=local/x",
        f"--dataset.root={root / 'data'}",
        "--steps=5",
        "--batch_size=4",
        "--num_workers=0",
        "--policy.push_to_hub=false",
        "--trackio.enable=false",
        "--policy.device=cpu",
        f"--output_dir={root / 'train'}",
        timeout=train_timeout,
    )
    return root / "train" / "checkpoints" / "last" / "pretrained_model"


def run_cli(
    name: str, *args: str, timeout: float = 600, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    """Run a lerobot console script of this venv; fail with its output if it exits non-zero."""
    proc = subprocess.run([str(BIN / name), *args], capture_output=True, text=True, timeout=timeout, cwd=cwd)
    if proc.returncode != 0:
        raise AssertionError(
            f"{name} exited {proc.returncode}\n--- stdout\n{proc.stdout[-4000:]}\n--- "
            f"stderr\n{proc.stderr[-8000:]}"
        )
    return proc
