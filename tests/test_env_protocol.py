"""Paused and non-paused physics: held steps per call, the simulated-time budget, logs and replay."""

import json
import time

import numpy as np
import pytest
from chunk_timing import CONTROL
from gym_intercept.env import InterceptEnv
from gym_intercept.oracle import InterceptOracle

import lerobot_policy_tidal  # noqa: F401  (registers the call patterns tidal, open_loop, replan)

PARK = np.array([0.40, 0.0, 0.25, -1.0])


def constant(ms: float) -> str:
    return f"full={ms},macro={ms},micro={ms},queued={ms}"


@pytest.mark.parametrize(
    "ms,held", [(0, 0), (9, 0), (10, 1), (19, 1), (30, 2), (50, 3), (93, 5), (170, 9), (200, 10)]
)
def test_declared_latency_holds_round_half_up_of_ms_over_20_each_call(ms, held):
    assert CONTROL.steps_during(ms) == held
    env = InterceptEnv(
        task="easy", pixels=False, protocol="non_paused", latency_profile=constant(ms), call_pattern="tidal"
    )
    env.reset(seed=0)
    for call in range(1, 8):
        _, _, _, _, info = env.step(PARK)
        assert info["held_steps"] == held
        assert info["sim_steps"] == call * (held + 1)


@pytest.mark.parametrize(
    "schedule,profile,expected",
    [
        ("tidal", "orin", [3, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0] * 2),  # macro 63 ms, micro 19 ms
        ("replan", "orin", [5, 0, 0, 0] * 8),  # full 93 ms every 4 calls
        ("open_loop", "heavy", [10] + [0] * 15 + [10] + [0] * 15),  # full 200 ms every 16 calls
    ],
)
def test_declared_latency_follows_the_schedule(schedule, profile, expected):
    env = InterceptEnv(
        task="easy", pixels=False, protocol="non_paused", latency_profile=profile, call_pattern=schedule
    )
    env.reset(seed=0)
    held = [env.step(PARK)[4]["held_steps"] for _ in expected]
    assert held == expected


def _oracle_run(seed: int, on_step=None, **kwargs) -> tuple[list[dict], list[dict]]:
    env = InterceptEnv(task="hard", **kwargs)
    oracle = InterceptOracle(env)
    obs, info = env.reset(seed=seed)
    observations, infos = [obs], [info]
    while True:
        if on_step is not None:
            on_step(len(infos))
        obs, _, terminated, truncated, info = env.step(oracle.act(obs))
        observations.append(obs)
        infos.append(info)
        if terminated or truncated:
            env.close()
            return observations, infos


def _assert_same(run_a, run_b):
    (obs_a, info_a), (obs_b, info_b) = run_a, run_b
    assert len(obs_a) == len(obs_b)
    for a, b in zip(obs_a, obs_b, strict=True):
        np.testing.assert_equal(a, b)  # recursive: the camera dict under `pixels` too
    assert [i["held_steps"] for i in info_a] == [i["held_steps"] for i in info_b]


def test_paused_equals_non_paused_with_zero_latency_bit_for_bit():
    paused = _oracle_run(3, image_size=32)
    assert paused[1][-1]["is_success"]
    _assert_same(
        paused,
        _oracle_run(3, image_size=32, protocol="non_paused", latency_profile="zero", call_pattern="tidal"),
    )


def test_budget_counts_simulated_steps_and_holding_stops_at_the_end():
    env = InterceptEnv(
        task="easy",
        pixels=False,
        protocol="non_paused",
        latency_profile=constant(93),
        call_pattern="tidal",
        episode_steps=62,
    )
    env.reset(seed=0)
    for call in range(1, 11):  # 5 held + 1 per call: 60 steps after 10 calls
        _, _, terminated, truncated, info = env.step(PARK)
        assert not (terminated or truncated) and info["sim_steps"] == 6 * call
    _, _, terminated, truncated, info = env.step(PARK)
    assert truncated and not terminated
    assert info["sim_steps"] == 62 and info["held_steps"] == 2  # held steps stop at the budget
    assert info["held_log"] == [5] * 10 + [2]


def test_success_ends_the_episode_under_latency():
    _, infos = _oracle_run(
        0, pixels=False, protocol="non_paused", latency_profile="orin", call_pattern="tidal"
    )
    assert infos[-1]["is_success"] and infos[-1]["sim_steps"] < 400
    assert sum(i["held_steps"] for i in infos) + len(infos) - 1 == infos[-1]["sim_steps"]


def test_measured_latency_counts_the_wall_clock_gap():
    env = InterceptEnv(task="easy", pixels=False, protocol="non_paused", latency_source="measured")
    env.reset(seed=0)
    held = []
    for _ in range(3):
        time.sleep(0.1)  # a 100 ms "inference"
        held.append(env.step(PARK)[4]["held_steps"])
    assert all(4 <= h <= 7 for h in held), held  # 5 steps, give or take scheduling on a busy machine
    scaled = InterceptEnv(
        task="easy", pixels=False, protocol="non_paused", latency_source="measured", latency_scale=0.0
    )
    scaled.reset(seed=0)
    time.sleep(0.1)
    assert scaled.step(PARK)[4]["held_steps"] == 0


def test_a_measured_run_replays_exactly_from_its_held_log(tmp_path):
    log = tmp_path / "held.jsonl"

    def think(call):  # a policy whose compute time varies from call to call
        time.sleep(0.015 * (call % 4))

    measured = _oracle_run(
        5,
        on_step=think,
        pixels=False,
        protocol="non_paused",
        latency_source="measured",
        held_log_path=str(log),
    )
    held = [i["held_steps"] for i in measured[1][1:]]
    assert max(held) >= 2 and min(held) == 0
    record = json.loads(log.read_text())
    assert record["seed"] == 5 and record["held"] == held and record["task"] == "hard"
    assert measured[1][-1]["held_log"] == held
    replayed = _oracle_run(
        5, pixels=False, protocol="non_paused", latency_source="replay", replay_log_path=str(log)
    )
    _assert_same(measured, replayed)


def test_replay_refuses_a_run_that_outgrows_its_log(tmp_path):
    log = tmp_path / "held.jsonl"
    log.write_text(json.dumps({"seed": 0, "held": [1, 2]}) + "\n")
    env = InterceptEnv(
        task="easy", pixels=False, protocol="non_paused", latency_source="replay", replay_log_path=str(log)
    )
    env.reset(seed=0)
    assert [env.step(PARK)[4]["held_steps"] for _ in range(2)] == [1, 2]
    with pytest.raises(RuntimeError, match="has 2 calls"):
        env.step(PARK)
    env.reset(seed=1)
    with pytest.raises(RuntimeError, match="no record for the episode with seed 1"):
        env.step(PARK)


def test_async_delay_with_zero_latency_is_paused_bit_for_bit():
    paused = _oracle_run(3, image_size=32)
    _assert_same(
        paused,
        _oracle_run(3, image_size=32, protocol="async_delay", latency_profile="zero", call_pattern="tidal"),
    )


def test_async_delay_hands_each_call_the_observation_its_delay_old_and_never_holds_after_the_first():
    """Call i's action is applied at step s_i = d_0 + i; its observation is the one of step s_i - d_i. The
    same physics paused (the first call's hold as d_0 commands to stay at home) gives the reference
    observations."""
    profile, pattern = "full=100,macro=60,micro=20,queued=0", "macro,queued*3,micro,queued*3"
    delays = [3, 0, 0, 0, 1, 0, 0, 0]
    rng = np.random.default_rng(0)
    actions = [PARK + np.array([*rng.uniform(-0.1, 0.1, 3), 0.0]) for _ in range(24)]
    env = InterceptEnv(
        task="hard", image_size=32, protocol="async_delay", latency_profile=profile, call_pattern=pattern
    )
    obs, _ = env.reset(seed=4)
    seen, held = [obs], []
    for action in actions:
        obs, _, _, _, info = env.step(action)
        seen.append(obs)
        held.append(info["held_steps"])
    assert held == [3] + [0] * 23  # only the first call holds
    reference = InterceptEnv(task="hard", image_size=32)
    first, _ = reference.reset(seed=4)
    # what the arm holds before an episode's first command
    home = np.array([*reference.layout.hand_home, -1.0])
    steps = [first] + [reference.step(a)[0] for a in [home] * 3 + actions]  # steps[k]: after k control steps
    for i in range(1, len(actions)):
        applied_at = delays[0] + i  # call i's action is applied in control step applied_at + 1
        np.testing.assert_equal(seen[i], steps[applied_at - delays[i % 8]])
    # A chunk computed from the observation at step t is executed from step t + d: here call 4 (a micro call,
    # d = 1) acts on the observation after step 6, in control step 8.
    np.testing.assert_equal(seen[4], steps[6])
    assert not all(np.array_equal(seen[4]["environment_state"], s["environment_state"]) for s in steps[7:8])


def test_async_delay_logs_each_calls_delay_and_refuses_measured_latency(tmp_path):
    log = tmp_path / "held.jsonl"
    env = InterceptEnv(
        task="easy",
        pixels=False,
        protocol="async_delay",
        latency_profile="orin",
        call_pattern="tidal",
        episode_steps=20,
        held_log_path=str(log),
    )
    env.reset(seed=1)
    while not any(env.step(PARK)[2:4]):
        pass
    record = json.loads(log.read_text())
    expected = CONTROL.steps_during  # the orin profile's steps per call kind
    assert record["held"][:8] == [expected(63), 0, 0, 0, expected(19), 0, 0, 0]
    # one step per call, plus the first call's hold
    assert sum(record["held"][:1]) + len(record["held"]) == 20
    with pytest.raises(ValueError, match="async_delay.*latency_source='declared'"):
        InterceptEnv(task="easy", pixels=False, protocol="async_delay", latency_source="measured")


def test_a_pattern_with_first_calls_charges_them_once_then_the_period_from_where_it_stands():
    """ "macro|micro,queued*3" (a macro first call, then head calls only): call 0 holds a macro call's 3
    steps, every later call by the period at its own index (a micro call's 1 every fourth), in this episode
    and the next."""
    env = InterceptEnv(
        task="easy",
        pixels=False,
        protocol="non_paused",
        latency_profile="full=100,macro=60,micro=20,queued=0",
        call_pattern="macro|micro,queued*3",
    )
    for seed in (0, 1):
        env.reset(seed=seed)
        held = [env.step(PARK)[4]["held_steps"] for _ in range(9)]
        assert held == [3, 0, 0, 0, 1, 0, 0, 0, 1]
