"""Pre/post-processing pipelines of the TIDAL policy, built from lerobot's standard steps.

The saved pipelines keep the named steps (`rename_observations_processor`, `device_processor`,
`normalizer_processor`, `unnormalizer_processor`) that lerobot-eval and fine-tuning override.
"""

from __future__ import annotations

from lerobot.processor.factory import make_default_pre_post_processors

from lerobot_policy_tidal.configuration_tidal import TidalConfig


def make_tidal_pre_post_processors(config: TidalConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats)
