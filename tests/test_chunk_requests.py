"""Chunk requests, as LeRobot 0.7's policy server and RTC runner make them: `TidalPolicy.predict_action_chunk`
continues the schedule by default, declares its chunk contract, and is guided by LeRobot's RTC processor."""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.chunk import ExecutionMode
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.utils.feature_spec import FeatureSpec

from lerobot_policy_tidal import TidalConfig, TidalPolicy


def _policy(schedule: str = "tidal") -> TidalPolicy:
    cfg = TidalConfig(
        device="cpu",
        inference_schedule=schedule,
        chunk_size=16,
        n_action_steps=4,
        dim_model=32,
        n_heads=2,
        n_head_layers=1,
        dim_feedforward=64,
        backbone_dim=32,
        backbone_layers=1,
        backbone_heads=2,
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
            "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
    )
    return TidalPolicy(cfg).eval()


def _obs(seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.image": torch.rand(1, 3, 32, 32, generator=g),
        "observation.state": torch.randn(1, 2, generator=g),
        "task": ["a"],
    }


def test_a_chunk_request_is_the_next_micro_cycle_on_the_cached_intent():
    policy = _policy()
    encoded = []
    encode = policy.encode_intent
    policy.encode_intent = lambda batch: encoded.append(batch["observation.state"]) or encode(batch)
    chunks = [policy.predict_action_chunk(_obs(k)) for k in range(8)]
    assert all(c.shape == (1, 16, 2) for c in chunks)
    counts = policy.call_counts
    # H = 16 = intent_refresh_steps, N = 4: the backbone runs on calls 0 and 4, on those calls' observations.
    assert (counts.backbone_calls, counts.chunks, counts.head_evals, counts.steps) == (2, 8, 8, 32)
    assert [s.tolist() for s in encoded] == [
        _obs(0)["observation.state"].tolist(),
        _obs(4)["observation.state"].tolist(),
    ]
    # Call 5 used call 4's intent and call 5's state.
    intent = encode(_obs(4))
    policy.reset()
    policy._loop.intent, policy._loop.intent_step, policy._loop.counts.steps = intent, 16, 20
    torch.manual_seed(3)
    continued = policy.predict_action_chunk(_obs(5))
    torch.manual_seed(3)
    torch.testing.assert_close(continued, policy.generate_chunk(intent, _obs(5), 1))
    assert policy.call_counts.backbone_calls == 0
    # continue_schedule=False: a full stateless inference, nothing counted.
    policy.reset()
    policy.predict_action_chunk(_obs(0), continue_schedule=False)
    policy.predict_action_chunk(_obs(1), continue_schedule=False)
    assert (policy.call_counts.backbone_calls, policy.call_counts.chunks) == (0, 0)


def test_a_chunk_request_pairs_its_frame_with_the_previous_requests():
    cfg = _policy().config
    cfg.motion_source, cfg.contact_key = "predicted", None
    policy = TidalPolicy(cfg).eval()
    pairs = []
    policy.motion.register_forward_pre_hook(
        lambda mod, args: pairs.append(tuple(round(frame[0, 0, 0, 0].item(), 3) for frame in args))
    )
    for k in range(4):  # each request stands for N = 4 control steps: its partner is the request before it
        policy.predict_action_chunk({**_obs(k), "observation.image": torch.full((1, 3, 32, 32), k / 10)})
    assert pairs == [(0.0, 0.0), (0.0, 0.1), (0.1, 0.2), (0.2, 0.3)]
    policy.reset()
    policy.predict_action_chunk({**_obs(9), "observation.image": torch.full((1, 3, 32, 32), 0.9)})
    assert pairs[-1] == (0.9, 0.9)  # reset: ΔI = 0 on the first request again


@pytest.mark.parametrize("schedule", ["replan", "open_loop"])
def test_baseline_schedules_refresh_the_intent_on_every_request(schedule):
    policy = _policy(schedule)
    for k in range(3):
        policy.predict_action_chunk(_obs(k))
    assert (policy.call_counts.backbone_calls, policy.call_counts.head_evals) == (3, 12)  # 4 Euler steps each


@pytest.mark.parametrize(("schedule", "executed"), [("tidal", 4), ("replan", 4), ("open_loop", 16)])
def test_the_chunk_contract_is_one_current_observation_and_the_executed_prefix(schedule, executed):
    policy = _policy(schedule)
    policy.config.latency_stages = 4  # a training window of four stages: observation_delta_indices is not [0]
    assert policy.config.observation_delta_indices not in (None, [0])
    spec = policy.chunk_inference_spec()
    assert (spec.prediction_steps, spec.execution_steps, spec.current_observation_only) == (
        16,
        executed,
        True,
    )
    assert set(spec.modes) == {ExecutionMode.CHUNK, ExecutionMode.RTC_GUIDED} and spec.training_max_delay == 0
    policy.predict_action_chunk(_obs(0))
    assert policy.call_counts.steps == executed


def _features(**shapes) -> tuple[FeatureSpec, ...]:
    return tuple(
        FeatureSpec(name, shape, "uint8" if kind == "rgb" else "float32", kind, (), "s")
        for name, (kind, shape) in shapes.items()
    )


def test_a_server_supplies_exactly_the_features_the_policy_reads():
    policy = _policy()
    policy.config.input_features["observation.contact"] = PolicyFeature(FeatureType.STATE, (1,))
    image, state = ("rgb", (32, 32, 3)), ("tensor", (2,))
    policy.validate_chunk_input_features(
        _features(**{"observation.image": image, "observation.state": state})
    )
    # motion_source='none' reads no contact: a server need not (and must not) supply it.
    with pytest.raises(ValueError, match=r"missing \[\], not read \['observation.contact'\]"):
        policy.validate_chunk_input_features(
            _features(
                **{
                    "observation.image": image,
                    "observation.state": state,
                    "observation.contact": ("tensor", (1,)),
                }
            )
        )
    with pytest.raises(
        ValueError,
        match=r"'observation.image' is rgb \[32, 32, 3\].*trained on rgb \[32, 32, 3\]|"
        r"'observation.image' is rgb \[48, 48, 3\]",
    ):
        policy.validate_chunk_input_features(
            _features(**{"observation.image": ("rgb", (48, 48, 3)), "observation.state": state})
        )


def _rtc_policy(schedule: str, max_guidance_weight: float) -> TidalPolicy:
    policy = _policy(schedule)
    for p in policy.parameters():  # a head that does not output zeros (its output layers start at zero)
        torch.nn.init.normal_(p, std=0.2) if p.dim() > 1 else None
    policy.config.rtc_config = RTCConfig(execution_horizon=8, max_guidance_weight=max_guidance_weight)
    policy.init_rtc_processor()
    return policy


def test_rtc_guidance_on_the_one_step_micro_loop_is_a_blend_towards_the_previous_chunk():
    """One Euler step from noise x0: x1 = x̂ + w_g · W ⊙ (prev − x̂), x̂ the unguided one-step chunk, W
    LeRobot's prefix weights (1 up to the delay, a linear ramp to the execution horizon, 0 after) and w_g the
    guidance weight at τ = 0, which RTC clamps to max_guidance_weight. With max_guidance_weight = 1 the
    actions within the delay are exactly the previous chunk's and the ramp blends the two."""
    policy = _rtc_policy("tidal", max_guidance_weight=1.0)
    obs, noise = _obs(1), torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(0))
    intent = policy.encode_intent(obs)
    free = policy.generate_chunk(intent, obs, 1, noise)
    prev = torch.randn(8, 2, generator=torch.Generator().manual_seed(1))  # LeRobot's runner passes (T, A)
    policy._loop.intent, policy._loop.intent_step, policy._loop.counts.steps = intent, 0, 4  # a micro step
    guided = policy.predict_action_chunk(obs, noise=noise, inference_delay=3, prev_chunk_left_over=prev)
    assert policy.call_counts.backbone_calls == 0
    # Delay 3, horizon 8: 1 on actions 0-2, then (8 - i) / 6 on actions 3-7 (LeRobot's linear ramp), then 0.
    weights = torch.tensor([1.0] * 3 + [(8 - i) / 6 for i in range(3, 8)] + [0.0] * 8)[None, :, None]
    padded = torch.cat([prev, torch.zeros(8, 2)])[None]
    torch.testing.assert_close(guided, free + weights * (padded - free))
    torch.testing.assert_close(guided[0, :3], prev[:3])
    assert not torch.allclose(guided[0, 3:8], free[0, 3:8])
    torch.testing.assert_close(guided[0, 8:], free[0, 8:])


def test_rtc_guidance_default_weight_extrapolates_one_step_past_the_previous_chunk():
    policy = _rtc_policy("tidal", max_guidance_weight=10.0)
    obs, noise = _obs(1), torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(0))
    free = policy.predict_action_chunk(obs, continue_schedule=False, noise=noise)  # no prefix: unguided
    prev = torch.randn(8, 2, generator=torch.Generator().manual_seed(1))
    guided = policy.predict_action_chunk(
        obs, continue_schedule=False, noise=noise, inference_delay=3, prev_chunk_left_over=prev
    )
    torch.testing.assert_close(guided[0, :3], free[0, :3] + 10 * (prev[:3] - free[0, :3]))


@pytest.mark.parametrize(
    "schedule,weight,warned", [("tidal", 10.0, True), ("tidal", 1.0, False), ("replan", 10.0, False)]
)
def test_a_guidance_weight_above_one_on_a_one_step_head_is_warned_about(caplog, schedule, weight, warned):
    """The default weight (10) on TIDAL's one Euler step lands ten times past the previous chunk (above); the
    baselines' four-step integration is what LeRobot's default is made for."""
    with caplog.at_level("WARNING", logger="lerobot_policy_tidal.modeling_tidal"):
        _rtc_policy(schedule, max_guidance_weight=weight)
    messages = [r.getMessage() for r in caplog.records if "max_guidance_weight" in r.getMessage()]
    assert bool(messages) is warned, messages
    if warned:
        assert "max_guidance_weight=10 on this policy's one Euler step" in messages[0]
        assert "--inference.rtc.max_guidance_weight=1" in messages[0]


@pytest.mark.parametrize("horizon", [0, 17, 40])
def test_an_execution_horizon_beyond_the_chunk_is_refused_when_rtc_is_set_up(horizon):
    """lerobot-rollout and lerobot-eval both set RTC up through init_rtc_processor, before the first chunk."""
    policy = _policy("tidal")
    policy.config.rtc_config = RTCConfig(execution_horizon=horizon, max_guidance_weight=1.0)
    with pytest.raises(
        ValueError, match=rf"execution_horizon={horizon} .*chunk_size=16; give a value from 1 to 16"
    ):
        policy.init_rtc_processor()
    policy.config.rtc_config = RTCConfig(execution_horizon=16, max_guidance_weight=1.0)
    policy.init_rtc_processor()  # the whole chunk is allowed


def test_rtc_guides_the_baselines_multi_step_integration():
    policy = _rtc_policy("replan", max_guidance_weight=10.0)
    obs, noise = _obs(2), torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(0))
    prev = torch.randn(8, 2, generator=torch.Generator().manual_seed(1))
    free = policy.predict_action_chunk(obs, continue_schedule=False, noise=noise)
    guided = policy.predict_action_chunk(
        obs, continue_schedule=False, noise=noise, inference_delay=3, prev_chunk_left_over=prev
    )
    # Four guided steps pull the frozen prefix towards the previous chunk; the unweighted tail is not guided.
    assert (guided[0, :3] - prev[:3]).abs().mean() < 0.5 * (free[0, :3] - prev[:3]).abs().mean()
    assert policy.call_counts.head_evals == 0


def test_rtc_requests_follow_each_other_by_their_delay_and_refresh_the_intent_by_elapsed_steps():
    """LeRobot's RTC runner requests the next chunk as soon as one lands: the steps between two requests are
    the measured delay. With delay 3 the first intent is encoded at step 0, the next once 16 steps have passed
    (the request at step 18)."""
    policy = _policy()
    for k in range(8):
        policy.predict_action_chunk(_obs(k), inference_delay=0 if k == 0 else 3)
    counts = policy.call_counts
    assert (counts.steps, counts.chunks, counts.backbone_calls) == (21, 8, 2)
    assert policy._loop.intent_step == 18
