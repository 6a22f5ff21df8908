"""Episode seeds: the one definition of which episodes are test episodes and which are for tuning.

Training seed s is evaluated on `--seed=TEST_BASE + 1000 s` (lerobot-eval runs episode i of a cell with
seed base + i), in every cell, so cells are paired episode by episode. Tuning uses VALIDATION_BASE. The
policy episodes that join φ_motion's pretraining (reproduction.policy_frames) use POLICY_BASE.
"""

TEST_BASE = 1000
VALIDATION_BASE = 500_000
MAX_EPISODES = 1000  # per training seed and cell: keeps the ranges below disjoint
POLICY_BASE = 2_000_000  # above the test and validation seeds of any training seed below 500
# Training seeds whose test episodes stay below VALIDATION_BASE.
TRAINING_SEEDS = range((VALIDATION_BASE - TEST_BASE) // MAX_EPISODES)


def test_seed_base(training_seed: int) -> int:
    return TEST_BASE + MAX_EPISODES * training_seed


def validation_seed_base(training_seed: int) -> int:
    return VALIDATION_BASE + MAX_EPISODES * training_seed


def episode_seeds(base: int, episodes: int) -> list[int]:
    if episodes > MAX_EPISODES:
        raise ValueError(f"{episodes} episodes per seed exceed MAX_EPISODES={MAX_EPISODES}.")
    return list(range(base, base + episodes))


def policy_seed(episode: int) -> int:
    """Env seed of policy episode `episode` (reproduction.policy_frames)."""
    return POLICY_BASE + episode


SPLITS = {"test": test_seed_base, "validation": validation_seed_base}


def seed_base(split: str, training_seed: int) -> int:
    """First episode seed of training seed `training_seed` in `split` (test | validation)."""
    return SPLITS[split](training_seed)
