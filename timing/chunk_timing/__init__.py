"""Timing of chunked robot policies, in one home that the interception env, the TIDAL policy and the
reproduction derive from: the control clock, the kinds of call a policy makes, latency profiles (ms per call
kind) and call patterns (which kind each call is), and the rule that turns a call's cost into the control
steps that pass while it computes. Pure Python: importing it needs neither MuJoCo nor torch.

Strings are for command lines: a profile or a pattern is parsed once where it enters (`LatencyProfile.parse`,
`CallPattern.parse`) and passed on as a value.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple


@dataclass(frozen=True)
class ControlClock:
    """A control loop's rate: one control step (one policy call, one env step) every `period_ms`."""

    fps: float

    def __post_init__(self):
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"A control rate must be a finite number of Hz > 0, got {self.fps}.")

    @property
    def period_ms(self) -> float:
        return 1000.0 / self.fps

    @property
    def dt(self) -> float:
        """The period in seconds."""
        return 1.0 / self.fps

    def steps_during(self, latency_ms: float) -> int:
        """Control steps that pass during `latency_ms`: round half up, so at 50 Hz 170 ms -> 9 and 50 ms ->
        3."""
        return int(math.floor(latency_ms / self.period_ms + 0.5))


# The interception benchmark's clock: its physics, its demonstrations and the policy's default deployment
# rate.
CONTROL = ControlClock(50.0)


class CallKind(str, Enum):
    """What one control call computes, and so what a latency profile charges it."""

    FULL = "full"  # backbone + multi-step integration (open_loop / replan inference)
    MACRO = "macro"  # backbone + one flow step (the start of a TIDAL macro cycle)
    MICRO = "micro"  # action head only, on a cached intent
    QUEUED = "queued"  # pop an action computed earlier, no network
    # A micro call that also starts the backbone in the background on its observation (asynchronous intent
    # refresh): charged as a micro call, its backbone as a macro call's that runs beside the later calls on
    # an accelerator of its own, or after its own call on one accelerator (`CallPattern.serial_held`).
    REFRESH = "refresh"


CALL_KINDS = tuple(kind.value for kind in CallKind)
PROFILE_KINDS = tuple(k for k in CALL_KINDS if k != CallKind.REFRESH)  # what a latency profile prices


class LatencyProfile(Mapping):
    """Milliseconds per call kind, read-only: `profile["macro"]`, `profile.held("macro")`; `str(profile)` is
    the command-line form "full=93,macro=63,micro=19,queued=0"."""

    def __init__(self, ms: Mapping[str, float]):
        self._ms = {kind: float(ms[kind]) for kind in PROFILE_KINDS}

    @classmethod
    def parse(cls, profile: str | Mapping[str, float], field: str = "latency_profile") -> LatencyProfile:
        """A preset name (`LATENCY_PROFILES`), a "full=93,macro=63,micro=19,queued=0" string, a mapping kind
        -> ms or a LatencyProfile; `field` names the setting in messages."""
        if isinstance(profile, LatencyProfile):
            return profile
        typed = profile if isinstance(profile, str) else ",".join(f"{k}={v}" for k, v in profile.items())
        if isinstance(profile, str) and profile in LATENCY_PROFILES:
            return LATENCY_PROFILES[profile]
        if isinstance(profile, str):
            try:
                profile = dict(item.split("=", 1) for item in profile.replace(" ", "").split(","))
            except ValueError:
                raise ValueError(_profile_help(field, typed, "each item must be kind=ms")) from None
        missing = [k for k in PROFILE_KINDS if k not in profile]
        unknown = sorted(set(profile) - set(PROFILE_KINDS))
        if missing or unknown:
            problem = "; ".join(
                part
                for part in (
                    f"missing {missing}" if missing else "",
                    f"unknown kinds {unknown}" if unknown else "",
                )
                if part
            )
            raise ValueError(_profile_help(field, typed, problem))
        parsed = {}
        for kind, ms in profile.items():
            try:
                parsed[str(kind)] = float(ms)
            except (TypeError, ValueError):
                raise ValueError(_profile_help(field, typed, f"{kind}={ms} is not a number of ms")) from None
        if any(not math.isfinite(ms) or ms < 0 for ms in parsed.values()):
            raise ValueError(f"{field}={typed!r}: every latency must be a finite number of ms >= 0.")
        return cls(parsed)

    def __getitem__(self, kind: str) -> float:
        kind = CallKind(kind)
        return self._ms[(CallKind.MICRO if kind == CallKind.REFRESH else kind).value]

    def __iter__(self) -> Iterator[str]:
        return iter(self._ms)

    def __len__(self) -> int:
        return len(self._ms)

    def __repr__(self) -> str:
        return f"LatencyProfile({self})"

    def __str__(self) -> str:
        return ",".join(f"{kind}={ms:g}" for kind, ms in self._ms.items())

    def held(self, kind: str, clock: ControlClock = CONTROL) -> int:
        """Control steps that pass while a call of `kind` computes."""
        return clock.steps_during(self[kind])

    def held_steps(self, clock: ControlClock = CONTROL) -> dict[str, int]:
        """`held` of every call kind."""
        return {kind: self.held(kind, clock) for kind in CALL_KINDS}


def _profile_help(field: str, typed: str, problem: str) -> str:
    return (
        f"Bad {field}={typed!r} ({problem}): give a preset ({', '.join(LATENCY_PROFILES)}) or ms for every "
        "call "
        f"kind ({', '.join(PROFILE_KINDS)}), e.g. 'full=93,macro=63,micro=19,queued=0'."
    )


LATENCY_PROFILES: dict[str, LatencyProfile] = {
    # The paper's Jetson-Orin figures; macro 63 = backbone + one flow step, consistent with TIDAL's
    # ~30 ms average over a 4-call cycle: (63 + 3 * 19) / 4 = 30.
    "orin": LatencyProfile({"full": 93.0, "macro": 63.0, "micro": 19.0, "queued": 0.0}),
    # A 200 ms backbone.
    "heavy": LatencyProfile({"full": 200.0, "macro": 170.0, "micro": 19.0, "queued": 0.0}),
    "zero": LatencyProfile({kind: 0.0 for kind in PROFILE_KINDS}),
}


SERIAL_PERIODS = 64  # periods `CallPattern.serial_held` simulates to find the settled delays
FIRST_CALLS = "|"  # "first|period": the calls an episode opens with, in place of the period's first ones
# Named call patterns; policy packages register theirs (lerobot_policy_tidal: tidal, open_loop, replan), as
# text or as a function that gives it, called when the name is first read.
CALL_PATTERNS: dict[str, str | Callable[[], str]] = {}


class CallPattern(NamedTuple):
    """Which kind each call of an episode is: `first` (the calls it opens with, in place of the period's first
    ones), then `period` repeated from where it stands. Unpacks as (first, period)."""

    first: tuple[str, ...]
    period: tuple[str, ...]

    @classmethod
    def parse(cls, pattern: str | CallPattern, field: str = "call_pattern") -> CallPattern:
        """A registered name or "kind[*count],..." (one period), optionally after an episode's first calls and
        "|": e.g. "full,queued*15", or "macro|micro,queued*3" for a policy whose first call runs the backbone
        and whose later ones run it in the background."""
        if isinstance(pattern, CallPattern):
            return pattern
        text = CALL_PATTERNS.get(pattern, pattern)
        if callable(text):
            text = CALL_PATTERNS[pattern] = text()
        first, bar, period = text.rpartition(FIRST_CALLS)
        kinds = _parse_kinds(pattern, period, field)
        return cls(_parse_kinds(pattern, first, field) if bar else (), kinds)

    def kind(self, call: int) -> str:
        """The kind of call `call` (0-based since reset)."""
        return self.first[call] if call < len(self.first) else self.period[call % len(self.period)]

    def calls_like(self, other: CallPattern) -> bool:
        """Whether both patterns give every call the same kind ("a,b" and "a,b,a,b" are one pattern)."""
        n = max(len(self.first), len(other.first)) + math.lcm(len(self.period), len(other.period))
        return all(self.kind(i) == other.kind(i) for i in range(n))

    def held(self, profile: LatencyProfile, clock: ControlClock = CONTROL) -> CallPattern:
        """The pattern's held control steps (ints in place of kinds): what each call costs under `profile`."""
        return CallPattern(
            tuple(profile.held(k, clock) for k in self.first),
            tuple(profile.held(k, clock) for k in self.period),
        )

    def serial_held(self, profile: LatencyProfile, clock: ControlClock = CONTROL) -> CallPattern:
        """`held` on one accelerator, as delays: the calls' computations run one at a time.

        Call i computes for c_i = `held` control steps and, with an accelerator to itself, would start at step
        i - c_i, on that step's observation, with its chunk due at step i. Here it starts once the accelerator
        is free (a computation runs to its end; computations wanting the same step run in call order), and
        its delay is c_i plus its wait: the age its chunk has on arrival. A `refresh` call's background
        backbone (a macro call's steps) wants the accelerator from the refresh call's step on, so it delays
        the calls that come while it runs, the one that adopts its intent included. The delays repeat once
        the first calls have passed; they are read off the middle of `SERIAL_PERIODS` simulated periods. A
        period whose computations take more steps than it has falls further behind every period and is
        refused.
        """
        held = self.held(profile, clock)
        background = profile.held(CallKind.MACRO, clock)
        period = len(held.period)
        busy = sum(held.period) + background * self.period.count(CallKind.REFRESH.value)
        if busy > period:
            raise ValueError(
                f"On one accelerator the call pattern {self} computes for {busy} control steps a period "
                f"under latency profile {profile}, longer than the period's {period} steps: it would fall "
                "further behind every period. Declare shorter calls or give each call an accelerator of its "
                "own."
            )
        calls = len(held.first) + SERIAL_PERIODS * period
        steps = [held.kind(i) for i in range(calls)]
        jobs = [(i - c, i, c) for i, c in enumerate(steps) if c > 0]  # (step it wants, call, steps)
        # the background backbone: a job of no call's own (its delay is the refresh call's, recorded above)
        jobs += [(i, None, background) for i in range(calls) if self.kind(i) == CallKind.REFRESH.value]
        delays, free = [0] * calls, -math.inf
        for start, call, length in sorted(jobs, key=lambda job: (job[0], job[1] is None, job[1] or 0)):
            free = max(start, free) + length
            if call is not None:
                delays[call] = int(free - start)
        settled = len(held.first) + (SERIAL_PERIODS // 2) * period
        repeated = tuple(delays[settled + (r - settled) % period] for r in range(period))  # by call % period
        first = settled
        while first > len(held.first) and delays[first - 1] == repeated[(first - 1) % period]:
            first -= 1
        return CallPattern(tuple(delays[:first]), repeated)

    def __str__(self) -> str:
        return (format_call_pattern(self.first) + FIRST_CALLS if self.first else "") + format_call_pattern(
            self.period
        )


def register_call_pattern(name: str, pattern: str | Callable[[], str]) -> None:
    """Name a call pattern; a function is called, and its pattern checked, when the name is first read."""
    if not callable(pattern):
        CallPattern.parse(pattern)
    CALL_PATTERNS[name] = pattern


def parse_call_pattern(pattern: str, field: str = "call_pattern") -> tuple[str, ...]:
    """One period of call kinds, without an episode's first calls: e.g. "full,queued*15"."""
    first, period = CallPattern.parse(pattern, field)
    if first:
        raise ValueError(
            f"Bad {field}={pattern!r}: this takes one period of call kinds, without "
            f"'{FIRST_CALLS}' and an episode's first calls."
        )
    return period


def _parse_kinds(pattern: str, text: str, field: str) -> tuple[str, ...]:
    kinds: list[str] = []
    for item in text.replace(" ", "").split(","):
        kind, _, count = item.partition("*")
        if kind not in CALL_KINDS or (count and not (count.isdigit() and int(count) >= 1)):
            registered = (
                ", ".join(CALL_PATTERNS)
                or "none yet: importing lerobot_policy_tidal registers tidal, open_loop, replan"
            )
            raise ValueError(
                f"Bad {field}={pattern!r} at {item!r}: give a registered pattern ({registered}) "
                f"or one period of call kinds ({', '.join(CALL_KINDS)}) as 'kind*count,...', e.g. "
                "'full,queued*15', "
                f"optionally after an episode's first calls and '{FIRST_CALLS}', e.g. "
                f"'macro{FIRST_CALLS}micro,queued*3'."
            )
        kinds += [kind] * (int(count) if count else 1)
    return tuple(kinds)


def format_call_pattern(kinds: Sequence[str | int]) -> str:
    """The inverse of `parse_call_pattern`, with runs compressed: ("full", "queued", "queued") ->
    "full,queued*2" (a pattern of held steps prints alike: "3,0*3")."""
    items: list[str] = []
    i = 0
    while i < len(kinds):
        j = i
        while j < len(kinds) and kinds[j] == kinds[i]:
            j += 1
        items.append(f"{kinds[i]}" if j - i == 1 else f"{kinds[i]}*{j - i}")
        i = j
    return ",".join(items)


def held_pattern(
    kinds: Sequence[str], profile: str | Mapping[str, float], clock: ControlClock = CONTROL
) -> list[int]:
    """Held control steps of each call of one period."""
    profile = LatencyProfile.parse(profile)
    return [profile.held(kind, clock) for kind in kinds]


def observation_steps(held: Sequence[int], calls: int) -> list[int]:
    """Simulated step at which calls 0..calls-1 observe, with the periodic `held` steps per call.

    Call i observes at S_i, holds held[i] steps with the previous command while it computes, then applies its
    action for one step: S_0 = 0, S_{i+1} = S_i + held[i] + 1.
    """
    steps = [0]
    for i in range(calls - 1):
        steps.append(steps[-1] + held[i % len(held)] + 1)
    return steps
