"""Dual-frequency inference scheduling (paper §III-A, Algorithm 1).

Which control step refreshes the cached intent (macro loop), which one re-samples an action chunk
(micro loop) and which one only pops a queued action, for the three schedules `tidal`, `open_loop`
and `replan`. Pure Python over two callables, so it is testable without a network.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import Any, Callable


class Schedule(str, Enum):
    TIDAL = "tidal"  # backbone every `intent_refresh_steps`, one-step chunk every N, execute N
    OPEN_LOOP = "open_loop"  # backbone + full integration every H, execute all H
    REPLAN = "replan"  # backbone + full integration every N, execute N


SCHEDULES = tuple(s.value for s in Schedule)


class CallKind(str, Enum):
    """What one control step costs; keys of a declared latency profile."""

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
) -> StepPlan:
    """The plan for control step `step` (0-based, counted from `reset`)."""
    schedule = Schedule(schedule)
    if schedule is Schedule.OPEN_LOOP:
        boundary = step % chunk_size == 0
        return StepPlan(boundary, boundary, flow_steps, chunk_size)
    resample = step % n_action_steps == 0
    if schedule is Schedule.REPLAN:
        return StepPlan(resample, resample, flow_steps, n_action_steps)
    return StepPlan(step % intent_refresh_steps == 0, resample, flow_steps, n_action_steps)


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
    ):
        self.encode = encode
        self.generate = generate
        self.schedule = Schedule(schedule)
        # Plans repeat with this period; precomputing them keeps queued steps nearly free.
        period = math.lcm(chunk_size, n_action_steps, intent_refresh_steps)
        self._plans = [
            plan_step(
                self.schedule,
                step,
                chunk_size=chunk_size,
                n_action_steps=n_action_steps,
                intent_refresh_steps=intent_refresh_steps,
                flow_steps=flow_steps,
            )
            for step in range(period)
        ]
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
            # Execute the chunk's prefix, discard the tail (Alg. 1 line 15).
            self.queue = deque(chunk[:, i] for i in range(plan.execute))
        self.counts.steps += 1
        return self.queue.popleft()
