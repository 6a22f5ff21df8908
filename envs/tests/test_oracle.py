"""The scripted oracle solves every tier under paused physics (the collector's premise), also after a
wandering start."""

import gym_intercept
import numpy as np
import pytest
from gym_intercept.env import InterceptEnv
from gym_intercept.oracle import OPEN, InterceptOracle, Phase, WanderingOracle, run_episode


@pytest.mark.parametrize("task", sorted(gym_intercept.TIERS))
def test_oracle_succeeds_on_the_first_twenty_seeds(task):
    # Measured: 20 of 20 on every tier (and 40 of 40 on seeds 0-39), in at most 202 of the 300/400 steps.
    env = InterceptEnv(task=task, pixels=False)
    oracle = InterceptOracle(env)
    results = [run_episode(env, oracle, seed) for seed in range(20)]
    failed = [(seed, r) for seed, r in enumerate(results) if not r["success"]]
    assert not failed, failed
    assert max(r["steps"] for r in results) < env.episode_steps


def test_oracle_grasps_the_moving_cube_before_it_is_released_from_its_drive():
    env = InterceptEnv(task="hard", pixels=False)
    oracle = InterceptOracle(env)
    obs, info = env.reset(seed=4)
    oracle.reset()
    while info["target_driven"]:
        obs, _, _, _, info = env.step(oracle.act(obs))
    assert info["grasped"] and obs["contact"][0] == 1.0  # released by the grasp, not by a bump


def test_a_wandering_start_moves_the_hand_away_from_the_oracle_then_hands_over():
    env = InterceptEnv(task="easy", pixels=False)
    wandering, oracle = WanderingOracle(env, max_steps=60), InterceptOracle(env)
    draws = []
    for seed in range(6):
        wandering.reset(seed=seed)
        draws.append(wandering.wander_steps)
    assert len(set(draws)) > 1 and all(0 <= d <= 60 for d in draws)
    seed = next(s for s, d in enumerate(draws) if d >= 20)
    obs, _ = env.reset(seed=seed)
    wandering.reset(seed=seed)
    oracle.reset()
    hands = []
    for call in range(wandering.wander_steps + 1):
        action = wandering.act(obs)
        if call < wandering.wander_steps:  # random points, gripper open: not what the oracle does
            assert not np.allclose(action, oracle.act(obs)) and action[3] == OPEN
        else:
            assert wandering.phase is Phase.APPROACH  # the oracle takes over from its first phase
        hands.append(obs["agent_pos"][:3].copy())
        obs, *_ = env.step(action)
    assert np.linalg.norm(hands[-1] - hands[0]) > 0.05  # the hand went somewhere meanwhile
    wandering.reset(seed=seed)
    assert wandering.wander_steps == draws[seed]  # the episode's seed fixes its wandering


def test_wandering_episodes_mostly_still_succeed():
    # Measured with up to 120 wandering calls: easy 20 of 20 seeds (static 15, hard 19: a long wander can
    # use up the time budget).
    env = InterceptEnv(task="easy", pixels=False)
    results = [run_episode(env, WanderingOracle(env, max_steps=120), seed) for seed in range(10)]
    assert sum(r["success"] for r in results) >= 8, results
