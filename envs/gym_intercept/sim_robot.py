"""The interception scene (paper §IV-A) as a LeRobot `Robot` on the wall clock, `--robot.type=intercept_sim`:
physics runs in its own thread at 50 Hz of real time whether or not the policy keeps up (the non-paused
protocol, for real), the arm holds its last command, the cell resets itself after success or the tier's time
budget (each outcome appended to a JSONL log), and `float_observations` chooses the floats it reports.
"""

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from chunk_timing import CONTROL
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected
from lerobot.utils.errors import DeviceNotConnectedError

from gym_intercept.lerobot_config import ACTION_NAMES, CAMERA, ENV_STATE_NAMES, check_image_size
from gym_intercept.tiers import get_tier

logger = logging.getLogger(__name__)

# lerobot-rollout's local inference (sync, rtc) builds `observation.state` from the float features named
# `*.pos` / `*.vel` (in this order, which is the dataset's AGENT_POS_NAMES order), its remote inference from
# every float feature; both build `observation.images.<key>` from each frame.
STATE_KEYS = (
    "tcp_x.pos",
    "tcp_y.pos",
    "tcp_z.pos",
    "gripper_opening.pos",
    "tcp_x.vel",
    "tcp_y.vel",
    "tcp_z.vel",
)
# Without a `.pos`/`.vel` suffix: local inference leaves them out of `observation.state`, remote inference
# does not.
CONTACT_KEY = "contact"
ENV_STATE_KEYS = ENV_STATE_NAMES
# The floats each `float_observations` choice reports, in this order.
FLOAT_OBSERVATIONS = {
    "state": STATE_KEYS,
    "state+contact": (*STATE_KEYS, CONTACT_KEY),
    "all": (*STATE_KEYS, CONTACT_KEY, *ENV_STATE_KEYS),
}
CAMERA_KEY = CAMERA  # the env's camera; rollout names it observation.images.workspace, as the collector does
# The tool-centre-point target and the gripper command, in the dataset's ACTION_NAMES order.
ACTION_KEYS = ("tcp_x.pos", "tcp_y.pos", "tcp_z.pos", "gripper.pos")

CONNECT_TIMEOUT_S = 120.0  # loading the model and the first EGL render on a busy machine


@RobotConfig.register_subclass("intercept_sim")
@dataclass
class InterceptSimConfig(RobotConfig):
    """`--robot.type=intercept_sim`: the benchmark as a wall-clock simulated robot."""

    task: str = "easy"  # tier: static | easy | hard
    image_size: int = 64  # side of the camera frame in px; must equal the policy's training images
    episode_steps: int | None = None  # time budget in 20 ms ticks; None = the tier's (300/400/400)
    seed: int = 0  # episode k (0-based since connect) starts from seed + k
    episode_log_path: str | None = None  # append one JSON line per episode here
    # Add each command's arrival (s since the episode's reset) to its episode's record as `command_times_s`.
    log_command_times: bool = False
    # Hold the first episode at its reset state until the first command: lerobot-rollout connects the
    # robot before it builds and warms up the policy.
    wait_for_first_command: bool = True
    # The floats get_observation() reports: "state" (the 7 of STATE_KEYS), "state+contact" or "all" (also the
    # cube and drawer state). LeRobot's remote rollout packs every reported float into observation.state: use
    # "state".
    float_observations: str = "all"

    def __post_init__(self):
        super().__post_init__()
        get_tier(self.task)
        if self.float_observations not in FLOAT_OBSERVATIONS:
            raise ValueError(
                f"InterceptSimConfig.float_observations={self.float_observations!r} is not one of "
                f"{sorted(FLOAT_OBSERVATIONS)}; pass --robot.float_observations=state for lerobot-rollout "
                "--inference.type=remote (it packs every reported float into observation.state), or 'all'."
            )
        check_image_size("image_size", self.image_size)
        if self.episode_steps is not None and self.episode_steps < 1:
            raise ValueError(
                f"episode_steps={self.episode_steps} must be >= 1 (ticks of {CONTROL.period_ms:g} ms), "
                "or None."
            )


class InterceptSim(Robot):
    """A simulated Franka cell whose physics, once the first command has arrived, never waits for the policy.

    `get_observation()` returns the latest tick's camera frame and the floats `float_observations` chooses
    (state, contact, cube/drawer state); `send_action()` replaces the command that every following tick
    applies (the first one also starts the first episode, with `wait_for_first_command`), and `hold()` keeps
    it (LeRobot's command hold: nothing to do). Each episode record in
    `episode_log_path` is {"episode", "seed", "tier", "success", "end" (success | budget | interrupted),
    "duration_s" (wall clock from the reset to the end of the last tick), "sim_steps", "commands"
    (send_action calls), "ticks_missed" (20 ms slots in which the thread was too late to step, so the
    world fell behind the wall clock)}: sim_steps + ticks_missed slots take duration_s, give or take two.
    With `log_command_times`, also "command_times_s": each command's arrival, in s since the reset.
    """

    config_class = InterceptSimConfig
    name = "intercept_sim"
    # LeRobot's hold(): the physics thread keeps applying the last command, so holding needs no action.
    supports_command_hold = True

    def __init__(self, config: InterceptSimConfig):
        super().__init__(config)
        self.config = config
        self.tier = get_tier(config.task)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._command: np.ndarray | None = None  # None: hold still at home, gripper open
        self._commands = 0  # send_action calls in the current episode
        self._command_times: list[float] = []  # perf_counter of each, with log_command_times
        self._latest: dict[str, np.ndarray] | None = None  # the env observation of the latest tick
        self._action_low = self._action_high = None

    # -- features -------------------------------------------------------------------------------

    @property
    def observation_features(self) -> dict:
        return {
            **dict.fromkeys(FLOAT_OBSERVATIONS[self.config.float_observations], float),
            CAMERA_KEY: (self.config.image_size, self.config.image_size, 3),
        }

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(ACTION_KEYS, float)

    # -- connection -----------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        from gym_intercept.env import InterceptEnv

        self._action_low, self._action_high = InterceptEnv.ACTION_LOW, InterceptEnv.ACTION_HIGH
        self._stop.clear()
        self._ready.clear()
        self._error = None
        self._thread = threading.Thread(target=self._run, name="intercept_sim-physics", daemon=True)
        self._thread.start()
        if not self._ready.wait(CONNECT_TIMEOUT_S) or self._error is not None:
            self._stop.set()
            self._thread.join(timeout=10)
            raise RuntimeError("intercept_sim: the physics thread did not start") from self._error
        logger.info(
            "%s connected: tier %s, %d px camera, %g Hz physics",
            self.name,
            self.tier.name,
            self.config.image_size,
            CONTROL.fps,
        )

    @check_if_not_connected
    def disconnect(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    # -- I/O ------------------------------------------------------------------------------------

    def get_observation(self) -> dict:
        self._check_running()
        with self._lock:
            obs = self._latest
        floats = {
            **{key: float(v) for key, v in zip(STATE_KEYS, obs["agent_pos"], strict=True)},
            CONTACT_KEY: float(obs["contact"][0]),
            **{key: float(v) for key, v in zip(ENV_STATE_KEYS, obs["environment_state"], strict=True)},
        }
        return {
            **{key: floats[key] for key in FLOAT_OBSERVATIONS[self.config.float_observations]},
            CAMERA_KEY: obs["pixels"][CAMERA],
        }

    def hold(self) -> None:
        """Keep the current command: every tick already applies the last one (home, before the first)."""

    def send_action(self, action: dict) -> dict:
        self._check_running()
        if set(action) != set(ACTION_KEYS):
            missing, unexpected = (
                sorted(set(ACTION_KEYS) - set(action)),
                sorted(set(action) - set(ACTION_KEYS)),
            )
            raise ValueError(
                f"intercept_sim takes the action keys {list(ACTION_KEYS)} (tcp target in m, gripper -1 open "
                f"... +1 closed); got {sorted(action)}: missing {missing}, unexpected {unexpected}. A policy "
                f"for this robot must output a 4-d action in the order {list(ACTION_NAMES)}."
            )
        command = np.array([float(action[key]) for key in ACTION_KEYS])
        if not np.isfinite(command).all():
            raise ValueError(
                f"intercept_sim got a non-finite action {dict(zip(ACTION_KEYS, command.tolist()))}."
            )
        command = np.clip(command, self._action_low, self._action_high)
        with self._lock:
            self._command = command
            self._commands += 1
            if self.config.log_command_times:
                self._command_times.append(time.perf_counter())
        return dict(zip(ACTION_KEYS, command.tolist()))

    def _check_running(self) -> None:
        if self._error is not None:
            raise RuntimeError("intercept_sim: the physics thread failed") from self._error
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected. Run `.connect()` first.")

    # -- the physics thread ---------------------------------------------------------------------

    def _run(self) -> None:
        from gym_intercept.env import InterceptEnv
        from gym_intercept.scene import CONTROL_DT

        env = episode = None
        try:
            # Created in this thread, so that the env's lazily made renderer (an EGL context) lives here.
            env = InterceptEnv(
                task=self.tier.name,
                image_size=self.config.image_size,
                render_mode=None,
                episode_steps=self.config.episode_steps,
            )
            home = np.array([*env.layout.hand_home, -1.0])
            episode = self._start_episode(env, index=0)
            self._ready.set()
            if self.config.wait_for_first_command:
                while self._command is None and not self._stop.wait(0.001):
                    pass
                episode["start"] = time.perf_counter()
            next_tick = episode["start"] + CONTROL_DT  # each episode's clock starts once the cell has reset
            while not self._stop.wait(max(0.0, next_tick - time.perf_counter())):
                with self._lock:
                    command = home if self._command is None else self._command
                obs, _, terminated, truncated, info = env.step(command)
                with self._lock:
                    self._latest = obs
                episode["sim_steps"] = info["sim_steps"]
                next_tick += CONTROL_DT
                late = time.perf_counter() - next_tick
                if late >= CONTROL_DT:  # whole slots passed without a step: skip them rather than rush
                    skipped = int(late / CONTROL_DT)
                    next_tick += skipped * CONTROL_DT
                    episode["ticks_missed"] += skipped
                if terminated or truncated:
                    record = self._outcome(
                        episode, success=terminated, end="success" if terminated else "budget"
                    )
                    episode = self._start_episode(env, index=episode["episode"] + 1)
                    self._log(record)  # once logged, an episode's successor is already running
                    next_tick = episode["start"] + CONTROL_DT
        except BaseException as error:
            self._error = error
            logger.exception("intercept_sim: the physics thread failed")
        finally:
            self._ready.set()
            if episode is not None and episode["sim_steps"] > 0:
                self._log(self._outcome(episode, success=False, end="interrupted"))
            if env is not None:
                env.close()

    def _start_episode(self, env, index: int) -> dict:
        seed = self.config.seed + index
        obs, _ = env.reset(seed=seed)
        with self._lock:
            self._latest = obs
            self._command = None  # the cell puts the arm back home; it holds there until a command arrives
            self._commands = 0
            self._command_times = []
        return {
            "episode": index,
            "seed": seed,
            "start": time.perf_counter(),
            "sim_steps": 0,
            "ticks_missed": 0,
        }

    def _outcome(self, episode: dict, *, success: bool, end: str) -> dict:
        with self._lock:
            commands, times = self._commands, self._command_times
        extra = {}
        if self.config.log_command_times:
            extra["command_times_s"] = [round(t - episode["start"], 4) for t in times]
        return {
            "episode": episode["episode"],
            "seed": episode["seed"],
            "tier": self.tier.name,
            "success": bool(success),
            "end": end,
            "duration_s": round(time.perf_counter() - episode["start"], 4),
            "sim_steps": int(episode["sim_steps"]),
            "commands": commands,
            "ticks_missed": episode["ticks_missed"],
            **extra,
        }

    def _log(self, record: dict) -> None:
        logger.info(
            "intercept_sim episode %d (%s, seed %d): %s after %d ticks in %.2f s, %d commands, %d ticks "
            "missed",
            record["episode"],
            record["tier"],
            record["seed"],
            record["end"],
            record["sim_steps"],
            record["duration_s"],
            record["commands"],
            record["ticks_missed"],
        )
        if self.config.episode_log_path is not None:
            path = Path(self.config.episode_log_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            with path.open("a") as f:  # one short write per episode
                f.write(json.dumps(record) + "\n")
