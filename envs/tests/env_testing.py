"""What the env distribution's test modules share (a module of its own: `conftest` names two files in this
repository)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
# Python run first in a subprocess that must not see the policy plugin: importing it fails.
BLOCK_POLICY = """
import importlib.abc
import sys


class BlockPolicy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "lerobot_policy_tidal":
            raise ImportError(f"{name} is blocked in this test")


sys.meta_path.insert(0, BlockPolicy())
"""


def run_lerobot(name: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run a lerobot console script of this venv; fail with its output if it exits non-zero."""
    proc = subprocess.run([str(BIN / name), *args], capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, (
        f"{name} exited {proc.returncode}\n{proc.stdout[-4000:]}\n{proc.stderr[-8000:]}"
    )
    return proc
