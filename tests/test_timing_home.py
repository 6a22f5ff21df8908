"""One home for timing (chunk_timing): the policy runs where the benchmark is not installed, the policy
distribution pulls no MuJoCo, and no library module states the control rate or period a second time."""

import ast
import json
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "tests" / "fixtures" / "replay" / "checkpoint"
BENCHMARK = ("gym_intercept", "lerobot_env_intercept", "mujoco", "gymnasium_robotics")

# A robot machine: the benchmark and MuJoCo cannot be imported at all.
WITHOUT_BENCHMARK = f"""
import importlib.abc, sys
BLOCKED = {BENCHMARK!r}

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{{name}} is blocked in this test (a robot machine without the benchmark)")

sys.meta_path.insert(0, Block())
"""


def test_a_checkpoint_loads_and_acts_with_the_benchmark_and_mujoco_blocked():
    script = (
        WITHOUT_BENCHMARK
        + f"""
import torch
from lerobot.policies.factory import make_pre_post_processors

from lerobot_policy_tidal import TidalConfig, TidalPolicy

config = TidalConfig.from_pretrained({str(CHECKPOINT)!r})
policy = TidalPolicy.from_pretrained({str(CHECKPOINT)!r}).eval()
pre, post = make_pre_post_processors(config, pretrained_path={str(CHECKPOINT)!r})
obs = {{key: torch.rand(1, *feature.shape) for key, feature in config.input_features.items()}}
obs["task"] = ["Intercept the moving red cube"]
actions = [post(policy.select_action(pre(dict(obs)))) for _ in range(6)]
assert all(a.shape == (1, config.action_feature.shape[0]) and torch.isfinite(a).all() for a in actions)
assert not [m for m in sys.modules if m.split(".")[0] in {BENCHMARK!r}], sorted(sys.modules)
print("acted", len(actions))
"""
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "acted 6" in proc.stdout


def _requirements(distribution: str, extras: frozenset[str]) -> set[tuple[str, frozenset[str]]]:
    """The installed distribution's requirements that apply with `extras`: (name, the extras it asks for)."""
    from packaging.requirements import Requirement

    needed = set()
    for text in metadata.requires(distribution) or []:
        requirement = Requirement(text)
        if requirement.marker is None or any(
            requirement.marker.evaluate({"extra": e}) for e in extras or {""}
        ):
            needed.add((re.sub(r"[-_.]+", "_", requirement.name.lower()), frozenset(requirement.extras)))
    return needed


def test_installing_the_policy_distribution_alone_pulls_no_mujoco_and_no_benchmark():
    """The installed metadata's requirement graph, as pip resolves it: from `lerobot_policy_tidal` with no
    extra, through every requirement that applies, no MuJoCo, no gymnasium-robotics and no interception
    env."""
    seen, todo = set(), [("lerobot_policy_tidal", frozenset())]
    while todo:
        name, extras = todo.pop()
        if (name, extras) in seen:
            continue
        seen.add((name, extras))
        try:
            todo += sorted(_requirements(name, extras))
        except metadata.PackageNotFoundError:
            continue  # an optional platform dependency not installed here
    names = {name for name, _ in seen}
    assert "chunk_timing" in names and "lerobot" in names and "torch" in names
    assert not names & {"mujoco", "gymnasium_robotics", "lerobot_env_intercept"}, sorted(names)
    sim = {name for name, _ in _requirements("lerobot_policy_tidal", frozenset({"sim"}))}
    assert "lerobot_env_intercept" in sim  # the benchmark is one extra away


def test_pip_resolves_the_policy_distribution_from_scratch_without_mujoco(tmp_path):
    """What a fresh venv would install: pip resolves the timing and policy distributions from their sources
    and PyPI, ignoring everything installed here (a dry run: metadata only, nothing installed)."""
    report = tmp_path / "report.json"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet",
         "--report", str(report), str(ROOT / "timing"), str(ROOT)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    names = {
        item["metadata"]["name"].lower().replace("-", "_")
        for item in json.loads(report.read_text())["install"]
    }
    assert {"lerobot_policy_tidal", "chunk_timing", "lerobot", "torch"} <= names, sorted(names)
    assert not names & {"mujoco", "gymnasium_robotics", "lerobot_env_intercept"}, sorted(names)


# ---------------------------------------------------------------------------------------------- one period

LIBRARY = [
    ROOT / "lerobot_policy_tidal",
    ROOT / "envs" / "gym_intercept",
    ROOT / "reproduction",
    ROOT / "examples",
]
TIMING_NAME = re.compile(r"(fps|hz|period|_dt$|^dt$|control_ms|rate$)", re.IGNORECASE)
PERIOD_LITERALS = {50, 50.0, 0.02, 20, 20.0}
TIMING_TEXT = re.compile(r"fps=50(\.0)?\b|refill_seconds=0?\.02\b")


def _literal_periods(source: str) -> list[str]:
    """Places where a timing-named target, keyword, dict key or comparison is given 50 (Hz), 20 (ms) or 0.02
    (s) as a literal, or a string spells a rate flag with the benchmark's rate."""
    found = []

    def literal(node) -> bool:
        return (
            isinstance(node, ast.Constant)
            and type(node.value) in (int, float)
            and node.value in PERIOD_LITERALS
        )

    def name_of(node) -> str:
        return node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else ""

    for node in ast.walk(ast.parse(source)):
        where = f"line {getattr(node, 'lineno', '?')}"
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if (
                any(TIMING_NAME.search(name_of(t)) for t in targets)
                and node.value is not None
                and literal(node.value)
            ):
                found.append(f"{where}: {ast.unparse(node)}")
        elif (
            isinstance(node, ast.keyword)
            and node.arg
            and TIMING_NAME.search(node.arg)
            and literal(node.value)
        ):
            found.append(f"{where}: {node.arg}={ast.unparse(node.value)}")
        elif isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if (
                    isinstance(key, ast.Constant)
                    and isinstance(key.value, str)
                    and TIMING_NAME.search(key.value)
                    and literal(value)
                ):
                    found.append(f"{where}: {key.value!r}: {ast.unparse(value)}")
        elif isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            if any(TIMING_NAME.search(name_of(s)) for s in sides) and any(literal(s) for s in sides):
                found.append(f"{where}: {ast.unparse(node)}")
        elif (
            isinstance(node, ast.Constant) and isinstance(node.value, str) and TIMING_TEXT.search(node.value)
        ):
            found.append(f"{where}: {node.value!r}")
    return found


def test_no_library_module_states_the_control_period_a_second_time():
    """chunk_timing.CONTROL is the clock: env, policy, reproduction and examples derive their rate from it."""
    offenders = {
        str(path.relative_to(ROOT)): hits
        for folder in LIBRARY
        for path in sorted(folder.rglob("*.py"))
        if (hits := _literal_periods(path.read_text()))
    }
    assert not offenders, offenders


@pytest.mark.parametrize(
    "line",
    [
        "fps: int = 50",
        "deployment_fps = 50.0",
        "CONTROL_DT = 0.02",
        "metadata = {'render_fps': 50}",
        "x = make(fps=50)",
        "if self.fps != 50: pass",
        "argv = ['--fps=50']",
    ],
)
def test_the_period_check_catches_each_way_of_restating_it(line):
    assert _literal_periods(line), line


def test_the_env_derives_its_step_and_render_rate_from_the_clock():
    import gym_intercept  # noqa: F401
    import gymnasium as gym
    from chunk_timing import CONTROL
    from gym_intercept.env import InterceptEnv
    from gym_intercept.lerobot_config import InterceptEnvConfig
    from gym_intercept.scene import CONTROL_DT, N_SUBSTEPS, load_model

    assert InterceptEnv.metadata["render_fps"] == CONTROL.fps and InterceptEnvConfig().fps == CONTROL.fps
    assert load_model().opt.timestep * N_SUBSTEPS == pytest.approx(CONTROL_DT) and CONTROL_DT == CONTROL.dt
    env = gym.make("gym_intercept/Easy-v0", pixels=False)
    assert env.unwrapped.metadata["render_fps"] == CONTROL.fps
    env.close()


def test_every_public_module_level_class_and_function_of_the_three_distributions_has_a_docstring():
    missing = []
    for folder in (
        ROOT / "lerobot_policy_tidal",
        ROOT / "envs" / "gym_intercept",
        ROOT / "timing" / "chunk_timing",
    ):
        for path in sorted(folder.rglob("*.py")):
            for node in ast.parse(path.read_text()).body:
                if (
                    isinstance(node, (ast.FunctionDef, ast.ClassDef))
                    and not node.name.startswith("_")
                    and ast.get_docstring(node) is None
                ):
                    missing.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}")
    assert not missing, missing
