"""docs/extending.md's recipes, followed as written: each addition is one entry in one file, and works from
there."""

import gym_intercept
import gymnasium as gym
import numpy as np
from chunk_timing import LATENCY_PROFILES, LatencyProfile
from gym_intercept.env import InterceptEnv
from gym_intercept.lerobot_config import InterceptEnvConfig
from gym_intercept.tiers import _DYNAMIC_TEXT, MINUS_X, PLUS_Y, TIERS, Tier

from lerobot_policy_tidal import TidalConfig

PARK = np.array([0.40, 0.0, 0.25, -1.0])


def test_a_latency_profile_is_one_entry_in_chunk_timing(monkeypatch):
    monkeypatch.setitem(
        LATENCY_PROFILES, "thor", LatencyProfile({"full": 60.0, "macro": 40.0, "micro": 12.0, "queued": 0.0})
    )
    InterceptEnvConfig(task="easy", protocol="non_paused", latency_profile="thor", call_pattern="tidal")
    env = InterceptEnv(
        task="easy",
        pixels=False,
        protocol="non_paused",
        latency_profile="thor",
        call_pattern="tidal",
        episode_steps=60,
    )
    env.reset(seed=0)
    held = [env.step(PARK)[4]["held_steps"] for _ in range(8)]
    assert held == [2, 0, 0, 0, 1, 0, 0, 0]  # macro 40 ms, micro 12 ms, queued 0 at 50 Hz
    assert TidalConfig(device="cpu", deployment_latency="thor").elapsed_steps == {
        "full": 3,
        "macro": 2,
        "micro": 1,
        "queued": 0,
        "refresh": 1,  # a refresh call is priced as a micro call
    }


def test_a_tier_is_one_entry_in_tiers(monkeypatch):
    brisk = Tier(
        name="brisk",
        gym_name="Brisk",
        speed_range=(0.20, 0.30),
        start_directions=(MINUS_X, PLUS_Y),
        turn_rate=0.0,
        episode_steps=400,
        description=_DYNAMIC_TEXT,
    )
    monkeypatch.setitem(TIERS, "brisk", brisk)
    gym_intercept.register_tiers()  # what importing gym_intercept runs
    try:
        assert InterceptEnvConfig(task="brisk").gym_id == "gym_intercept/Brisk-v0"
        env = gym.make("gym_intercept/Brisk-v0", pixels=False)
        env.reset(seed=0)
        env.step(PARK)
        assert env.unwrapped.tier is brisk and 0.20 <= env.unwrapped._speed <= 0.30
        env.close()
    finally:
        gym.registry.pop("gym_intercept/Brisk-v0", None)


def test_a_league_method_is_one_entry_in_methods(monkeypatch):
    from pathlib import Path

    from reproduction import league

    method = league.Method(
        "Async chunking (s = 4)", "baseline_motion", "replan", ("async",), skip=True, n_action_steps=4
    )
    monkeypatch.setitem(league.METHODS, "async_chunking_s4", method)
    cell = league.LeagueCell("async_chunking_s4", "hard", "async", delay=4)
    argv = league.eval_argv(league.LEAGUE, Path("<out>"), cell, 0, "cpu", "validation")
    assert "--policy.n_action_steps=4" in argv and "--env.protocol=async_delay" in argv
    assert "--env.latency_profile=full=80,macro=80,micro=19,queued=0" in argv
    assert (
        f"--env.call_pattern={league.call_pattern(cell)}" in argv
        and league.call_pattern(cell) == "full,queued*3"
    )
    assert cell.name == "async_chunking_s4-hard-async-d4"
