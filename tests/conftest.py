"""Shared fixtures: offline environment, a tiny synthetic LeRobotDataset on disk, the collector's dataset
(what the test modules import lives in helpers/)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

# Under `pytest -n W` each worker gets its share of the cores: a torch op's threads beyond it spin against the
# other workers' processes (test_training_lowers_the_loss: 51 s alone, 379 s with 2 threads beside a busy
# worker).
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    os.environ.setdefault(
        "OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
    )

import pytest
from helpers.data import write_synthetic_dataset

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> Path:
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "synthetic")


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


def pytest_collection_modifyitems(items):
    """The tiny reproduction run is the suite's longest chain of dependent tests (one module-scoped run): it
    is queued first, so that `pytest -n W --dist loadfile` (make test) runs every other module beside it."""
    items.sort(key=lambda item: item.path.name != "test_reproduce.py")
