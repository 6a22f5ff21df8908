"""Difficulty tiers of the dynamic-interception benchmark (paper §IV-A: a static check plus Easy
and Hard dynamic tiers), shared by the env, its gym registrations and the LeRobot EnvConfig.

Kept free of MuJoCo and torch so that `import gym_intercept` stays cheap.
"""

from __future__ import annotations

from dataclasses import dataclass

# Unit vectors of the four cardinal directions on the table (world frame, x away from the robot).
PLUS_X, MINUS_X, PLUS_Y, MINUS_Y = (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)


@dataclass(frozen=True)
class Tier:
    """One difficulty tier: the cube's speed, headings and turns, the time budget and the instruction."""

    name: str  # what `--env.task` takes
    gym_name: str  # gym id `gym_intercept/<gym_name>-v0`
    speed_range: tuple[float, float]  # target speed, m/s, drawn uniformly per episode
    start_directions: tuple[tuple[float, float], ...]  # initial heading, drawn uniformly
    turn_rate: float  # random 90-degree turns per second inside the region (boundary turns come on top)
    episode_steps: int  # budget in simulated 20 ms control steps
    description: str  # the language instruction (`task_description`, the dataset's task string)

    @property
    def gym_id(self) -> str:
        return f"gym_intercept/{self.gym_name}-v0"


_DYNAMIC_TEXT = "Intercept the moving red cube, put it in the drawer and close the drawer."

TIERS: dict[str, Tier] = {
    "static": Tier(
        name="static",
        gym_name="Static",
        speed_range=(0.0, 0.0),
        start_directions=(PLUS_X,),
        turn_rate=0.0,
        episode_steps=300,
        description="Pick up the red cube, put it in the drawer and close the drawer.",
    ),
    # Easy: slow, and it starts towards the robot or towards the drawer, the two headings that
    # shorten the reach (the paper's "kinematically favourable" motions).
    "easy": Tier(
        name="easy",
        gym_name="Easy",
        speed_range=(0.10, 0.16),
        start_directions=(MINUS_X, MINUS_Y),
        turn_rate=0.0,
        episode_steps=400,
        description=_DYNAMIC_TEXT,
    ),
    "hard": Tier(
        name="hard",
        gym_name="Hard",
        speed_range=(0.16, 0.26),
        start_directions=(PLUS_X, MINUS_X, PLUS_Y, MINUS_Y),
        turn_rate=0.5,
        episode_steps=400,
        description=_DYNAMIC_TEXT,
    ),
}


def get_tier(name: str) -> Tier:
    """The tier named `name`, or an error naming the known ones."""
    try:
        return TIERS[name]
    except KeyError:
        raise ValueError(f"Unknown interception tier task={name!r}; choose one of {sorted(TIERS)}.") from None
