"""TIDAL (Temporally Interleaved Diffusion and Action Loop) as a LeRobot policy plugin.

Importing the package registers the `tidal` policy type and the call patterns `tidal`, `open_loop` and
`replan` (each schedule at TidalConfig's defaults, in chunk_timing); lerobot's plugin discovery imports it
because the distribution is named `lerobot_policy_tidal`. It does not need the interception benchmark (the
`sim` extra, lerobot_env_intercept), which registers `--env.type=intercept` through its own plugin.
"""

from chunk_timing import register_call_pattern

from lerobot_policy_tidal import cli_hooks
from lerobot_policy_tidal.configuration_tidal import TidalConfig
from lerobot_policy_tidal.inference_schedule import SCHEDULES
from lerobot_policy_tidal.modeling_tidal import TidalPolicy
from lerobot_policy_tidal.processor_tidal import make_tidal_pre_post_processors


def _default_pattern(schedule: str):
    return lambda: TidalConfig(inference_schedule=schedule, device="cpu").call_pattern


for _schedule in SCHEDULES:  # built when a name is first read, not at import
    register_call_pattern(_schedule, _default_pattern(_schedule))

cli_hooks.install()  # the config's and checks' own messages reach lerobot-train/-eval users (cli_hooks.py)

__all__ = ["TidalConfig", "TidalPolicy", "make_tidal_pre_post_processors"]
