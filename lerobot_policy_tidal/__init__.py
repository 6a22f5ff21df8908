"""TIDAL (Temporally Interleaved Diffusion and Action Loop) as a LeRobot policy plugin.

Importing the package registers the `tidal` policy type and the `intercept` env (gym_intercept);
lerobot's plugin discovery imports it because the distribution is named `lerobot_policy_tidal`.
"""

import gym_intercept  # noqa: F401  (registers the interception env with gymnasium and lerobot)

from lerobot_policy_tidal.configuration_tidal import TidalConfig
from lerobot_policy_tidal.modeling_tidal import TidalPolicy
from lerobot_policy_tidal.processor_tidal import make_tidal_pre_post_processors

__all__ = ["TidalConfig", "TidalPolicy", "make_tidal_pre_post_processors"]
