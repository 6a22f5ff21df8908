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


CALL_KINDS = tuple(kind.value for kind in CallKind)


class LatencyProfile(Mapping):
    """Milliseconds per call kind, read-only: `profile["macro"]`, `profile.held("macro")`; `str(profile)` is
    the command-line form "full=93,macro=63,micro=19,queued=0"."""

    def __init__(self, ms: Mapping[str, float]):
        self._ms = {kind: float(ms[kind]) for kind in CALL_KINDS}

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
        missing, unknown = [k for k in CALL_KINDS if k not in profile], sorted(set(profile) - set(CALL_KINDS))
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
        return self._ms[CallKind(kind).value]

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
        f"kind ({', '.join(CALL_KINDS)}), e.g. 'full=93,macro=63,micro=19,queued=0'."
    )


LATENCY_PROFILES: dict[str, LatencyProfile] = {
    # The paper's Jetson-Orin figures; macro 63 = backbone + one flow step, consistent with TIDAL's
    # ~30 ms average over a 4-call cycle: (63 + 3 * 19) / 4 = 30.
    "orin": LatencyProfile({"full": 93.0, "macro": 63.0, "micro": 19.0, "queued": 0.0}),
    # A 200 ms backbone.
    "heavy": LatencyProfile({"full": 200.0, "macro": 170.0, "micro": 19.0, "queued": 0.0}),
    "zero": LatencyProfile({kind: 0.0 for kind in CALL_KINDS}),
}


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


def format_call_pattern(kinds: Sequence[str]) -> str:
    """The inverse of `parse_call_pattern`, with runs compressed: ("full", "queued", "queued") ->
    "full,queued*2"."""
    items: list[str] = []
    i = 0
    while i < len(kinds):
        j = i
        while j < len(kinds) and kinds[j] == kinds[i]:
            j += 1
        items.append(kinds[i] if j - i == 1 else f"{kinds[i]}*{j - i}")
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
