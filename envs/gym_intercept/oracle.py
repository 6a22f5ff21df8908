"""Scripted expert of the interception benchmark (paper §IV-A "Data Collection": a paused-physics
oracle with privileged state). It leads the moving cube, grasps it, carries it into the drawer,
releases it and pushes the drawer shut, reading only the observation and the fixed scene layout.

    python -m gym_intercept.oracle --task hard --episodes 50 [--protocol non_paused --latency-profile orin]
"""

from __future__ import annotations

import argparse
from enum import Enum

import numpy as np

from gym_intercept.env import InterceptEnv

OPEN, CLOSE = -1.0, 1.0


class Phase(str, Enum):
    """The phase of the oracle's scripted interception."""

    APPROACH = "approach"  # hover above the point where the hand meets the cube
    DESCEND = "descend"  # go down to grasp height while tracking the cube
    CLOSE = "close"  # close the fingers, still tracking, until both pads hold the cube
    LIFT = "lift"
    CARRY = "carry"  # to above the open part of the drawer
    LOWER = "lower"
    RELEASE = "release"
    RISE = "rise"  # back up, gripper open
    TO_HANDLE = "to_handle"  # in front of the handle, at its height
    PUSH = "push"  # push the drawer shut
    BACK_OFF = "back_off"  # leave the handle so nothing touches the drawer at the end


class InterceptOracle:
    """`act(obs) -> action` for one `InterceptEnv` (pass the unwrapped env or any wrapper of it).

    Call `reset()` at the start of every episode. The oracle ignores latency: under `non_paused`
    physics it acts on stale observations, which is what makes latency measurable with it.
    """

    HOVER_Z = 0.10  # tcp height above the cube before descending (fingertips clear the cube)
    GRASP_Z = 0.04  # tcp height for grasping a cube resting on the table
    CARRY_Z = 0.20  # the held cube (its bottom 4 cm below the tcp) clears the cabinet top (13 cm)
    RELEASE_Z = 0.075  # cube bottom ~2 cm above the drawer floor
    PUSH_Z = 0.07  # height of the handle bar
    TRACK_LEAD = 0.04  # s the hand lags its command; the cube is led by that much when tracking
    DESCEND_WITHIN = 0.02  # m horizontal error under which the hand descends
    # Error (m) under which the gripper closes, across the pads (y) and along them (x, where the
    # cube can still slide in between).
    CLOSE_WITHIN = np.array([0.012, 0.006])
    MISSED_BELOW = 0.03  # gripper opening (m) that means it closed on nothing
    RELEASE_STEPS = 8
    PAD_HALF = 0.009  # m, half the finger pads' thickness along x
    PUSH_START = 0.04  # m in front of the handle where the push starts

    def __init__(self, env):
        self.env: InterceptEnv = env.unwrapped
        self.layout = self.env.layout
        self.hand_speed = self.env.HAND_SPEED
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """`seed` (the episode's) is unused: the oracle is deterministic; `WanderingOracle` draws from it."""
        self.phase = Phase.APPROACH
        self._phase_steps = 0
        self._anchor: np.ndarray | None = None  # where a phase that holds a position started

    def act(self, obs: dict) -> np.ndarray:
        tcp, opening = obs["agent_pos"][:3].astype(np.float64), float(obs["agent_pos"][3])
        state = obs["environment_state"].astype(np.float64)
        cube, cube_vel, drawer = state[:3], state[3:6], float(state[6])
        holding = obs["contact"][0] > 0.5
        action = self._policy(tcp, opening, cube, cube_vel, drawer, holding)
        self._phase_steps += 1
        return action.astype(np.float32)

    def _go(self, phase: Phase) -> None:
        self.phase, self._phase_steps, self._anchor = phase, 0, None

    def _policy(self, tcp, opening, cube, cube_vel, drawer, holding) -> np.ndarray:
        lay = self.layout
        P = Phase
        if self.phase is P.APPROACH:
            meet = self._meeting_point(tcp[:2], cube[:2], cube_vel[:2])
            lead = cube[:2] + cube_vel[:2] * self.TRACK_LEAD
            if np.linalg.norm(tcp[:2] - lead) < self.DESCEND_WITHIN and tcp[2] < self.HOVER_Z + 0.02:
                self._go(P.DESCEND)
            return np.array([*meet, self.HOVER_Z, OPEN])
        if self.phase is P.DESCEND:
            lead = cube[:2] + cube_vel[:2] * self.TRACK_LEAD
            # The hand trails its command by about TRACK_LEAD, so on target it sits over the cube itself.
            if tcp[2] < self.GRASP_Z + 0.008 and (np.abs(tcp[:2] - cube[:2]) < self.CLOSE_WITHIN).all():
                self._go(P.CLOSE)
            elif np.linalg.norm(tcp[:2] - cube[:2]) > 2 * self.DESCEND_WITHIN:
                self._go(P.APPROACH)  # the cube turned away under the hand
            return np.array([*lead, self.GRASP_Z, OPEN])
        if self.phase is P.CLOSE:
            lead = cube[:2] + cube_vel[:2] * self.TRACK_LEAD
            if holding and self._phase_steps >= 3:
                self._go(P.LIFT)
            elif opening < self.MISSED_BELOW and not holding:
                self._go(P.APPROACH)  # closed on nothing: open again and retry
            return np.array([*lead, self.GRASP_Z, CLOSE])
        if self.phase is P.LIFT:
            anchor = self._hold(tcp)
            if tcp[2] > self.CARRY_Z - 0.03:
                self._go(P.CARRY)
            return np.array([*anchor, self.CARRY_Z, CLOSE])
        if self.phase is P.CARRY:
            drop = self._drop_point(drawer)
            if np.linalg.norm(tcp[:2] - drop) < 0.01:
                self._go(P.LOWER)
            return np.array([*drop, self.CARRY_Z, CLOSE])
        if self.phase is P.LOWER:
            drop = self._drop_point(drawer)
            if tcp[2] < self.RELEASE_Z + 0.005:
                self._go(P.RELEASE)
            return np.array([*drop, self.RELEASE_Z, CLOSE])
        if self.phase is P.RELEASE:
            if self._phase_steps >= self.RELEASE_STEPS:
                self._go(P.RISE)
            return np.array([*tcp[:2], self.RELEASE_Z, OPEN])
        if self.phase is P.RISE:
            anchor = self._hold(tcp)
            if tcp[2] > self.CARRY_Z - 0.02:
                self._go(P.TO_HANDLE)
            return np.array([*anchor, self.CARRY_Z, OPEN])
        # Push the handle bar's front face with the closed fingers, whose pads reach PAD_HALF past the tcp.
        handle = lay.handle_closed + lay.drawer_axis * drawer
        start_x = handle[0] - self.PUSH_START
        if self.phase is P.TO_HANDLE:
            in_line = abs(tcp[0] - start_x) < 0.01 and abs(tcp[1] - handle[1]) < 0.01
            if in_line and tcp[2] < self.PUSH_Z + 0.01:
                self._go(P.PUSH)
            return np.array([start_x, handle[1], self.PUSH_Z if in_line else self.CARRY_Z, CLOSE])
        if self.phase is P.PUSH:
            if drawer < 0.002:
                self._go(P.BACK_OFF)
            # Aim a few mm past "closed" so the drawer is driven onto its stop.
            return np.array([lay.handle_closed[0] - self.PAD_HALF + 0.003, handle[1], self.PUSH_Z, CLOSE])
        return np.array([lay.handle_closed[0] - self.PUSH_START, handle[1], self.CARRY_Z, CLOSE])

    def _hold(self, tcp: np.ndarray) -> np.ndarray:
        """The xy where the current phase started, so lifting and rising go straight up."""
        if self._anchor is None:
            self._anchor = tcp[:2].copy()
        return self._anchor

    def _meeting_point(self, hand_xy, cube_xy, cube_vel_xy) -> np.ndarray:
        """Where a hand moving at full speed meets the cube if it keeps its velocity: the smallest
        t >= 0 with |cube + v t - hand| = speed * t, kept inside the cube's region."""
        offset = cube_xy - hand_xy
        a = cube_vel_xy @ cube_vel_xy - self.hand_speed**2
        b = 2.0 * offset @ cube_vel_xy
        c = offset @ offset
        disc = b * b - 4 * a * c
        t = 0.0 if disc < 0 else max(0.0, (-b - np.sqrt(disc)) / (2 * a))  # a < 0: one positive root
        return np.clip(cube_xy + cube_vel_xy * t, self.layout.region_low, self.layout.region_high)

    def _drop_point(self, drawer: float) -> np.ndarray:
        """Middle of the part of the drawer that sticks out of the cabinet."""
        lay = self.layout
        inner_front = lay.interior_closed_center[0] - lay.interior_half[0] + lay.drawer_axis[0] * drawer
        return np.array([(inner_front + lay.cabinet_front_x) / 2, lay.interior_closed_center[1]])


class WanderingOracle:
    """`InterceptOracle` after a wandering start: for the first d calls of an episode (d drawn from 0 ..
    `max_steps` by the episode's seed) the hand moves between random points of the action box, gripper open,
    then the oracle takes over. Meanwhile the target moves on its own, so the frames show it anywhere on its
    path with the arm anywhere relative to it: pretraining data for φ_motion, whose estimate must not be
    read off the arm's pose (in oracle episodes the arm is near the target only on the way to grasping it).
    Not demonstrations: the wandering actions go nowhere in particular."""

    WAYPOINT_EVERY = 20  # calls between the hand's random targets

    def __init__(self, env, max_steps: int):
        if max_steps < 0:
            raise ValueError(f"max_steps must be >= 0, got {max_steps}")
        self.oracle = InterceptOracle(env)
        self.max_steps = max_steps
        self.reset(seed=0)

    @property
    def phase(self) -> Phase:
        return self.oracle.phase

    def reset(self, seed: int | None = None) -> None:
        self.oracle.reset()
        self._rng = np.random.default_rng([0 if seed is None else seed, 1])
        self.wander_steps = int(self._rng.integers(0, self.max_steps + 1))
        self._calls, self._target = 0, None

    def act(self, obs: dict) -> np.ndarray:
        env = self.oracle.env
        if self._calls >= self.wander_steps:
            return self.oracle.act(obs)
        if self._calls % self.WAYPOINT_EVERY == 0:
            self._target = self._rng.uniform(env.ACTION_LOW[:3], env.ACTION_HIGH[:3])
        self._calls += 1
        return np.array([*self._target, OPEN], dtype=np.float32)


def run_episode(env, oracle: InterceptOracle | WanderingOracle, seed: int, on_step=None) -> dict:
    """Roll the oracle out for one episode; `on_step(obs, action)` sees every call's input pair."""
    obs, info = env.reset(seed=seed)
    oracle.reset(seed=seed)
    steps = 0
    while True:
        action = oracle.act(obs)
        if on_step is not None:
            on_step(obs, action)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            return dict(
                success=bool(info["is_success"]),
                steps=steps,
                sim_steps=info["sim_steps"],
                phase=oracle.phase.value,
            )


def main(argv: list[str] | None = None) -> None:
    """Success rate of the oracle over seeds 0..N-1 (no rendering)."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--task", default="easy", help="static | easy | hard")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--protocol", default="paused")
    parser.add_argument(
        "--latency-profile", default="orin", help="preset or 'full=..,macro=..,micro=..,queued=..'"
    )
    parser.add_argument(
        "--call-pattern",
        default="full,queued*15",
        help="declared per-call pattern for non_paused (default: full inference every 16 calls)",
    )
    parser.add_argument(
        "--episode-steps", type=int, default=None, help="budget in simulated steps (default: tier's)"
    )
    args = parser.parse_args(argv)
    env = InterceptEnv(
        task=args.task,
        pixels=False,
        protocol=args.protocol,
        latency_profile=args.latency_profile,
        call_pattern=args.call_pattern,
        episode_steps=args.episode_steps,
    )
    oracle = InterceptOracle(env)
    results = [run_episode(env, oracle, seed) for seed in range(args.episodes)]
    successes = [r for r in results if r["success"]]
    print(
        f"task={args.task} protocol={args.protocol} latency_profile={args.latency_profile} "
        f"call_pattern={args.call_pattern} "
        f"episode_steps={env.episode_steps}: success {len(successes)}/{len(results)} = "
        f"{len(successes) / len(results):.2f}, "
        "mean calls of successes "
        f"{np.mean([r['steps'] for r in successes]) if successes else float('nan'):.0f}"
    )


if __name__ == "__main__":
    main()
