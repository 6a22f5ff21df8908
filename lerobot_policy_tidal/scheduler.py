"""Dual-frequency inference scheduling (paper §III-A, Algorithm 1).

Which control step refreshes the cached intent (macro loop), which one re-samples an action chunk
(micro loop) and which one only pops a queued action, for the three schedules `tidal`, `open_loop`
and `replan`, and which actions of a new chunk are executed. Pure Python over two callables, so it
is testable without a network.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any, Callable

from gym_intercept.latency import format_call_pattern


class Schedule(str, Enum):
    TIDAL = "tidal"  # backbone every `intent_refresh_steps`, one-step chunk every N, execute N
    OPEN_LOOP = "open_loop"  # backbone + full integration every H, execute all H
    REPLAN = "replan"  # backbone + full integration every N, execute N


SCHEDULES = tuple(s.value for s in Schedule)


class CallKind(str, Enum):
    """What one control step costs; its value is the call kind of `gym_intercept.latency`'s profiles."""

    FULL = "full"  # backbone + multi-step integration (open_loop / replan inference)
    MACRO = "macro"  # backbone + the micro step that follows it (start of a TIDAL macro cycle)
    MICRO = "micro"  # action head only, on the cached intent
    QUEUED = "queued"  # pop a queued action, no network


@dataclass(frozen=True)
class StepPlan:
    refresh_intent: bool  # run the backbone and cache its intent
    resample: bool  # run the action head and replace the queue
    flow_steps: int  # head evaluations if `resample`
    execute: int  # how many actions of the new chunk are queued
    start: int = 0  # index of the first queued action: actions whose time passed while computing are skipped

    @property
    def kind(self) -> CallKind:
        if not self.resample:
            return CallKind.QUEUED
        if not self.refresh_intent:
            return CallKind.MICRO
        return CallKind.MACRO if self.flow_steps == 1 else CallKind.FULL


def plan_step(
    schedule: Schedule | str,
    step: int,
    *,
    chunk_size: int,
    n_action_steps: int,
    intent_refresh_steps: int,
    flow_steps: int,
    elapsed: Mapping[str, int] | None = None,
) -> StepPlan:
    """The plan for control step `step` (0-based, counted from `reset`).

    `elapsed` maps a call kind to the control steps that pass while such a call computes (d); a chunk
    from that call is then executed from its action d: `tidal` and `replan` execute actions d..d+N-1,
    `open_loop` the remaining H - d (so its cycle is H - d calls). None executes from action 0.
    """
    schedule = Schedule(schedule)
    elapsed = elapsed or {}
    if schedule is Schedule.OPEN_LOOP:
        skip = elapsed.get(CallKind.FULL.value if flow_steps > 1 else CallKind.MACRO.value, 0)
        boundary = step % (chunk_size - skip) == 0
        return StepPlan(boundary, boundary, flow_steps, chunk_size - skip, skip)
    resample = step % n_action_steps == 0
    refresh = resample if schedule is Schedule.REPLAN else step % intent_refresh_steps == 0
    plan = StepPlan(refresh, resample, flow_steps, n_action_steps)
    return StepPlan(refresh, resample, flow_steps, n_action_steps, elapsed.get(plan.kind.value, 0) if resample else 0)


def call_period(schedule: Schedule | str, *, chunk_size: int, n_action_steps: int, intent_refresh_steps: int,
                elapsed: Mapping[str, int] | None = None, flow_steps: int = 1) -> int:
    """Calls after which the plans repeat."""
    if Schedule(schedule) is Schedule.OPEN_LOOP:
        skip = (elapsed or {}).get(CallKind.FULL.value if flow_steps > 1 else CallKind.MACRO.value, 0)
        return chunk_size - skip
    if Schedule(schedule) is Schedule.REPLAN:
        return n_action_steps
    return math.lcm(n_action_steps, intent_refresh_steps)


def call_kinds(schedule: Schedule | str, **plan) -> tuple[str, ...]:
    """One period of call kinds: what a declared-latency env charges (see gym_intercept.latency)."""
    return tuple(plan_step(schedule, step, **plan).kind.value for step in range(call_period(schedule, **plan)))


def call_pattern(schedule: Schedule | str, **plan) -> str:
    """`call_kinds` as the env's `call_pattern` string, e.g. "macro,queued*3,micro,queued*3,..."."""
    return format_call_pattern(call_kinds(schedule, **plan))


@dataclass
class CallCounts:
    """Per-episode compute, for the cost table."""

    backbone_calls: int = 0
    head_evals: int = 0
    chunks: int = 0
    steps: int = 0


class InterleavedScheduler:
    """Runs Algorithm 1 over two callables.

    `encode(obs) -> intent` is the macro loop (backbone); `generate(intent, obs, flow_steps) -> (B, H, A)`
    is the micro loop (action head from fresh noise on the latest observation). `step(obs)` returns one
    `(B, A)` action per call, the way `select_action` must.
    """

    def __init__(
        self,
        encode: Callable[[Any], Any],
        generate: Callable[[Any, Any, int], Any],
        *,
        schedule: Schedule | str,
        chunk_size: int,
        n_action_steps: int,
        intent_refresh_steps: int,
        flow_steps: int,
        elapsed: Mapping[str, int] | None = None,
    ):
        self.encode = encode
        self.generate = generate
        self.schedule = Schedule(schedule)
        plan = dict(chunk_size=chunk_size, n_action_steps=n_action_steps, intent_refresh_steps=intent_refresh_steps,
                    flow_steps=flow_steps, elapsed=elapsed)
        # Plans repeat with this period; precomputing them keeps queued steps nearly free.
        self._plans = [plan_step(self.schedule, step, **plan) for step in range(call_period(self.schedule, **plan))]
        self.reset()

    def reset(self) -> None:
        self.intent = None
        self.queue: deque = deque()
        self.counts = CallCounts()

    def plan(self, step: int) -> StepPlan:
        return self._plans[step % len(self._plans)]

    def step(self, obs: Any) -> Any:
        plan = self.plan(self.counts.steps)
        if plan.refresh_intent or self.intent is None:
            self.intent = self.encode(obs)
            self.counts.backbone_calls += 1
        if plan.resample or not self.queue:
            chunk = self.generate(self.intent, obs, plan.flow_steps)  # (B, H, A)
            self.counts.head_evals += plan.flow_steps
            self.counts.chunks += 1
            # Execute the chunk's prefix (from its first action still in the future), discard the tail (Alg. 1 line 15).
            self.queue = deque(chunk[:, i] for i in range(plan.start, plan.start + plan.execute))
        self.counts.steps += 1
        return self.queue.popleft()
