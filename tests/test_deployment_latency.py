"""Deployment latency end to end: the frames training reads are the frames a non-paused deployment observes,
the micro-cam pair is the training motion pair, elapsed actions are skipped, and the CLIs take the options.

Call i of an episode observes at simulated step S[i]: the `sim_steps` of the reset (i = 0) or of call i - 1.
"""

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import torch
from gym_intercept.env import InterceptEnv
from gym_intercept.lerobot_config import InterceptEnvConfig
from helpers.cli import run_cli
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_tidal import TidalConfig, TidalPolicy

PARK = np.array([0.40, 0.0, 0.25, -1.0])
CALLS = 48  # three macro cycles of 16 calls
TIDAL_PATTERN = "macro,queued*3,micro,queued*3,micro,queued*3,micro,queued*3"
TINY = dict(
    backbone_dim=32,
    backbone_layers=1,
    dim_model=32,
    n_head_layers=1,
    dim_feedforward=64,
    motion_dim=16,
    motion_image_size=32,
    contact_key=None,
)
FEATURES = dict(
    input_features={
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
    },
    output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
)
PINNED = {  # (state offsets o_k, motion-partner offsets p_k), frames after the macro call's
    "orin": ([0, 7, 12, 17], [-5, 0, 7, 12]),  # macro 63 ms -> 3 held steps, micro 19 ms -> 1
    "heavy": ([0, 13, 18, 23], [-5, 0, 13, 18]),  # macro 170 ms -> 9 held steps, micro 19 ms -> 1
}


def matched(profile: str | None, **kwargs) -> TidalConfig:
    if profile is None:
        return TidalConfig(device="cpu", motion_source="predicted", **kwargs)
    return TidalConfig(
        device="cpu",
        deployment_latency=profile,
        latency_matched_training=True,
        motion_source="predicted",
        **kwargs,
    )


def tiny_policy(**kwargs) -> TidalPolicy:
    policy = TidalPolicy(TidalConfig(device="cpu", **TINY, **FEATURES, **kwargs))
    policy.eval()
    return policy


def traced(S: list[int], cfg: TidalConfig, start: int) -> tuple[list[int], list[int]]:
    """(S[start + kN] - S[start], S[start + kN - N] - S[start]) for every stage k."""
    N, K = cfg.n_action_steps, cfg.sampled_stages
    return (
        [S[start + k * N] - S[start] for k in range(K)],
        [S[start + k * N - N] - S[start] for k in range(K)],
    )


@pytest.fixture(scope="module")
def episodes() -> dict:
    """profile (None: paused) -> (S, agent_pos) of CALLS calls of an env holding PARK."""
    runs = {}
    for profile in (None, "orin", "heavy"):
        if profile is None:
            env = InterceptEnv(task="easy", pixels=False, protocol="paused")
        else:
            env = InterceptEnv(
                task="easy",
                pixels=False,
                protocol="non_paused",
                latency_source="declared",
                latency_profile=profile,
                call_pattern=matched(profile).call_pattern,
            )
        obs, info = env.reset(seed=0)
        S, states = [info["sim_steps"]], [obs["agent_pos"]]
        for _ in range(CALLS - 1):
            obs, _, terminated, truncated, info = env.step(PARK)
            assert not (terminated or truncated)
            S.append(info["sim_steps"])
            states.append(obs["agent_pos"])
        env.close()
        runs[profile] = (S, states)
    return runs


# -- a. the sampler's offsets are the deployment's ---------------------------------------------------------


@pytest.mark.parametrize("profile", ["orin", "heavy"])
def test_stage_offsets_are_the_frames_a_non_paused_run_observes(episodes, profile):
    cfg = matched(profile)
    assert cfg.call_pattern == TIDAL_PATTERN
    S, _ = episodes[profile]
    R = cfg.resolved_refresh_steps
    assert cfg.stage_offsets == traced(S, cfg, R) == PINNED[profile]
    assert traced(S, cfg, 2 * R) == PINNED[profile]  # the timeline is periodic from the second cycle on
    states, partners = PINNED[profile]
    assert cfg.observation_offsets == sorted(set(states) | set(partners))
    assert cfg.window_size == cfg.chunk_size + states[-1]


def test_paused_offsets_are_kN_and_kN_minus_N(episodes):
    cfg = matched(None)
    S, _ = episodes[None]
    assert S == list(range(CALLS))
    assert cfg.stage_offsets == traced(S, cfg, cfg.resolved_refresh_steps) == ([0, 4, 8, 12], [-4, 0, 4, 8])
    assert cfg.window_size == 28 and cfg.observation_offsets == [-4, 0, 4, 8, 12]


# -- b. the micro-cam pair at deployment is the training pair -----------------------------------------------


def _sim_steps_of(frames: torch.Tensor) -> list[int]:
    """Frames whose every pixel is sim_step / 1000 -> the sim steps."""
    flat = frames.flatten(1)
    assert torch.equal(flat.amin(1), flat.amax(1))
    return torch.round(flat[:, 0] * 1000).long().tolist()


def _spy_motion(policy: TidalPolicy, monkeypatch) -> list[tuple[list[int], list[int]]]:
    seen = []
    forward = policy.motion.forward

    def spy(prev, curr):
        seen.append((_sim_steps_of(prev), _sim_steps_of(curr)))
        return forward(prev, curr)

    monkeypatch.setattr(policy.motion, "forward", spy)
    return seen


@pytest.mark.parametrize("profile", [None, "orin"])
def test_micro_cam_pair_at_deployment_is_the_training_pair(episodes, monkeypatch, profile):
    torch.manual_seed(0)
    kwargs = {} if profile is None else dict(deployment_latency=profile, latency_matched_training=True)
    policy = tiny_policy(motion_source="predicted", **kwargs)
    cfg = policy.config
    N, R, K = cfg.n_action_steps, cfg.resolved_refresh_steps, cfg.sampled_stages
    states, partners = cfg.stage_offsets
    S, agent_pos = episodes[profile]

    # Deployment: every select_action on the frame the env returned for that call.
    seen = _spy_motion(policy, monkeypatch)
    calls = []
    policy.reset()
    for i in range(CALLS):
        before = len(seen)
        obs = {
            "observation.image": torch.full((1, 3, 32, 32), S[i] / 1000.0),
            "observation.state": torch.as_tensor(agent_pos[i])[None],
        }
        policy.select_action(obs)
        if len(seen) > before:
            calls.append(i)
    assert calls == list(range(0, CALLS, N))  # φ_motion runs on every micro call
    pairs = {i: (prev[0], curr[0]) for i, (prev, curr) in zip(calls, seen, strict=True)}
    assert pairs[0] == (S[0], S[0])  # nothing buffered yet: ΔI = 0
    for k in range(K):
        prev, curr = pairs[R + k * N]
        assert (prev - S[R], curr - S[R]) == (partners[k], states[k])

    # Training: the pair forward() hands φ_motion for a window whose frame at offset j was observed at 100 +
    # j.
    seen.clear()
    B, start = 64, 100
    frames = torch.tensor([start + j for j in cfg.observation_offsets], dtype=torch.float32)
    batch = {
        "observation.image": (frames / 1000.0).view(1, -1, 1, 1, 1).expand(B, -1, 3, 32, 32),
        "observation.state": torch.zeros(B, len(frames), 7),
        "action": torch.zeros(B, cfg.window_size, 4),
        "action_is_pad": torch.zeros(B, cfg.window_size, dtype=torch.bool),
    }
    torch.manual_seed(1)
    policy.forward(batch)
    ((prev, curr),) = seen
    trained = {(p - start, c - start) for p, c in zip(prev, curr, strict=True)}
    assert trained == set(zip(partners, states, strict=True))  # 64 samples draw every stage


# -- c. skipping the actions that elapsed while computing -------------------------------------------------


def _executed(policy: TidalPolicy, calls: int) -> tuple[list[int], list[int]]:
    """Executed action index per call and the calls that made a chunk, when chunk action i == i."""
    H = policy.config.chunk_size
    made = []

    def generate(intent, obs, flow_steps):
        made.append(policy.call_counts.steps)
        return torch.arange(H, dtype=torch.float32).view(1, H, 1).expand(1, H, 4)

    policy._loop.generate = generate
    policy.reset()
    obs = {
        "observation.image": torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(0)),
        "observation.state": torch.zeros(1, 7),
    }
    return [int(policy.select_action(obs)[0, 0]) for _ in range(calls)], made


def test_orin_elapsed_steps():
    elapsed = TidalConfig(device="cpu", deployment_latency="orin").elapsed_steps
    assert elapsed == dict(full=5, macro=3, micro=1, queued=0, refresh=1)  # a refresh call is priced as micro


def test_tidal_skips_3_actions_on_the_macro_call_and_1_on_micro_calls():
    actions, made = _executed(tiny_policy(deployment_latency="orin", skip_elapsed_actions=True), CALLS)
    assert made == list(range(0, CALLS, 4))
    assert actions == [(3 if t % 16 < 4 else 1) + t % 4 for t in range(CALLS)]
    assert actions[:16] == [3, 4, 5, 6, 1, 2, 3, 4, 1, 2, 3, 4, 1, 2, 3, 4]


def test_replan_skips_5_actions():
    actions, made = _executed(
        tiny_policy(inference_schedule="replan", deployment_latency="orin", skip_elapsed_actions=True), 24
    )
    assert made == list(range(0, 24, 4))
    assert actions == [5, 6, 7, 8] * 6


def test_open_loop_executes_5_to_15_and_replans_every_11_calls():
    policy = tiny_policy(inference_schedule="open_loop", deployment_latency="orin", skip_elapsed_actions=True)
    actions, made = _executed(policy, 33)
    assert made == [0, 11, 22]
    assert actions == list(range(5, 16)) * 3
    assert policy.config.call_pattern == "full,queued*10"  # what the env must charge for this policy


def test_skip_needs_room_in_the_chunk():
    # heavy: a macro call takes 9 steps, so a chunk of 13 holds 9 + N = 13 actions and one of 12 does not.
    TidalConfig(
        device="cpu",
        deployment_latency="heavy",
        skip_elapsed_actions=True,
        chunk_size=13,
        intent_refresh_steps=16,
    )
    with pytest.raises(ValueError) as err:
        TidalConfig(device="cpu", deployment_latency="heavy", skip_elapsed_actions=True, chunk_size=12)
    for name in ("skip_elapsed_actions", "deployment_latency", "chunk_size"):
        assert name in str(err.value)


@pytest.mark.parametrize("field", ["skip_elapsed_actions", "latency_matched_training"])
def test_latency_options_need_a_deployment_latency(field):
    with pytest.raises(ValueError, match=f"TidalConfig.{field} needs deployment_latency"):
        TidalConfig(device="cpu", **{field: True})


@pytest.mark.parametrize("schedule", ["tidal", "open_loop", "replan"])
def test_zero_latency_options_change_nothing(schedule):
    obs = {
        "observation.image": torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(0)),
        "observation.state": torch.randn(1, 7, generator=torch.Generator().manual_seed(1)),
    }
    runs = []
    for kwargs in (
        {},
        dict(deployment_latency="zero", skip_elapsed_actions=True, latency_matched_training=True),
    ):
        torch.manual_seed(0)
        policy = tiny_policy(inference_schedule=schedule, motion_source="predicted", **kwargs)
        torch.manual_seed(1)
        policy.reset()
        runs.append((torch.stack([policy.select_action(obs) for _ in range(24)]), policy.config))
    (off, cfg_off), (on, cfg_on) = runs
    assert torch.equal(off, on)
    assert cfg_on.stage_offsets == cfg_off.stage_offsets and cfg_on.call_pattern == cfg_off.call_pattern


# -- d. the env states what it charges ---------------------------------------------------------------------


def test_env_config_call_pattern():
    missing = InterceptEnvConfig(task="easy", protocol="non_paused")  # a policy plugin may still fill it in
    with pytest.raises(ValueError, match="--env.call_pattern"):
        missing.sim_settings()  # make_env reads these before it builds any env
    cfg = InterceptEnvConfig(task="easy", protocol="non_paused", call_pattern="tidal")
    assert cfg.call_pattern == TidalConfig(device="cpu").call_pattern == TIDAL_PATTERN
    for bad, item in (("macro,queued*3,mikro", "'mikro'"), ("full,queued*0", "'queued*0'")):
        with pytest.raises(ValueError, match=re.escape(f"at {item}")):
            InterceptEnvConfig(task="easy", protocol="non_paused", call_pattern=bad)


# -- e. lerobot-train and lerobot-eval take the options ----------------------------------------------------


@pytest.fixture(scope="module")
def trained_and_evaluated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("deployment_latency")
    data = tmp / "easy"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "gym_intercept.collect",
            "--task",
            "easy",
            "--episodes",
            "2",
            "--root",
            str(data),
            "--image-size",
            "32",
            "--no-video",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    train = tmp / "train"
    run_cli(
        "lerobot-train",
        "--policy.type=tidal",
        "--dataset.repo_id=local/intercept_easy",
        f"--dataset.root={data}",
        "--policy.backbone_dim=32",
        "--policy.backbone_layers=1",
        "--policy.dim_model=32",
        "--policy.n_head_layers=1",
        "--policy.dim_feedforward=64",
        "--policy.motion_source=predicted",
        "--policy.motion_representation=decoded",
        "--policy.deployment_latency=orin",
        "--policy.latency_matched_training=true",
        "--steps=3",
        "--batch_size=4",
        "--num_workers=0",
        "--save_freq=3",
        "--policy.push_to_hub=false",
        "--trackio.enable=false",
        "--policy.device=cpu",
        f"--output_dir={train}",
    )
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"
    out = tmp / "eval"
    run_cli(
        "lerobot-eval",
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--policy.skip_elapsed_actions=true",
        "--env.type=intercept",
        "--env.task=easy",
        "--env.image_size=32",
        "--env.protocol=non_paused",
        "--env.call_pattern=tidal",
        "--env.episode_length=20",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={out}",
    )
    return checkpoint, out


def test_lerobot_train_and_eval_take_the_latency_options(trained_and_evaluated):
    checkpoint, out = trained_and_evaluated
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["deployment_latency"] == "orin" and config["latency_matched_training"] is True
    assert config["motion_representation"] == "decoded"
    assert (out / "eval_info.json").is_file()
    assert json.loads((out / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
