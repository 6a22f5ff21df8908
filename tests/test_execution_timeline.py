"""Each method's execution timeline, step by step, on a scripted policy in the real env: which chunk and which
of its actions runs in every control step, when a chunk becomes executable, and what real-time chunking is
given as the frozen prefix. The env is the referee of time (its `sim_steps`, `held_steps` and
`observation_delay`); the scripted chunks carry their own number and action index, so the log says exactly
what was executed.

The rule every method must keep: a chunk computed from the observation after control step t runs its action j
in control step t + 1 + j. Under `non_paused` the arm holds while a call computes; under `async_delay` it
plays the previous chunk while the next one computes, and the new chunk takes over d steps after its
observation.
"""

import json
import math

import numpy as np
import pytest
import torch
from gym_intercept.env import InterceptEnv

from lerobot_policy_tidal import TidalConfig
from lerobot_policy_tidal.inference_schedule import InferenceLoop

PROFILE = "full=100,macro=60,micro=20,queued=0"  # 5, 3 and 1 control steps at 50 Hz
PARK = np.array([0.40, 0.0, 0.25, -1.0])


class ScriptedPolicy:
    """The inference loop over chunks whose action j of chunk c is (c, j): what ran is read off the
    actions."""

    def __init__(
        self,
        schedule: str,
        guided: bool = False,
        n_action_steps: int = 4,
        blend_steps: int = 0,
        blend_weight: float = 0.5,
        async_swap: int | None = None,
        profile: str = PROFILE,
        serial_calls: bool = False,
    ):
        config = TidalConfig(
            device="cpu",
            inference_schedule=schedule,
            deployment_latency=profile,
            deployment_serial_calls=serial_calls,
            skip_elapsed_actions=True,
            n_action_steps=n_action_steps,
            chunk_blend_steps=blend_steps,
            chunk_blend_weight=blend_weight,
            async_intent_refresh=async_swap is not None,
            async_intent_swap_calls=async_swap,
        )
        self.loop = InferenceLoop(
            self.encode,
            self.generate,
            schedule=schedule,
            **config.plan_kwargs,
            async_swap_calls=config.async_intent_swap_calls,
            blend_steps=config.chunk_blend_steps,
            blend_weight=config.chunk_blend_weight,
        )
        self.loop.guided = guided
        self.config, self.chunks, self.guidance = config, [], []
        self.encoded, self.intents = (
            [],
            [],
        )  # the observation step each intent read; the intent each chunk used

    def encode(self, obs):
        self.encoded.append(obs)
        return len(self.encoded) - 1

    def generate(self, intent, obs, flow_steps, **rtc):
        c = len(self.chunks)
        chunk = torch.stack([torch.full((16,), float(c)), torch.arange(16.0)], dim=-1)[None]  # (1, H, 2)
        self.chunks.append(chunk)
        self.guidance.append(rtc)
        self.intents.append(intent)
        return chunk

    def act(self, obs) -> tuple[float, float]:
        c, j = self.loop.step(obs)[0].tolist()
        return c, j


def run(
    schedule: str,
    protocol: str,
    calls: int = 40,
    guided: bool = False,
    n_action_steps: int = 4,
    blend_steps: int = 0,
    blend_weight: float = 0.5,
    async_swap: int | None = None,
    profile: str = PROFILE,
    serial_calls: bool = False,
):
    """Per call: (chunk, action index, control step its action ran in, observation step of that chunk). A
    blended action carries the blend of both chunks' (chunk, index): its chunk is the newer one, its
    ceiling."""
    policy = ScriptedPolicy(
        schedule, guided, n_action_steps, blend_steps, blend_weight, async_swap, profile, serial_calls
    )
    env = InterceptEnv(
        task="easy",
        pixels=False,
        protocol=protocol,
        latency_profile=profile,
        call_pattern=policy.config.call_pattern,
        serial_calls=serial_calls,
        episode_steps=400,
    )
    env.reset(seed=0)
    timeline, observed_at, delay, steps = [], {}, None, 0  # steps: control steps done before this call
    for _ in range(calls):
        # obs: its step
        c, j = policy.act(steps if protocol == "non_paused" or delay is None else steps - delay)
        _, _, _, _, info = env.step(PARK)
        ran_in = info["sim_steps"]  # the call's own action is the last control step of its env.step
        chunk = math.ceil(c)
        if chunk not in observed_at:  # the call that computed chunk c: its observation's step
            observed_at[chunk] = steps if protocol == "non_paused" or delay is None else steps - delay
        if c == chunk:
            c, j = int(c), int(j)
        timeline.append((c, j, ran_in, observed_at[chunk]))
        steps, delay = info["sim_steps"], info.get("observation_delay")
    return policy, timeline


@pytest.mark.parametrize("protocol", ["non_paused", "async_delay"])
@pytest.mark.parametrize("schedule", ["tidal", "replan", "open_loop"])
def test_every_executed_action_is_the_one_for_its_control_step(schedule, protocol):
    _, timeline = run(schedule, protocol)
    for c, j, ran_in, t in timeline:
        assert ran_in == t + 1 + j, (c, j, ran_in, t)
    chunks = [c for c, *_ in timeline]
    assert chunks == sorted(chunks) and len(set(chunks)) >= 3  # chunk after chunk, none used out of order


def test_under_async_delay_a_chunk_takes_over_d_steps_after_its_observation_and_the_arm_never_holds():
    """tidal under `async_delay` with macro 3 / micro 1 steps: the first chunk after the first call's 3-step
    hold, then chunk c's first action (index d) runs d steps after its observation, while the previous chunk
    played."""
    policy, timeline = run("tidal", "async_delay", calls=32)
    starts = {
        c: (j, ran_in, t) for c, j, ran_in, t in reversed(timeline)
    }  # each chunk's first executed action
    assert starts[0] == (3, 4, 0)  # held 3 steps, then action 3 in control step 4
    for c in range(1, 8):
        j, ran_in, t = starts[c]
        d = 3 if c % 4 == 0 else 1  # a macro call every 4 chunks (H = 16, N = 4)
        assert (j, ran_in - 1 - t) == (d, d)
    # one control step per call after the first
    assert [ran for *_, ran, _ in timeline] == list(range(4, 4 + 32))


def test_async_chunking_with_an_execution_horizon_of_8_plays_each_chunk_from_d_for_8_steps():
    """The league's asynchronous chunking: replan with N = s = 8 under `async_delay`, a full call taking d = 5
    steps. Every chunk after the first takes over 5 steps after its observation at action 5 and plays 8
    actions."""
    policy, timeline = run("replan", "async_delay", calls=40, n_action_steps=8)
    assert policy.config.call_pattern == "full,queued*7"
    for c in range(1, 5):
        played = [(j, ran_in, t) for k, j, ran_in, t in timeline if k == c]
        assert [j for j, _, _ in played] == list(range(5, 13))
        j, ran_in, t = played[0]
        assert ran_in - 1 - t == 5


def test_async_chunking_with_blending_merges_the_overlap_with_the_previous_chunks_action_for_that_step():
    """Blending (LeRobot's aligned merge, incoming weight w = 0.75) under `async_delay`, replan with s = 8 and
    d = 5: of each new chunk's 8 executed actions, the 3 for control steps the previous chunk also predicted
    are (1 - w) previous + w new for that step (the previous chunk's action k ran, or would run, in step
    obs + 1 + k); the other 5 are the new chunk's own."""
    policy, timeline = run(
        "replan", "async_delay", calls=48, n_action_steps=8, blend_steps=8, blend_weight=0.75
    )
    observed = {}
    for c, _, _, t in timeline:
        observed.setdefault(math.ceil(c), t)
    for c in range(1, 5):
        played = [(v, j, ran_in) for v, j, ran_in, t in timeline if math.ceil(v) == c]
        assert len(played) == 8
        for k, (v, j, ran_in) in enumerate(played):
            own = ran_in - 1 - observed[c]  # the new chunk's action for this control step
            previous = ran_in - 1 - observed[c - 1]  # the previous chunk's
            if previous < 16:
                assert k < 3 and (v, j) == (c - 0.25, 0.25 * previous + 0.75 * own), (c, k, v, j)
            else:
                assert (v, j) == (c, own), (c, k, v, j)


def test_async_intent_refresh_is_a_micro_call_and_its_intent_is_used_once_the_backbone_time_has_passed():
    """TIDAL with asynchronous intent refresh under `async_delay` (macro 3 / micro 1 steps, swap 4 calls after
    the launch): the first call computes the first intent itself and holds 3 steps; every later refresh call
    (kind `refresh`) is charged as a micro call (its chunk takes over 1 step after its observation) and starts
    the backbone on its own observation, and each intent is used from the first chunk observed at least the
    backbone's 3 steps after that observation."""
    policy, timeline = run("tidal", "async_delay", calls=56, async_swap=4)
    assert policy.config.call_pattern.startswith("macro|refresh,queued*3,micro,queued*3")
    starts = {c: (j, ran_in, t) for c, j, ran_in, t in reversed(timeline)}
    assert starts[0] == (3, 4, 0)  # held 3 steps, then action 3 in control step 4
    for c in range(1, 13):
        j, ran_in, t = starts[c]
        assert (j, ran_in - 1 - t) == (1, 1), c  # refresh calls (chunks 4, 8, 12) included
    observed = {c: t for c, (_, _, t) in starts.items()}
    assert policy.encoded == [
        0,
        observed[4],
        observed[8],
        observed[12],
    ]  # launched on the refresh call's observation
    assert policy.intents[:13] == [0] * 5 + [1] * 4 + [2] * 4
    for c, k in enumerate(policy.intents[:13]):
        if k:
            assert observed[c] >= policy.encoded[k] + 3, (c, k)  # not before the backbone could have finished


SLOW_BACKBONE = (
    "full=160,macro=120,micro=20,queued=0"  # 8, 6 and 1 control steps: a backbone call spans a head call
)


def chunk_starts(timeline) -> dict[int, tuple[int, int]]:
    """Per chunk: how many control steps old its observation was when the call that computed it was made
    (the env's delay for that call), and the action index it was played from (the policy's skip)."""
    starts = {}
    for c, j, ran_in, t in timeline:
        starts.setdefault(c, (ran_in - 1 - t, j))  # the computing call's action ran in the step after it
    return starts


def test_on_one_accelerator_the_head_call_during_a_backbone_call_waits_for_it():
    """TIDAL under `async_delay` with a 6-step backbone call and 1-step head calls: with an accelerator a call
    (today's protocol) every head call's chunk is observed 1 step before it takes over. With `serial_calls`
    the backbone call that takes over at call 16 starts at step 10, so the head call due at call 12 (wanting
    the accelerator from step 11) runs after it, at step 16: its observation is 6 steps old. The head calls
    after the backbone call do not wait. A policy planned for one accelerator (`deployment_serial_calls`)
    skips each chunk's own delay, so every action still runs in the control step it was computed for."""
    for serial, waited in ((False, 1), (True, 6)):
        _, timeline = run("tidal", "async_delay", calls=40, profile=SLOW_BACKBONE, serial_calls=serial)
        starts = chunk_starts(timeline)
        assert [starts[c] for c in range(1, 9)] == [(d, d) for d in (1, 1, waited, 6, 1, 1, waited, 6)], (
            serial,
            starts,
        )
        for c, j, ran_in, t in timeline:
            assert ran_in == t + 1 + j, (serial, c, j, ran_in, t)


def test_on_one_accelerator_a_background_refresh_delays_the_head_calls_it_overlaps():
    """Asynchronous intent refresh with the 6-step backbone, adopted 8 calls after the launch: with an
    accelerator a call every head call is 1 step old. On one accelerator the refresh at call 16 starts the
    backbone after its own head call, at step 16, for 6 steps: the head call due at call 20, which wanted the
    accelerator from step 19, runs at step 22 (4 steps old); the one at call 24 that adopts the new intent is
    on time again."""
    for serial, waited in ((False, 1), (True, 4)):
        policy, timeline = run(
            "tidal", "async_delay", calls=48, profile=SLOW_BACKBONE, serial_calls=serial, async_swap=8
        )
        starts = [start for c, start in sorted(chunk_starts(timeline).items()) if 1 <= c < 12]
        assert starts == [(d, d) for d in (1, 1, 1, 1, waited, 1, 1, 1, waited, 1, 1)], (serial, starts)
        assert all(ran_in == t + 1 + j for c, j, ran_in, t in timeline)
        assert policy.intents[4:11] == [0] * 2 + [1] * 4 + [2], (
            policy.intents
        )  # refreshes at chunks 4 and 8, adopted 2 chunks later either way


def test_one_accelerator_leaves_a_schedule_whose_calls_never_overlap_as_it_is():
    """Asynchronous chunking (replan, 8 actions a chunk, 8-step calls): each call computes while the previous
    chunk plays, one at a time already, so one accelerator changes no delay."""
    for serial in (False, True):
        policy, timeline = run(
            "replan", "async_delay", calls=40, n_action_steps=8, profile=SLOW_BACKBONE, serial_calls=serial
        )
        starts = chunk_starts(timeline)
        assert [starts[c] for c in range(1, 5)] == [(8, 8)] * 4, serial  # 8 steps old, played from action 8


def test_a_policy_planned_for_other_accelerators_than_the_env_models_is_refused():
    """Under `async_delay` a TIDAL policy that skips elapsed actions must plan them for the accelerators the
    env models: otherwise a chunk that waited plays shifted by the wait, with exit 0."""
    from gym_intercept.eval_hooks import AcceleratorMismatchError, resolve_call_pattern
    from gym_intercept.lerobot_config import InterceptEnvConfig

    policy = TidalConfig(device="cpu", deployment_latency=SLOW_BACKBONE, skip_elapsed_actions=True)
    env = InterceptEnvConfig(protocol="async_delay", latency_profile=SLOW_BACKBONE, serial_calls=True)
    with pytest.raises(AcceleratorMismatchError) as refused:
        resolve_call_pattern(policy, env)
    assert str(refused.value) == (
        "--env.serial_calls=true models one accelerator, and this policy plans the actions it skips for an "
        "accelerator a call (deployment_serial_calls=false): a chunk would play shifted by its call's wait. "
        "Set --policy.deployment_serial_calls=true."
    )
    policy.deployment_serial_calls = True
    resolve_call_pattern(policy, env)  # planned alike: accepted
    with pytest.raises(AcceleratorMismatchError, match="Set --policy.deployment_serial_calls=false"):
        resolve_call_pattern(
            policy, InterceptEnvConfig(protocol="async_delay", latency_profile=SLOW_BACKBONE)
        )


def test_one_accelerator_refuses_calls_it_cannot_keep_up_with_and_protocols_it_does_not_model():
    with pytest.raises(
        ValueError, match=r"computes for 8 control steps a period .* longer than the period's 4"
    ):
        InterceptEnv(
            task="easy",
            pixels=False,
            protocol="async_delay",
            latency_profile=SLOW_BACKBONE,
            call_pattern="full,queued*3",
            serial_calls=True,
        )
    with pytest.raises(
        ValueError, match=r"serial_calls=true models one accelerator under protocol='async_delay'"
    ):
        InterceptEnv(
            task="easy", pixels=False, protocol="non_paused", call_pattern="tidal", serial_calls=True
        )


@pytest.mark.parametrize("schedule,n_action_steps", [("tidal", 4), ("replan", 8)])
def test_rtc_is_given_the_previous_chunks_actions_from_the_new_observation_on(schedule, n_action_steps):
    """The frozen prefix of chunk c+1 is what ran while it computed: chunk c's actions in the d control steps
    after c+1's observation; the rest of chunk c is what the guidance blends towards (TIDAL, and the league's
    RTC: replan with an execution horizon of 8)."""
    policy, timeline = run(schedule, "async_delay", calls=40, guided=True, n_action_steps=n_action_steps)
    ran = {ran_in: (c, j) for c, j, ran_in, _ in timeline}
    observed = {c: t for c, _, _, t in timeline}
    assert policy.guidance[0] == {}  # nothing before the first chunk
    for c in range(1, 5):
        rtc = policy.guidance[c]
        d, prefix = rtc["inference_delay"], rtc["prev_chunk_left_over"][0]
        t = observed[c]
        executed = [ran[t + 1 + k] for k in range(d)]  # what ran between c's observation and its first action
        assert [tuple(int(v) for v in a) for a in prefix[:d].tolist()] == executed
        assert all(prev == c - 1 for prev, _ in executed)
        torch.testing.assert_close(prefix[d:], policy.chunks[c - 1][0, int(prefix[d - 1, 1]) + 1 :])


def test_lerobot_eval_runs_a_tidal_checkpoint_under_async_delay_with_rtc(tmp_path):
    from pathlib import Path

    from chunk_timing import LATENCY_PROFILES, held_pattern, parse_call_pattern
    from helpers.cli import run_cli

    checkpoint = Path(__file__).parent / "fixtures" / "replay" / "checkpoint"
    held_log = tmp_path / "held.jsonl"
    run_cli(
        "lerobot-eval",
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--policy.deployment_latency=orin",
        "--policy.skip_elapsed_actions=true",
        "--policy.rtc_config.execution_horizon=8",
        "--policy.rtc_config.max_guidance_weight=1",
        "--env.type=intercept",
        "--env.task=easy",
        "--env.image_size=32",
        "--env.episode_length=40",
        "--env.protocol=async_delay",
        "--env.latency_profile=orin",
        f"--env.held_log_path={held_log}",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={tmp_path / 'eval'}",
    )
    (episode,) = [json.loads(line) for line in held_log.read_text().splitlines()]
    delays = held_pattern(parse_call_pattern("tidal"), LATENCY_PROFILES["orin"])
    assert episode["held"] == [delays[i % len(delays)] for i in range(len(episode["held"]))]
    # only the first call held; one step per call after it
    assert episode["held"][0] + len(episode["held"]) == 40
