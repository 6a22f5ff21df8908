import pytest
import torch

from lerobot_policy_tidal.inference_schedule import CallKind, InferenceLoop, plan_step

H, N = 16, 4


class Recorder:
    """encode/generate stand-ins that log which control step called them and tag chunks with it."""

    def __init__(self):
        self.step = 0
        self.encodes, self.generates = [], []

    def encode(self, obs):
        self.encodes.append(self.step)
        return {"intent_step": self.step}

    def generate(self, intent, obs, flow_steps):
        self.generates.append((self.step, intent["intent_step"], flow_steps))
        # action value = 1000 * chunk creation step + index in chunk
        return (1000.0 * self.step + torch.arange(H, dtype=torch.float32)).view(1, H, 1)


def run(schedule, flow_steps, refresh=H, steps=48):
    rec = Recorder()
    sched = InferenceLoop(
        rec.encode,
        rec.generate,
        schedule=schedule,
        chunk_size=H,
        n_action_steps=N,
        intent_refresh_steps=refresh,
        flow_steps=flow_steps,
    )
    actions = []
    for t in range(steps):
        rec.step = t
        actions.append(sched.step(None).item())
    return rec, sched, actions


def test_tidal_pattern():
    rec, sched, actions = run("tidal", flow_steps=1)
    assert rec.encodes == [0, 16, 32]
    assert [g[0] for g in rec.generates] == list(range(0, 48, 4))
    assert all(g[2] == 1 for g in rec.generates)
    # each micro step uses the intent cached at the start of its macro cycle
    assert [g[1] for g in rec.generates] == [16 * (t // 16) for t in range(0, 48, 4)]
    assert sched.counts.backbone_calls == 3 and sched.counts.head_evals == 12 and sched.counts.chunks == 12
    # executed action at t is element t % N of the chunk made at the last micro boundary
    assert actions == [1000.0 * (t - t % 4) + t % 4 for t in range(48)]


def test_open_loop_pattern():
    rec, sched, actions = run("open_loop", flow_steps=4)
    assert rec.encodes == [0, 16, 32]
    assert [g[0] for g in rec.generates] == [0, 16, 32]
    assert sched.counts.head_evals == 12 and sched.counts.chunks == 3
    assert actions == [1000.0 * (t - t % 16) + t % 16 for t in range(48)]


def test_replan_pattern():
    rec, sched, actions = run("replan", flow_steps=4)
    assert rec.encodes == list(range(0, 48, 4))
    assert [g[:2] for g in rec.generates] == [(t, t) for t in range(0, 48, 4)]
    assert sched.counts.backbone_calls == 12 and sched.counts.head_evals == 48
    assert actions == [1000.0 * (t - t % 4) + t % 4 for t in range(48)]


def test_intent_lifespan_beyond_chunk():
    rec, sched, _ = run("tidal", flow_steps=1, refresh=48, steps=96)
    assert rec.encodes == [0, 48]
    assert sched.counts.head_evals == 24


def test_reset_clears_cache_queue_and_counts():
    rec, sched, _ = run("tidal", flow_steps=1, steps=6)
    sched.reset()
    assert sched.intent is None and len(sched.queue) == 0 and sched.counts.steps == 0
    rec.step = 100
    sched.step(None)
    assert rec.encodes[-1] == 100 and sched.counts.backbone_calls == 1


@pytest.mark.parametrize(
    "schedule, kinds",
    [
        ("tidal", {0: CallKind.MACRO, 4: CallKind.MICRO, 5: CallKind.QUEUED, 16: CallKind.MACRO}),
        ("open_loop", {0: CallKind.FULL, 4: CallKind.QUEUED, 16: CallKind.FULL}),
        ("replan", {0: CallKind.FULL, 4: CallKind.FULL, 5: CallKind.QUEUED}),
    ],
)
def test_call_kinds(schedule, kinds):
    steps = 1 if schedule == "tidal" else 4
    for t, kind in kinds.items():
        plan = plan_step(
            schedule, t, chunk_size=H, n_action_steps=N, intent_refresh_steps=H, flow_steps=steps
        )
        assert plan.kind is kind
