"""MuJoCo dynamic-interception benchmark of the TIDAL paper (§IV): intercept a moving cube, put it
into a drawer and close the drawer, under paused or non-paused physics.

Importing registers the gym ids `gym_intercept/{Static,Easy,Hard}-v0` and the LeRobot env type
`intercept` (`--env.type=intercept --env.task=static|easy|hard`); MuJoCo is loaded only by gym.make.
"""

import gymnasium as gym

from gym_intercept import eval_hooks
from gym_intercept.lerobot_config import InterceptEnvConfig
from gym_intercept.sim_robot import InterceptSim, InterceptSimConfig  # lerobot robot type `intercept_sim`
from gym_intercept.tiers import TIERS


def register_tiers() -> None:
    """Register the gym id of every tier in TIERS that is not registered yet."""
    for tier in TIERS.values():
        if tier.gym_id not in gym.registry:
            gym.register(
                id=tier.gym_id,
                entry_point="gym_intercept.env:InterceptEnv",
                max_episode_steps=tier.episode_steps,
                kwargs={"task": tier.name},
            )


register_tiers()

eval_hooks.install()  # lerobot-eval fills in --env.call_pattern from the evaluated policy

__all__ = ["InterceptEnvConfig", "InterceptSim", "InterceptSimConfig", "TIERS", "register_tiers"]
