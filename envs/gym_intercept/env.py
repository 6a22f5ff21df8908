"""The dynamic-interception env of the paper's §IV benchmark: intercept and grasp a moving cube, put
it into a drawer and close the drawer, under paused or non-paused physics (`protocol.py`).
"""

from __future__ import annotations

import time
from collections import deque

import gymnasium as gym
import mujoco
import numpy as np
from chunk_timing import CONTROL
from gymnasium import spaces

from gym_intercept.lerobot_config import (
    ACTION_NAMES,
    AGENT_POS_NAMES,
    CAMERA,
    ENV_STATE_NAMES,
    check_image_size,
)
from gym_intercept.protocol import HeldLog, make_latency_model
from gym_intercept.scene import CONTROL_DT, N_SUBSTEPS, Scene
from gym_intercept.tiers import get_tier


class InterceptEnv(gym.Env):
    """
    ## Description
    A Franka Panda (drawn with gymnasium_robotics' meshes, end effector driven through a mocap
    weld) stands at a table with a 5 cm red cube and a cabinet on its right (-y) whose drawer is
    pulled out 15 cm. The cube slides on the table at a constant speed in one of the four cardinal
    directions and makes a random 90-degree turn whenever it would leave its region
    (x in [0.36, 0.60] m, y in [-0.10, 0.20] m; the `hard` tier also turns at random inside it).
    It is driven until it is grasped (both finger pads touch it) or lifted more than 1 cm, and is
    purely physical afterwards. The robot must catch it, put it into the drawer and close the
    drawer: the paper's Dynamic Interception task (§IV-A).

    ## Action Space
    `Box(4,)`, float32, absolute targets in the world frame (origin at the robot base, x away
    from the robot, y to its left, z up, metres):

    | idx | action                                        | min   | max  |
    |-----|-----------------------------------------------|-------|------|
    | 0   | tool-centre-point target x                    | 0.15  | 0.75 |
    | 1   | tool-centre-point target y                    | -0.45 | 0.35 |
    | 2   | tool-centre-point target z                    | 0.035 | 0.35 |
    | 3   | gripper: -1 fully open ... +1 fully closed    | -1    | 1    |

    The hand moves towards the target at most `HAND_SPEED` (0.5 m/s), linearly interpolated over the
    10 physics substeps. Out-of-range values are clipped and the calls that needed clipping are
    counted in `info["clipped_actions"]`; a non-finite action raises ValueError.

    ## Observation Space
    `Dict`:
    - `pixels`: `Dict` of one camera, `workspace`: uint8 `(image_size, image_size, 3)` (oblique, above the
      far side of the table, framing the cube's region and the drawer); absent when `pixels=False`.
      LeRobot names it `observation.images.workspace`, as do the collector and the simulated robot.
    - `agent_pos`: float32 `(7,)`: tool-centre-point position x, y, z (m); gripper opening (m, 0 to
      0.08, the distance between the pads); tool-centre-point velocity x, y, z (m/s).
    - `contact`: float32 `(1,)`: 1 while both finger pads touch the cube, else 0.
    - `environment_state`: float32 `(7,)`, privileged: cube position x, y, z (m); cube velocity
      x, y, z (m/s); drawer opening (m, 0 closed, 0.15 at the start).

    ## Rewards and success
    Sparse: 1 on the step that reaches success, else 0. Success: the cube's centre is inside the
    drawer, the drawer is closed (opening < 1 cm) and no finger pad touches the cube. `info`
    carries the stage flags `grasped`, `in_drawer`, `drawer_closed`, `is_success`, and
    `held_steps`, `sim_steps`, `clipped_actions` (see `protocol.py` for the first two).

    ## Starting State
    Arm at its `home` keyframe (hand 25 cm above the table at x=0.40, gripper open), drawer out
    15 cm, cube at a uniform position in its region; heading uniform over the tier's start
    directions, speed uniform in the tier's range (`static`: at rest, never driven).

    ## Episode End
    Terminates on success. Truncates when `episode_steps` simulated control steps have passed
    (held steps included), so under `non_paused` an episode makes fewer policy calls.

    ## Arguments
    `gym.make("gym_intercept/Easy-v0", **kwargs)` (also `Static-v0`, `Hard-v0`):

    | kwarg | default | meaning |
    |---|---|---|
    | `task` | set by the id | `static`, `easy` or `hard` (see `tiers.py`) |
    | `image_size` | 64 | side of `pixels` in px (16 to 512) |
    | `pixels` | True | False drops `pixels` and never creates a renderer |
    | `render_size` | None | side of `render()` frames; None = `image_size` |
    | `episode_steps` | tier's | time budget in control steps |
    | `protocol` | `paused` | `paused`, `non_paused` or `async_delay` |
    | `latency_source` | `declared` | `declared`, `measured` or `replay` |
    | `latency_profile` | `orin` | `orin`, `heavy`, `zero` or "full=..,macro=..,micro=..,queued=.." |
    | `call_pattern` | None | the policy's pattern: a name (`tidal`) or "full,queued*15"; for `declared` |
    | `latency_scale` | 1.0 | multiplies measured latency |
    | `serial_calls` | False | `async_delay` on one accelerator: computations one at a time (protocol.py) |
    | `held_log_path` | None | append each episode's held steps (JSONL) |
    | `replay_log_path` | None | the log `replay` reads |

    ## Version History
    - v0: initial release; `pixels` became a dict of named cameras with LeRobot 0.7.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL.fps}

    HAND_SPEED = 0.5  # m/s, the mocap's speed limit
    ACTION_LOW = np.array([0.15, -0.45, 0.035, -1.0])
    ACTION_HIGH = np.array([0.75, 0.35, 0.35, 1.0])
    LIFTED_ABOVE = 0.01  # m above the resting height that releases the cube from its drive

    def __init__(
        self,
        task: str = "easy",
        image_size: int = 64,
        pixels: bool = True,
        render_mode: str | None = "rgb_array",
        render_size: int | None = None,
        episode_steps: int | None = None,
        protocol: str = "paused",
        latency_source: str = "declared",
        latency_profile="orin",
        call_pattern: str | None = None,
        latency_scale: float = 1.0,
        serial_calls: bool = False,
        held_log_path: str | None = None,
        replay_log_path: str | None = None,
    ):
        self.tier = get_tier(task)
        check_image_size("image_size", image_size)
        check_image_size("render_size", render_size)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is not supported; use 'rgb_array'.")
        self.episode_steps = self.tier.episode_steps if episode_steps is None else int(episode_steps)
        if self.episode_steps < 1:
            raise ValueError(f"episode_steps={episode_steps} must be >= 1.")
        self.latency = make_latency_model(
            protocol,
            latency_source,
            latency_profile=latency_profile,
            call_pattern=call_pattern,
            latency_scale=latency_scale,
            replay_log_path=replay_log_path,
            serial_calls=serial_calls,
        )
        self.protocol = protocol
        self.image_size = image_size
        self.render_size = image_size if render_size is None else render_size
        self.use_pixels = pixels
        self.render_mode = render_mode

        # lerobot-eval reads both (an AttributeError would kill an AsyncVectorEnv worker).
        self.task = self.tier.name
        self.task_description = self.tier.description
        self._max_episode_steps = self.episode_steps

        self.scene = Scene()
        self.layout = self.scene.layout
        self._renderers: dict[int, mujoco.Renderer] = {}  # created on first render: a GL context made
        # here would be inherited by forked vector-env workers and hang them.
        self._held_log = HeldLog(held_log_path, self.tier.name)

        self.action_space = spaces.Box(
            self.ACTION_LOW.astype(np.float32), self.ACTION_HIGH.astype(np.float32)
        )
        obs_spaces = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (len(AGENT_POS_NAMES),), np.float32),
            "contact": spaces.Box(0.0, 1.0, (1,), np.float32),
            "environment_state": spaces.Box(-np.inf, np.inf, (len(ENV_STATE_NAMES),), np.float32),
        }
        if pixels:
            obs_spaces["pixels"] = spaces.Dict(
                {CAMERA: spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)}
            )
        self.observation_space = spaces.Dict(obs_spaces)

        self._frame: tuple[int, np.ndarray] | None = None  # (sim step, pixels) of the latest image
        # async_delay: the observations of the last steps, (sim step, observation), for calls that act on old
        # ones.
        self._history: deque = deque(maxlen=self.latency.max_steps() + 2)
        self._reset_counters()

    # -- gymnasium API --------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        low, high = self.layout.region_low, self.layout.region_high
        start_xy = rng.uniform(low, high)
        self._heading = np.array(self.tier.start_directions[rng.integers(len(self.tier.start_directions))])
        self._speed = float(rng.uniform(*self.tier.speed_range))
        self.scene.reset(start_xy)
        self._driven = self._speed > 0.0
        self.scene.set_target_gravity(not self._driven)
        if self._driven:  # so that the first observation already shows the cube's velocity
            self.scene.drive_target(self._heading * self._speed)
            mujoco.mj_forward(self.scene.model, self.scene.data)
        self._reset_counters()
        self._held_log.start(seed)
        self.latency.reset(seed)
        obs, info = self._observation(), self._info(held=0)
        if self.protocol == "async_delay":
            self._history.append((0, obs))
        self.latency.call_finished()
        return obs, info

    def step(self, action):
        action = self._checked(action)
        call = self._calls
        delay = self.latency.held_steps(call)
        # paused: no hold; non_paused: every call holds while it computes; async_delay: only the first call,
        # which has no earlier chunk to play meanwhile (later calls act on an observation `delay` steps old
        # instead).
        hold = 0 if self.protocol == "async_delay" and call > 0 else delay
        held = 0
        for _ in range(hold):
            if self._episode_over():
                break
            self._control_step(self._last_action)
            held += 1
        if not self._episode_over():
            self._control_step(action)
        self._last_action = action
        self._calls += 1
        self._held_log.record(delay if self.protocol == "async_delay" else held)

        success = self._stages["is_success"]
        terminated = success
        truncated = not success and self._sim_steps >= self.episode_steps
        if self.protocol == "async_delay":
            staleness = 0 if terminated or truncated else self.latency.held_steps(self._calls)
            obs, info = self._delayed_observation(staleness), self._info(held)
            info["observation_delay"] = staleness
        else:
            obs, info = self._observation(), self._info(held)
        if terminated or truncated:
            info["held_log"] = list(self._held_log.held)
            self._held_log.flush("terminated" if terminated else "truncated")
        self.latency.call_finished()
        return obs, float(success), terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            return None
        start = time.perf_counter()
        if (
            self.render_size == self.image_size
            and self._frame is not None
            and self._frame[0] == self._sim_steps
        ):
            frame = self._frame[1].copy()
        else:
            frame = self._render_camera(self.render_size)
        self.latency.rendered(time.perf_counter() - start)
        return frame

    def close(self):
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        self._held_log.flush("interrupted")

    # -- simulation -----------------------------------------------------------------------------

    def _reset_counters(self) -> None:
        self._calls = 0  # policy calls (env.step) since reset
        self._sim_steps = 0  # simulated control steps since reset, held ones included
        self._clipped = 0
        self._last_action = np.array([*self.layout.hand_home, -1.0])  # hold still, gripper open
        self._stages = dict(grasped=False, in_drawer=False, drawer_closed=False, is_success=False)
        self._frame = None
        self._history.clear()

    def _checked(self, action) -> np.ndarray:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (len(ACTION_NAMES),):
            raise ValueError(
                f"action has shape {action.shape}; expected (4,) = tcp x, y, z (m) and gripper [-1, 1]."
            )
        if not np.isfinite(action).all():
            raise ValueError(
                f"action {action.tolist()} contains NaN or inf; the policy produced a non-finite action."
            )
        clipped = np.clip(action, self.ACTION_LOW, self.ACTION_HIGH)
        if not np.array_equal(clipped, action):
            self._clipped += 1
        return clipped

    def _episode_over(self) -> bool:
        return self._stages["is_success"] or self._sim_steps >= self.episode_steps

    def _control_step(self, action: np.ndarray) -> None:
        scene, m, d = self.scene, self.scene.model, self.scene.data
        start = scene.hand_target.copy()
        move = action[:3] - start
        distance = np.linalg.norm(move)
        max_move = self.HAND_SPEED * CONTROL_DT
        if distance > max_move:
            move *= max_move / distance
        scene.set_gripper(action[3])
        if self._driven:
            self._steer_target()
        for k in range(1, N_SUBSTEPS + 1):
            scene.hand_target = start + move * (k / N_SUBSTEPS)
            mujoco.mj_step(m, d)
        self._sim_steps += 1
        self._update_stages()
        if self.protocol == "async_delay":
            self._history.append((self._sim_steps, self._observation()))

    def _delayed_observation(self, delay: int) -> dict:
        """The observation of `delay` control steps ago (async_delay), or the oldest kept if the episode is
        younger."""
        wanted = self._sim_steps - delay
        for step, obs in reversed(self._history):
            if step <= wanted:
                return obs
        return self._history[0][1]

    def _steer_target(self) -> None:
        """Random 90-degree turns inside the region (`turn_rate`) and whenever the next control
        step would leave it; then drive the cube at its speed for one control step."""
        position = self.scene.target_pos[:2]
        if self.tier.turn_rate > 0 and self.np_random.random() < self.tier.turn_rate * CONTROL_DT:
            self._turn(position)
        if not self._inside(position + self._heading * self._speed * CONTROL_DT):
            self._turn(position)
        self.scene.drive_target(self._heading * self._speed)

    def _turn(self, position: np.ndarray) -> None:
        left, right = (
            np.array([-self._heading[1], self._heading[0]]),
            np.array([self._heading[1], -self._heading[0]]),
        )
        step = self._speed * CONTROL_DT
        options = [h for h in (left, right) if self._inside(position + h * step)]
        # In a corner both turns can lead out; then the only way back in is to reverse.
        self._heading = options[self.np_random.integers(len(options))] if options else -self._heading

    def _inside(self, xy: np.ndarray) -> bool:
        return bool(((xy >= self.layout.region_low) & (xy <= self.layout.region_high)).all())

    def _update_stages(self) -> None:
        scene = self.scene
        left, right = scene.pad_contacts()
        grasped = left and right
        if self._driven and (grasped or scene.target_pos[2] > self.layout.target_rest_z + self.LIFTED_ABOVE):
            self._driven = False
            scene.set_target_gravity(True)
        in_drawer, closed = scene.target_in_drawer(), scene.drawer_closed
        self._stages = dict(
            grasped=grasped,
            in_drawer=in_drawer,
            drawer_closed=closed,
            is_success=in_drawer and closed and not (left or right),
        )

    # -- observations ---------------------------------------------------------------------------

    def _observation(self) -> dict[str, np.ndarray]:
        scene = self.scene
        obs = {
            "agent_pos": np.array([*scene.tcp_pos, scene.gripper_opening, *scene.tcp_vel], dtype=np.float32),
            "contact": np.array([float(self._stages["grasped"])], dtype=np.float32),
            "environment_state": np.array(
                [*scene.target_pos, *scene.target_vel, scene.drawer_opening], dtype=np.float32
            ),
        }
        if self.use_pixels:
            pixels = self._render_camera(self.image_size)
            self._frame = (self._sim_steps, pixels)
            obs["pixels"] = {CAMERA: pixels}
        return obs

    def _info(self, held: int) -> dict:
        return dict(
            self._stages,
            held_steps=held,
            sim_steps=self._sim_steps,
            clipped_actions=self._clipped,
            target_driven=self._driven,
        )

    def _render_camera(self, size: int) -> np.ndarray:
        renderer = self._renderers.get(size)
        if renderer is None:
            vis = self.scene.model.vis.global_
            vis.offwidth, vis.offheight = max(vis.offwidth, size), max(vis.offheight, size)
            renderer = self._renderers[size] = mujoco.Renderer(self.scene.model, size, size)
        renderer.update_scene(self.scene.data, camera=CAMERA)
        return renderer.render()
