"""Speed of the interception env (paper §IV benchmark): physics, env.step with and without the camera,
non-paused stepping and whole oracle episodes. Prints a table; single process, no video encoding.

    MUJOCO_GL=egl python examples/bench_env.py [--steps 2000] [--task hard]
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import mujoco
from gym_intercept.oracle import InterceptOracle
from gym_intercept.scene import N_SUBSTEPS, Scene
from gym_intercept.tiers import TIERS, get_tier

import lerobot_policy_tidal  # noqa: F401  (registers the gym ids and the call patterns tidal/open_loop/replan)


def time_env_steps(task: str, steps: int, **kwargs) -> tuple[float, float]:
    """(env.step calls per second, simulated control steps per second) with the oracle acting;
    only the time inside env.step is counted."""
    env = gym.make(get_tier(task).gym_id, **kwargs)
    oracle = InterceptOracle(env)
    obs, _ = env.reset(seed=0)
    oracle.reset()
    env.step(oracle.act(obs))  # first render creates the GL context
    inside, sim_steps, episode = 0.0, 0, 0
    for _ in range(steps):
        action = oracle.act(obs)
        start = time.perf_counter()
        obs, _, terminated, truncated, info = env.step(action)
        inside += time.perf_counter() - start
        sim_steps += 1 + info["held_steps"]
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=episode)
            oracle.reset()
    env.close()
    return steps / inside, sim_steps / inside


def time_physics(steps: int) -> float:
    """Bare MuJoCo: N_SUBSTEPS mj_step per control step, no Python control code."""
    scene = Scene()
    scene.reset(scene.layout.region_low)
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(scene.model, scene.data, nstep=N_SUBSTEPS)
    return steps / (time.perf_counter() - start)


def time_oracle_episodes(task: str, episodes: int, **kwargs) -> tuple[float, float]:
    """(episodes per minute, success rate) of whole oracle episodes, resets included."""
    env = gym.make(get_tier(task).gym_id, **kwargs)
    oracle = InterceptOracle(env)
    start, successes = time.perf_counter(), 0
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        oracle.reset()
        while True:
            obs, _, terminated, truncated, info = env.step(oracle.act(obs))
            if terminated or truncated:
                successes += info["is_success"]
                break
    env.close()
    return 60 * episodes / (time.perf_counter() - start), successes / episodes


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--task", default="hard", choices=sorted(TIERS))
    args = parser.parse_args()
    print(
        f"cpus={os.cpu_count()} load={os.getloadavg()[0]:.2f} MUJOCO_GL={os.environ.get('MUJOCO_GL')} "
        f"task={args.task}"
    )

    rows = [
        (
            f"physics: {N_SUBSTEPS} x mj_step (one control step)",
            f"{time_physics(args.steps):,.0f} steps/s",
            "",
        )
    ]
    calls, _ = time_env_steps(args.task, args.steps, pixels=False)
    rows.append(("env.step, no pixels", f"{calls:,.0f} steps/s", "target >= 2,000"))
    for size in (64, 96):
        calls, _ = time_env_steps(args.task, args.steps, image_size=size)
        rows.append(
            (
                f"env.step, pixels {size}x{size}",
                f"{calls:,.0f} steps/s",
                "target >= 150" if size == 64 else "",
            )
        )
    calls, sim = time_env_steps(
        args.task, args.steps, protocol="non_paused", latency_profile="orin", call_pattern="tidal"
    )
    rows.append(
        ("env.step, non_paused orin/tidal, pixels 64", f"{calls:,.0f} calls/s", f"{sim:,.0f} sim steps/s")
    )
    per_min, success = time_oracle_episodes(args.task, args.episodes)
    rows.append(
        (
            f"oracle episodes, pixels 64 ({args.episodes})",
            f"{per_min:,.0f} episodes/min",
            f"success {success:.2f}",
        )
    )
    per_min, success = time_oracle_episodes(args.task, args.episodes, pixels=False)
    rows.append(
        (
            f"oracle episodes, no pixels ({args.episodes})",
            f"{per_min:,.0f} episodes/min",
            f"success {success:.2f}",
        )
    )

    width = max(len(r[0]) for r in rows)
    print(f"| {'what':<{width}} | {'speed':>20} | note")
    print(f"|{'-' * (width + 2)}|{'-' * 22}|------")
    for what, speed, note in rows:
        print(f"| {what:<{width}} | {speed:>20} | {note}")


if __name__ == "__main__":
    main()
