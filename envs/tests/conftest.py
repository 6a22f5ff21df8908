"""Fixtures of the env distribution's own tests: they need LeRobot and the env, never the policy plugin
(env_testing.py holds what the test modules import)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def intercept_dataset(tmp_path_factory) -> Path:
    """Two oracle episodes of the `easy` tier at 32 px, written by the real collector CLI."""
    root = tmp_path_factory.mktemp("intercept") / "easy"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "gym_intercept.collect",
            "--task",
            "easy",
            "--episodes",
            "2",
            "--root",
            str(root),
            "--image-size",
            "32",
            "--seed",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return root
