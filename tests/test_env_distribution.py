"""gym_intercept is a distribution of its own, usable without the policy plugin (like gym-aloha / gym-pusht)."""

import importlib.metadata
import importlib.resources
import subprocess
import sys

WITHOUT_POLICY = """
import importlib.abc
import sys


class BlockPolicy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "lerobot_policy_tidal":
            raise ImportError(f"{name} is blocked in this test")


sys.meta_path.insert(0, BlockPolicy())
import gymnasium as gym
from lerobot.envs.configs import EnvConfig

import gym_intercept

assert EnvConfig.get_choice_class("intercept") is gym_intercept.InterceptEnvConfig
env = gym.make("gym_intercept/Easy-v0", image_size=32, protocol="paused")
obs, info = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
env.close()
assert not any(name.split(".")[0] == "lerobot_policy_tidal" for name in sys.modules)
print("env ok")
"""


def test_the_env_is_an_installed_distribution_with_its_scene():
    assert importlib.metadata.version("gym_intercept") == "0.1.0"
    assert (importlib.resources.files("gym_intercept") / "assets" / "intercept.xml").is_file()
    requires = importlib.metadata.requires("lerobot_policy_tidal") or []
    assert any(r.replace(" ", "").startswith("gym_intercept==") for r in requires), requires


def test_the_env_registers_resets_and_steps_without_the_policy_package():
    proc = subprocess.run([sys.executable, "-c", WITHOUT_POLICY], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "env ok" in proc.stdout
