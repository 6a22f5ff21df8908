"""Asynchronous intent refresh: the backbone runs in a background thread while micro steps use the previous
intent.

Fake callables pin down which intent every micro step uses; a tiny real TidalPolicy checks the option end to
end.
"""

import concurrent.futures
import threading

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_tidal import TidalConfig, TidalPolicy
from lerobot_policy_tidal.inference_schedule import InferenceLoop

H, N, R = 16, 4, 16
WORKER = "tidal-intent"


class Fakes:
    """encode records the frame it reads and the thread it runs on, and blocks while `gate` is cleared;
    generate records (call, frame of the intent it got) and returns a chunk tagged with that frame."""

    def __init__(self):
        self.gate = threading.Event()
        self.gate.set()
        self.encodes: list[tuple[int, str]] = []  # (frame, thread name)
        self.finished: list[int] = []
        self.generates: list[tuple[int, int]] = []  # (call, intent frame)
        self._started = threading.Condition()

    def encode(self, obs):
        with self._started:
            self.encodes.append((obs["frame"], threading.current_thread().name))
            self._started.notify_all()
        assert self.gate.wait(10), "test gate never opened"
        self.finished.append(obs["frame"])
        return {"frame": obs["frame"]}

    def generate(self, intent, obs, flow_steps):
        self.generates.append((obs["frame"], intent["frame"]))
        return torch.full((1, H, 1), float(intent["frame"]))

    def encoded_frames(self, count: int) -> list[int]:
        """The frames of the encodes started so far, once `count` have started (the worker may lag behind)."""
        with self._started:
            assert self._started.wait_for(lambda: len(self.encodes) >= count, timeout=10)
            return [frame for frame, _ in self.encodes]

    @property
    def intent_of_call(self) -> dict[int, int]:
        return dict(self.generates)


def inference_loop(fakes: Fakes, **kwargs) -> InferenceLoop:
    return InferenceLoop(
        fakes.encode,
        fakes.generate,
        schedule="tidal",
        chunk_size=H,
        n_action_steps=N,
        intent_refresh_steps=R,
        flow_steps=1,
        **kwargs,
    )


def run(sched: InferenceLoop, frames) -> list[int]:
    """The intent frame of the action executed at each frame (chunks carry their intent's frame)."""
    return [int(sched.step({"frame": t})) for t in frames]


_EARLIER: set[threading.Thread] = set()


@pytest.fixture(autouse=True)
def _earlier_workers():
    """Worker threads that already ran when the test began (left by a failed test) do not count."""
    _EARLIER.clear()
    _EARLIER.update(t for t in threading.enumerate() if t.name.startswith(WORKER))


def worker_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith(WORKER) and t not in _EARLIER]


def wait_for_pending(sched: InferenceLoop) -> None:
    concurrent.futures.wait([sched._pending], timeout=10)


# -- deterministic swap -------------------------------------------------------------------------------------


def test_launch_at_16_swap_at_20_micro_steps_16_to_19_use_frame_0():
    fakes = Fakes()
    sched = inference_loop(fakes, async_refresh=True, async_swap_calls=4)
    executed = run(sched, range(16))
    fakes.gate.clear()  # the backbone launched at call 16 blocks until released
    executed += run(sched, range(16, 20))  # micro steps go on without it
    assert fakes.encoded_frames(2) == [0, 16] and fakes.finished == [0]
    fakes.gate.set()
    executed += run(sched, range(20, 64))
    assert executed == [0] * 20 + [16] * 16 + [32] * 16 + [48] * 12
    # call -> intent frame for every micro step: the swap is exactly 4 calls after each launch
    assert fakes.intent_of_call == {
        0: 0,
        4: 0,
        8: 0,
        12: 0,
        16: 0,
        20: 16,
        24: 16,
        28: 16,
        32: 16,
        36: 32,
        40: 32,
        44: 32,
        48: 32,
        52: 48,
        56: 48,
        60: 48,
    }
    assert sched.intent_step == 48
    # the first intent on the caller's thread, every refresh on the worker
    assert fakes.encodes[0][1] == threading.current_thread().name
    assert all(name.startswith(WORKER) for _, name in fakes.encodes[1:])
    assert sched.counts.backbone_calls == 4 and sched.counts.head_evals == 16
    sched.reset()


@pytest.mark.parametrize("swap", [4, 8, 12])
def test_swap_happens_exactly_swap_calls_after_the_launch_even_when_ready_earlier(swap):
    fakes = Fakes()
    sched = inference_loop(fakes, async_refresh=True, async_swap_calls=swap)
    run(sched, range(17))
    wait_for_pending(sched)  # ready long before the swap call
    run(sched, range(17, 48))
    expected = {t: 0 if t < 16 + swap else 16 if t < 32 + swap else 32 for t in range(0, 48, N)}
    assert fakes.intent_of_call == expected
    sched.reset()


# -- swap as soon as ready ----------------------------------------------------------------------------------


def test_without_swap_calls_the_intent_is_used_from_the_first_micro_step_after_it_is_ready():
    fakes = Fakes()
    sched = inference_loop(fakes, async_refresh=True)
    run(sched, range(16))
    fakes.gate.clear()
    run(sched, range(16, 25))  # not ready at 16, 20 and 24
    fakes.gate.set()
    wait_for_pending(sched)
    run(sched, range(25, 32))  # adopted at 28
    assert [fakes.intent_of_call[t] for t in range(16, 32, N)] == [0, 0, 0, 16]
    sched.reset()


def test_a_refresh_due_while_the_previous_one_runs_is_skipped_without_waiting():
    fakes = Fakes()
    sched = inference_loop(fakes, async_refresh=True)
    run(sched, range(16))
    fakes.gate.clear()
    run(sched, range(16, 40))  # the backbone of frame 16 is still running at the boundary 32
    assert fakes.encoded_frames(2) == [0, 16]
    fakes.gate.set()
    wait_for_pending(sched)
    run(sched, range(40, 49))
    assert fakes.encoded_frames(3) == [0, 16, 48]  # the next launch is at the next boundary
    assert [fakes.intent_of_call[t] for t in range(16, 48, N)] == [0, 0, 0, 0, 0, 0, 16, 16]
    sched.reset()


def test_an_error_of_the_background_backbone_reaches_the_caller_at_the_swap():
    def encode(obs):
        if obs["frame"]:
            raise RuntimeError("backbone failed")
        return {"frame": 0}

    sched = InferenceLoop(
        encode,
        Fakes().generate,
        schedule="tidal",
        chunk_size=H,
        n_action_steps=N,
        intent_refresh_steps=R,
        flow_steps=1,
        async_refresh=True,
        async_swap_calls=4,
    )
    run(sched, range(20))
    with pytest.raises(RuntimeError, match="backbone failed"):
        sched.step({"frame": 20})
    sched.reset()


# -- off by default -----------------------------------------------------------------------------------------


def test_off_by_default_encodes_every_refresh_on_the_callers_thread():
    fakes = Fakes()
    sched = inference_loop(fakes)
    assert not sched.async_refresh
    run(sched, range(48))
    assert fakes.encodes == [(t, threading.current_thread().name) for t in (0, 16, 32)]
    assert fakes.intent_of_call == {t: 16 * (t // 16) for t in range(0, 48, N)}
    assert not worker_threads()


# -- reset --------------------------------------------------------------------------------------------------


def test_reset_mid_flight_awaits_the_backbone_and_discards_its_intent():
    fakes = Fakes()
    sched = inference_loop(fakes, async_refresh=True)
    run(sched, range(16))
    fakes.gate.clear()
    run(sched, range(16, 19))  # frame 16's backbone is running
    assert worker_threads()
    threading.Timer(0.2, fakes.gate.set).start()
    sched.reset()
    assert fakes.finished == [0, 16]  # reset returned after the running backbone ended
    assert not worker_threads()  # and the worker thread is gone
    assert sched._pending is None and sched.intent is None and sched.counts.steps == 0

    fakes.generates.clear()
    executed = run(sched, range(100, 116))  # a new episode, frames 100..
    assert fakes.encodes[2] == (100, threading.current_thread().name)  # its first intent: synchronous
    assert set(fakes.intent_of_call.values()) == set(executed) == {100}
    sched.reset()
    assert not worker_threads()


def test_reset_discards_a_finished_intent_that_was_not_adopted_yet():
    fakes = Fakes()
    sched = inference_loop(fakes, async_refresh=True, async_swap_calls=8)
    run(sched, range(17))
    wait_for_pending(sched)
    sched.reset()
    run(sched, range(200, 216))
    assert set(fakes.intent_of_call.values()) == {0, 200} and sched.intent_step == 0


# -- validation ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            dict(async_intent_refresh=True, inference_schedule="replan"),
            r"TidalConfig\.async_intent_refresh is only meaningful for inference_schedule='tidal' \(got "
            r"inference_schedule='replan'.*set async_intent_refresh=false or inference_schedule='tidal'",
        ),
        (
            dict(async_intent_refresh=True, inference_schedule="open_loop"),
            r"only meaningful for inference_schedule='tidal'",
        ),
        (
            dict(async_intent_swap_calls=4),
            r"TidalConfig\.async_intent_swap_calls needs async_intent_refresh=true",
        ),
        (
            dict(async_intent_refresh=True, async_intent_swap_calls=6),
            r"TidalConfig\.async_intent_swap_calls \(6\) must be a positive multiple of n_action_steps \(4\) "
            r"below "
            r"intent_refresh_steps \(16\)",
        ),
        (
            dict(async_intent_refresh=True, async_intent_swap_calls=16),
            r"async_intent_swap_calls \(16\) must be",
        ),
        (
            dict(async_intent_refresh=True, async_intent_swap_calls=0),
            r"async_intent_swap_calls \(0\) must be",
        ),
    ],
)
def test_config_validation_names_the_field_and_the_fix(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TidalConfig(device="cpu", **kwargs)


def test_config_accepts_the_options_for_tidal():
    cfg = TidalConfig(device="cpu", async_intent_refresh=True, async_intent_swap_calls=12)
    assert cfg.async_intent_swap_calls == 12
    assert (
        TidalConfig(
            device="cpu", intent_refresh_steps=32, async_intent_refresh=True, async_intent_swap_calls=28
        ).async_intent_swap_calls
        == 28
    )


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(schedule="replan", async_refresh=True),
        dict(schedule="tidal", async_swap_calls=4),
        dict(schedule="tidal", async_refresh=True, async_swap_calls=2),
    ],
)
def test_scheduler_refuses_what_the_config_refuses(kwargs):
    with pytest.raises(ValueError):
        InferenceLoop(
            None, None, chunk_size=H, n_action_steps=N, intent_refresh_steps=R, flow_steps=1, **kwargs
        )


# -- a real tiny TidalPolicy ---------------------------------------------------------------------------------

TINY = dict(backbone_dim=32, backbone_layers=1, dim_model=32, n_head_layers=1, dim_feedforward=64)
FEATURES = dict(
    input_features={
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
    },
    output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
)


def tiny_policy(**kwargs) -> TidalPolicy:
    torch.manual_seed(0)
    policy = TidalPolicy(TidalConfig(device="cpu", **TINY, **FEATURES, **kwargs))
    # A fresh head ends in zero-initialised layers, so its actions ignore the intent: perturb every weight.
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for param in policy.parameters():
            param.add_(0.05 * torch.randn(param.shape, generator=g))
    return policy.eval()


def observations(steps: int) -> list[dict]:
    g = torch.Generator().manual_seed(3)
    return [
        {
            "observation.image": torch.rand(1, 3, 32, 32, generator=g),
            "observation.state": torch.randn(1, 7, generator=g),
        }
        for _ in range(steps)
    ]


def rollout(policy: TidalPolicy, steps: int = 64) -> torch.Tensor:
    policy.reset()
    torch.manual_seed(7)
    actions = torch.cat([policy.select_action(obs) for obs in observations(steps)])
    policy.reset()
    return actions


def test_option_off_gives_the_actions_of_the_option_not_set():
    assert TidalConfig(device="cpu").async_intent_refresh is False
    assert torch.equal(rollout(tiny_policy()), rollout(tiny_policy(async_intent_refresh=False)))


@pytest.mark.parametrize("swap", [None, 4])
def test_tiny_policy_with_the_option_on_runs_64_steps(swap):
    policy = tiny_policy(async_intent_refresh=True, async_intent_swap_calls=swap)
    policy.reset()
    torch.manual_seed(7)
    actions = torch.cat([policy.select_action(obs) for obs in observations(64)])
    assert actions.shape == (64, 4) and torch.isfinite(actions).all()
    assert policy.call_counts.head_evals == 16
    # launches at 16, 32, 48; without swap_calls one still running at the next boundary skips that refresh
    calls = policy.call_counts.backbone_calls
    assert (calls == 4) if swap else (2 <= calls <= 4)
    policy.reset()
    assert not worker_threads()


def test_tiny_policy_deterministic_swap_uses_the_previous_intent_for_exactly_swap_calls():
    sync = rollout(tiny_policy())
    on = rollout(tiny_policy(async_intent_refresh=True, async_intent_swap_calls=4))
    assert torch.equal(on, rollout(tiny_policy(async_intent_refresh=True, async_intent_swap_calls=4)))
    stale = torch.zeros(64, dtype=torch.bool)
    for launch in (16, 32, 48):
        stale[launch : launch + 4] = True  # frame launch - 16's intent instead of frame launch's
    assert torch.equal(on[~stale], sync[~stale])  # the same intents, the same noise: the same actions
    for launch in (16, 32, 48):
        assert not torch.allclose(on[launch : launch + 4], sync[launch : launch + 4])
