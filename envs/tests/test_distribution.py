"""The benchmark is a distribution of its own, `lerobot_env_intercept` (package gym_intercept), usable without
the policy plugin (like gym-aloha / gym-pusht): LeRobot's plugin discovery registers
`--env.type=intercept`."""

import importlib.metadata
import importlib.resources
import subprocess
import sys

from env_testing import BLOCK_POLICY

WITHOUT_POLICY = (
    BLOCK_POLICY
    + """
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env
from lerobot.utils.import_utils import register_third_party_plugins

assert "gym_intercept" not in sys.modules
register_third_party_plugins()  # what every lerobot CLI does before it parses
cfg = EnvConfig.get_choice_class("intercept")(task="easy", image_size=32)
vec = make_env(cfg, n_envs=1)["easy"][0]
obs, info = vec.reset(seed=[0])
obs, reward, terminated, truncated, info = vec.step(vec.action_space.sample())
vec.close()
assert type(cfg).__module__ == "gym_intercept.lerobot_config"
assert not any(name.split(".")[0] == "lerobot_policy_tidal" for name in sys.modules)
print("env ok")
"""
)


def test_the_env_is_an_installed_distribution_with_its_scene():
    assert importlib.metadata.version("lerobot_env_intercept") == "0.2.0"
    assert (importlib.resources.files("gym_intercept") / "assets" / "intercept.xml").is_file()


def test_the_env_registers_resets_and_steps_without_the_policy_package():
    proc = subprocess.run([sys.executable, "-c", WITHOUT_POLICY], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "env ok" in proc.stdout
