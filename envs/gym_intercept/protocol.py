"""Paused and non-paused physics protocols (paper §IV-A "Computational Protocol", Tables I-II).

`paused`: the world waits for the policy; one `env.step` is one 20 ms control step.
`non_paused`: physics runs on while the policy computes. `env.step(a)` first runs `held` control
steps with the robot holding its previous command (the target keeps moving), then one step with `a`,
where held = round_half_up(latency_ms / 20).
`async_delay`: physics runs on, and the arm keeps executing queued actions while the next chunk computes
(asynchronous chunking, as in real-time chunking's and VLASH's evaluations). Every `env.step(a)` is one
control step; call i acts on the observation of d_i steps earlier, d_i its latency in steps, so the chunk a
call computes from the observation at step t is executed from step t + d_i on (a policy plays its earlier
chunk's actions in between, and starts the new chunk at action d_i). The first call of an episode has no chunk
to play meanwhile: the arm holds d_0 steps first. The env, not the policy, decides the delay. Where latency_ms
comes from (`latency_source`):

- `declared`: deterministic, from the policy's declared call pattern (`call_pattern`, see
  `chunk_timing`): call `i` (0-based since reset; one env.step == one `select_action` in
  lerobot-eval) has the kind full | macro | micro | queued at position i of the periodic pattern,
  and a latency profile maps kinds to ms (presets `orin`, `heavy`, `zero`, or a custom
  "full=93,macro=63,micro=19,queued=0"). E.g. `orin` + TIDAL's pattern holds 3, 0, 0, 0, 1, 0, 0, 0, 1, ...
- `measured`: wall-clock time from the end of the previous env.step (or reset) to the start of
  this one, minus the time this env spent in `render()` in between, times `latency_scale`. Works
  for any policy. In a vector env every sub-env measures its own gap, which then contains the whole
  batch's inference and the stepping of the other sub-envs (AsyncVectorEnv: the wait for the
  slowest; SyncVectorEnv: the others in turn), as on one shared computer; the first call of a run
  also pays one-off warm-up. Use `declared` for reported numbers.
- `replay`: the held steps of a log written by an earlier run (`held_log_path`), replayed exactly.

Under `async_delay` every call computes on an accelerator of its own (a call's delay is its kind's, whatever
else computes meanwhile: TIDAL's head calls go on while its backbone call computes). With `serial_calls`
(one accelerator, declared latency) computations run one at a time, in the order the calls start them: call
i starts computing at step i - c_i (c_i its kind's steps), waits while an earlier computation still runs,
and its chunk arrives that much later; the env hands it an observation as old as its chunk is when it
arrives, c_i plus the wait (`chunk_timing.CallPattern.serial_held`).

The env checks success and the time budget after every held step (it stops holding when the
episode ends), renders only the final state of a call, counts the budget in simulated control
steps (so `_max_episode_steps` policy calls is an upper bound), reports `info["held_steps"]` per
call and `info["held_log"]` (the episode's list) when the episode ends; with `held_log_path` each
finished episode is appended to that file as one JSON line {"seed", "task", "held", "end"}. Under
`async_delay` the log holds each call's delay d_i (call 0's is also its hold), `info["observation_delay"]` the
delay of the observation returned for the next call.
"""

import json
import math
import time
from pathlib import Path

from chunk_timing import CALL_PATTERNS, CONTROL, CallPattern, LatencyProfile

PROTOCOLS = ("paused", "non_paused", "async_delay")
LATENCY_SOURCES = ("declared", "measured", "replay")


class LatencyModel:
    """How many control steps pass while the policy computes call `call` of an episode."""

    def reset(self, seed: int | None) -> None:
        pass

    def held_steps(self, call: int) -> int:
        raise NotImplementedError

    def max_steps(self) -> int:
        """An upper bound of `held_steps` (how many past observations async_delay keeps)."""
        return 0

    def call_finished(self) -> None:
        """The env calls this when a step (or reset) returns, i.e. the policy starts computing."""

    def rendered(self, seconds: float) -> None:
        """Time the env spent rendering between calls (not policy compute)."""


class Paused(LatencyModel):
    """The paused protocol: no time passes while the policy computes."""

    def held_steps(self, call: int) -> int:
        return 0


class DeclaredLatency(LatencyModel):
    """Held steps from the policy's declared call pattern and a latency profile; `serial` (one accelerator):
    the delays of its calls' computations run one at a time (`CallPattern.serial_held`)."""

    def __init__(self, profile: LatencyProfile, call_pattern: CallPattern, serial: bool = False):
        self.profile, self.pattern = profile, call_pattern
        self._held = call_pattern.serial_held(profile) if serial else call_pattern.held(profile)

    def kind(self, call: int) -> str:
        return self.pattern.kind(call)

    def held_steps(self, call: int) -> int:
        return self._held.kind(call)

    def max_steps(self) -> int:
        return max(self._held.first + self._held.period)


class MeasuredLatency(LatencyModel):
    """Held steps from the wall-clock time between env steps, minus rendering, times a scale."""

    def __init__(self, scale: float = 1.0):
        if not (math.isfinite(scale) and scale >= 0):
            raise ValueError(f"latency_scale={scale} must be a finite number >= 0.")
        self.scale = scale
        self._since: float | None = None
        self._rendering = 0.0

    def call_finished(self) -> None:
        self._since = time.perf_counter()
        self._rendering = 0.0

    def rendered(self, seconds: float) -> None:
        self._rendering += seconds

    def held_steps(self, call: int) -> int:
        gap_s = max(0.0, time.perf_counter() - self._since - self._rendering)
        return CONTROL.steps_during(1000.0 * gap_s * self.scale)


class ReplayLatency(LatencyModel):
    """Replays a held-step log; episodes are matched by reset seed, unseeded ones in file order."""

    def __init__(self, path: str | Path):
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"replay_log_path={str(path)!r} does not exist; write one with held_log_path=."
            )
        self.path = path
        self._by_seed: dict[int, list[int]] = {}
        self._unseeded: list[list[int]] = []
        for line_no, line in enumerate(path.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
                held = [int(h) for h in record["held"]]
            except (ValueError, KeyError, TypeError) as e:
                raise ValueError(
                    f"{path}:{line_no} is not a held-step record {{'seed', 'held'}}: {e}"
                ) from None
            if record.get("seed") is None:
                self._unseeded.append(held)
            else:
                self._by_seed[int(record["seed"])] = held
        self._next_unseeded = 0
        self._max = max((max(h, default=0) for h in (*self._by_seed.values(), *self._unseeded)), default=0)
        self._episode: list[int] | None = None
        self._seed: int | None = None

    def max_steps(self) -> int:
        return self._max

    def reset(self, seed: int | None) -> None:
        # A missing record only fails once the episode is stepped: vector envs auto-reset finished
        # sub-envs without a seed, and those episodes are never played.
        self._seed = seed
        if seed is not None:
            self._episode = self._by_seed.get(seed)
        elif self._next_unseeded < len(self._unseeded):
            self._episode = self._unseeded[self._next_unseeded]
            self._next_unseeded += 1
        else:
            self._episode = None

    def held_steps(self, call: int) -> int:
        what = f"the episode with seed {self._seed}" if self._seed is not None else "an unseeded episode"
        if self._episode is None:
            raise RuntimeError(f"replay log {self.path} has no record for {what}.")
        if call >= len(self._episode):
            raise RuntimeError(
                f"replay log {self.path} has {len(self._episode)} calls for {what}, but this run makes more: "
                "the policy or env settings differ from the logged run."
            )
        return self._episode[call]


def make_latency_model(
    protocol: str,
    latency_source: str,
    *,
    latency_profile,
    call_pattern: str | None,
    latency_scale: float,
    replay_log_path: str | None,
    serial_calls: bool = False,
    require_call_pattern: bool = True,
) -> LatencyModel | None:
    """The protocol's latency model; with `require_call_pattern=False` only the settings are checked where the
    pattern is still missing (None is returned), so that a policy plugin may fill it in before the env is
    built."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"Unknown protocol={protocol!r}; choose one of {list(PROTOCOLS)}.")
    if latency_source not in LATENCY_SOURCES:
        raise ValueError(f"Unknown latency_source={latency_source!r}; choose one of {list(LATENCY_SOURCES)}.")
    # Settings are parsed even where the protocol ignores them, so a typo never passes silently.
    latency_profile = LatencyProfile.parse(latency_profile)
    if call_pattern is not None:
        call_pattern = CallPattern.parse(call_pattern)
    if latency_source == "replay" and replay_log_path is None:
        raise ValueError(
            "latency_source='replay' needs replay_log_path= (a log written with held_log_path=)."
        )
    if serial_calls and (protocol != "async_delay" or latency_source != "declared"):
        raise ValueError(
            f"serial_calls=true models one accelerator under protocol='async_delay' with latency_source="
            f"'declared'; this env has protocol={protocol!r}, latency_source={latency_source!r}. Under "
            "non_paused every call already holds the arm alone, and a replayed or measured latency has its "
            "delays already: leave serial_calls out."
        )
    if protocol == "paused":
        return Paused()
    if latency_source == "declared":
        if call_pattern is None:
            if not require_call_pattern:
                return None
            raise ValueError(
                f"call_pattern is required with protocol={protocol!r} and latency_source='declared': the env "
                "charges each call by what the evaluated policy computes in it. State the policy's pattern, "
                "e.g. "
                f"--env.call_pattern=tidal (registered: {', '.join(CALL_PATTERNS) or 'none'}; match the "
                "schedule "
                "the policy runs) or 'full,queued*15' for a policy that runs full inference every 16 calls. "
                "lerobot-eval "
                "fills in a TIDAL policy's own pattern (import lerobot_policy_tidal)."
            )
        return DeclaredLatency(latency_profile, call_pattern, serial=serial_calls)
    if latency_source == "measured":
        if protocol == "async_delay":
            raise ValueError(
                "protocol='async_delay' needs each call's delay before the call starts, which a measured "
                "latency only knows after it; use latency_source='declared' (or 'replay')."
            )
        return MeasuredLatency(latency_scale)
    return ReplayLatency(replay_log_path)


class HeldLog:
    """The held steps of each call of the current episode, optionally appended to a JSONL file."""

    def __init__(self, path: str | Path | None, task: str):
        self.path = Path(path) if path is not None else None
        self.task = task
        self.held: list[int] = []
        self._seed: int | None = None
        self._open = False

    def start(self, seed: int | None) -> None:
        self.flush("interrupted")  # the previous episode was cut short from outside (e.g. a TimeLimit)
        self.held, self._seed, self._open = [], seed, True

    def record(self, held: int) -> None:
        self.held.append(held)

    def flush(self, end: str) -> None:
        if self._open and self.path is not None and self.held:
            record = {"seed": self._seed, "task": self.task, "held": self.held, "end": end}
            with self.path.open(
                "a"
            ) as f:  # one short write per episode: appends from workers don't interleave
                f.write(json.dumps(record) + "\n")
        self._open = False
