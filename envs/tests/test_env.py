"""The interception env's gymnasium contract, determinism, target motion and argument checks."""

import subprocess
import sys

import gym_intercept
import gymnasium as gym
import numpy as np
import pytest
from gym_intercept.env import InterceptEnv
from gym_intercept.lerobot_config import InterceptEnvConfig
from gym_intercept.scene import CONTROL_DT
from gymnasium.utils.env_checker import check_env

HOME_OPEN = np.array([0.40, 0.0, 0.25, -1.0], dtype=np.float32)  # hand parked above the region, gripper open


@pytest.mark.parametrize("task", sorted(gym_intercept.TIERS))
def test_check_env_passes(task):
    env = gym.make(gym_intercept.TIERS[task].gym_id)
    check_env(env.unwrapped)
    env.close()


def test_registered_ids_carry_their_budget():
    for tier in gym_intercept.TIERS.values():
        spec = gym.spec(tier.gym_id)
        assert spec.max_episode_steps == tier.episode_steps and spec.kwargs["task"] == tier.name
    env = gym.make("gym_intercept/Hard-v0", pixels=False)
    assert env.get_wrapper_attr("_max_episode_steps") == 400
    assert env.unwrapped.task == "hard" and "drawer" in env.unwrapped.task_description
    assert env.metadata["render_fps"] == 50


def test_import_is_cheap():
    code = "import sys, gym_intercept; print('mujoco' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def _rollout(seed: int, steps: int, **kwargs) -> list[dict]:
    env = InterceptEnv(task="hard", **kwargs)
    obs, _ = env.reset(seed=seed)
    action_rng = np.random.default_rng(123)  # the same actions for every env seed
    trajectory = [obs]
    for _ in range(steps):
        obs, *_ = env.step(
            env.action_space.low + action_rng.random(4) * (env.action_space.high - env.action_space.low)
        )
        trajectory.append(obs)
    env.close()
    return trajectory


def test_same_seed_gives_bit_identical_observations_and_other_seeds_differ():
    first, again, other = _rollout(7, 100), _rollout(7, 100), _rollout(8, 100)
    for a, b in zip(first, again, strict=True):
        for key in ("agent_pos", "contact", "environment_state"):
            np.testing.assert_array_equal(a[key], b[key])
        np.testing.assert_array_equal(a["pixels"]["workspace"], b["pixels"]["workspace"])
    assert not np.array_equal(first[0]["environment_state"], other[0]["environment_state"])
    assert any(
        not np.array_equal(a["pixels"]["workspace"], b["pixels"]["workspace"])
        for a, b in zip(first, other, strict=True)
    )


def _drive(task: str, seed: int, steps: int):
    """Cube positions and velocities while the hand stays parked (the cube is driven throughout)."""
    env = InterceptEnv(task=task, pixels=False, episode_steps=steps)
    obs, info = env.reset(seed=seed)
    positions, velocities = [], []
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(HOME_OPEN)
        assert info["target_driven"]
        positions.append(obs["environment_state"][:2].astype(np.float64))
        velocities.append(obs["environment_state"][3:5].astype(np.float64))
    return env, np.array(positions), np.array(velocities)


@pytest.mark.parametrize("task,seed", [("easy", 0), ("easy", 1), ("hard", 2), ("hard", 3)])
def test_target_turns_at_boundaries_and_never_leaves_its_region(task, seed):
    env, positions, velocities = _drive(task, seed, 1500)
    low, high = env.layout.region_low, env.layout.region_high
    assert (positions >= low - 1e-6).all() and (positions <= high + 1e-6).all()
    speed = np.linalg.norm(velocities, axis=1)
    np.testing.assert_allclose(speed, speed[0], rtol=1e-4)  # constant speed ...
    assert (np.abs(velocities).min(axis=1) < 1e-6 * speed).all()  # ... along a cardinal direction
    headings = np.sign(np.round(velocities / speed[:, None]))
    turned = np.flatnonzero((headings[1:] != headings[:-1]).any(axis=1)) + 1
    assert len(turned) >= 4
    headings_before = headings[turned - 1]
    assert ((headings[turned] * headings_before).sum(axis=1) == 0).all()  # 90-degree turns
    # Where the cube turned, one step more on its old heading would have left the region.
    at_boundary = [
        not ((p + h * s * CONTROL_DT >= low) & (p + h * s * CONTROL_DT <= high)).all()
        for p, h, s in zip(positions[turned - 1], headings_before, speed[turned], strict=True)
    ]
    if task == "easy":  # no random turns: every turn is a boundary turn
        assert all(at_boundary)
    else:  # `hard` also turns inside the region
        assert any(at_boundary) and not all(at_boundary)


def test_static_cube_rests():
    env = InterceptEnv(task="static", pixels=False)
    obs, info = env.reset(seed=0)
    assert not info["target_driven"]
    for _ in range(20):
        obs, *_ = env.step(HOME_OPEN)
    assert np.abs(obs["environment_state"][3:6]).max() < 1e-3


def test_observation_layout():
    env = InterceptEnv(task="easy", image_size=48)
    obs, _ = env.reset(seed=0)
    assert set(obs["pixels"]) == {"workspace"}
    image = obs["pixels"]["workspace"]
    assert image.shape == (48, 48, 3) and image.dtype == np.uint8
    assert obs["agent_pos"].shape == (7,) and obs["agent_pos"].dtype == np.float32
    np.testing.assert_allclose(obs["agent_pos"][:3], env.layout.hand_home, atol=1e-4)
    assert obs["agent_pos"][3] == pytest.approx(0.08, abs=1e-3)  # open gripper
    assert obs["contact"].tolist() == [0.0]
    state = obs["environment_state"]
    assert state.shape == (7,) and state[6] == pytest.approx(0.15)
    assert np.linalg.norm(state[3:5]) > 0.09  # the first observation already shows the cube moving
    red = (image[..., 0] > 150) & (image[..., 1] < 80)
    assert red.sum() >= 9  # the cube is several pixels wide
    env.close()


def test_renderer_is_created_lazily_and_render_returns_rgb():
    env = InterceptEnv(task="easy", pixels=False, render_size=96)
    env.reset(seed=0)
    env.step(HOME_OPEN)
    assert env._renderers == {}  # none in __init__/reset/step: a forked vector-env worker would hang on it
    frame = env.render()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8 and frame.max() > 0
    env.close()
    assert env._renderers == {}


def test_actions_are_checked_clipped_and_counted():
    env = InterceptEnv(task="easy", pixels=False)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, 0.0, 0.1, 0.0]))
    assert info["clipped_actions"] == 0
    _, _, _, _, info = env.step(np.array([5.0, 0.0, 0.1, 3.0]))
    assert info["clipped_actions"] == 1
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([np.nan, 0.0, 0.1, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    env.reset(seed=1)
    _, _, _, _, info = env.step(np.array([0.5, 0.0, 0.1, 0.0]))
    assert info["clipped_actions"] == 0  # counted per episode


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(task="medium"), "Unknown interception tier"),
        (dict(protocol="realtime"), "Unknown protocol"),
        (dict(latency_source="guess"), "Unknown latency_source"),
        (dict(latency_profile="jetson"), "Bad latency_profile"),
        (dict(latency_profile="full=93,macro=63"), "Bad latency_profile"),
        (dict(latency_profile="full=-1,macro=0,micro=0,queued=0"), ">= 0"),
        (dict(call_pattern="sometimes"), "Bad call_pattern"),
        (dict(call_pattern="macro|"), "Bad call_pattern='macro\\|' at ''"),
        (dict(protocol="non_paused", latency_source="replay"), "needs replay_log_path"),
        (dict(image_size=8), "image_size"),
    ],
)
def test_bad_arguments_fail_at_construction(kwargs, message):
    with pytest.raises(ValueError, match=message):
        InterceptEnv(**kwargs)
    with pytest.raises(ValueError, match=message):
        InterceptEnvConfig(**kwargs)


def test_env_config_features_cover_every_observation():
    cfg = InterceptEnvConfig(
        task="hard",
        image_size=32,
        protocol="non_paused",
        latency_profile="heavy",
        call_pattern="full,queued*15",
    )
    assert cfg.gym_id == "gym_intercept/Hard-v0" and cfg.package_name == "gym_intercept"
    assert set(cfg.features) <= set(cfg.features_map)
    assert cfg.features["action"].type.name == "ACTION" and cfg.features_map["action"] == "action"
    assert cfg.features["pixels"].shape == (32, 32, 3)
    env = gym.make(cfg.gym_id, **cfg.gym_kwargs)
    obs, _ = env.reset(seed=0)
    cameras = obs.pop("pixels")
    obs.update({f"pixels.{camera}": image for camera, image in cameras.items()})
    assert set(obs) == {"pixels.workspace", *cfg.features} - {"action", "pixels"}
    assert obs.pop("pixels.workspace").shape == cfg.features["pixels"].shape
    for key, value in obs.items():
        assert value.shape == cfg.features[key].shape
    assert env.get_wrapper_attr("_max_episode_steps") == cfg.episode_length == 400
    assert env.unwrapped.protocol == "non_paused"
    env.close()


def test_lerobot_builds_the_env_from_its_sim_settings_with_the_collectors_keys():
    from gym_intercept.collect import dataset_features
    from lerobot.envs.factory import make_env

    cfg = InterceptEnvConfig(task="easy", image_size=32)
    vec = make_env(cfg, n_envs=2)["easy"][0]
    obs, info = vec.reset(seed=[3, 4])
    collected = dataset_features(32, video=False)
    assert set(obs) == set(collected) - {"action"}
    for key, value in obs.items():
        assert value.shape[1:] == tuple(collected[key]["shape"]), key
    state = next(f for f in vec.descriptor.features if f.name == "observation.state")
    assert state.names == tuple(collected["observation.state"]["names"])
    assert vec.descriptor.action_feature.names == tuple(collected["action"]["names"])
    assert vec.descriptor.control_mode == "position" and vec.descriptor.fps == 50
    vec.close()
