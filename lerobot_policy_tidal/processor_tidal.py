"""Pre/post-processing pipelines of the TIDAL policy, built from lerobot's standard steps.

The saved pipelines keep the named steps (`rename_observations_processor`, `device_processor`,
`normalizer_processor`, `unnormalizer_processor`) that lerobot-eval and fine-tuning override.
The binary contact signal is left unnormalised, so that the contact gate can read c in {0, 1}.
"""

from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_policy_tidal.configuration_tidal import TidalConfig


def make_tidal_pre_post_processors(config: TidalConfig, dataset_stats=None):
    """LeRobot's default policy processors for a TIDAL config: the contact flag stays unnormalised."""
    s = make_default_policy_processor_steps(config, dataset_stats)
    # `normalize_observation_keys` is saved with the pipeline and survives the overrides of fine-tuning.
    s.normalize.normalize_observation_keys = {k for k in config.input_features if k != config.contact_key}
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, s.to_device, s.normalize],
        output_steps=[s.unnormalize, s.to_cpu],
    )
