"""LeRobot's async inference serves TIDAL: `lerobot_policy_tidal.cli.policy_server` (LeRobot's PolicyServer plus
plugin policy types) and LeRobot's own `robot_client` CLI driving `intercept_sim`, and the per-request schedule
of `TidalPolicy.predict_action_chunk(..., continue_schedule=True)`."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_tidal import TidalConfig, TidalPolicy
from helpers.cli import train_tiny_checkpoint
from reproduction.processes import free_port, stop


# Each process imports torch, lerobot and the plugin first: 35-60 s on a loaded 2-core machine, once over 240 s.
SERVER_START_S = 400
CLIENT_RUN_S = 500  # from the client's start until the robot has logged two 1-s episodes
STOP_S = 30


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """The deployable tiny checkpoint, with timeouts for a heavily loaded machine (collecting alone took over 240 s)."""
    return train_tiny_checkpoint(tmp_path_factory.mktemp("policy_server"), collect_timeout=900, train_timeout=900)


def _policy(schedule: str = "tidal") -> TidalPolicy:
    cfg = TidalConfig(
        device="cpu", inference_schedule=schedule, chunk_size=16, n_action_steps=4, dim_model=32, n_heads=2, n_head_layers=1,
        dim_feedforward=64, backbone_dim=32, backbone_layers=1, backbone_heads=2,
        input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (2,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
    )
    return TidalPolicy(cfg).eval()


def _obs(seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"observation.image": torch.rand(1, 3, 32, 32, generator=g),
            "observation.state": torch.randn(1, 2, generator=g), "task": ["a"]}


def test_a_chunk_request_is_the_next_micro_cycle_on_the_cached_intent():
    policy = _policy()
    encoded = []
    encode = policy.encode_intent
    policy.encode_intent = lambda batch: encoded.append(batch["observation.state"]) or encode(batch)
    chunks = [policy.predict_action_chunk(_obs(k), continue_schedule=True) for k in range(8)]
    assert all(c.shape == (1, 16, 2) for c in chunks)
    counts = policy.call_counts
    # H = 16 = intent_refresh_steps, N = 4: the backbone runs on calls 0 and 4, on those calls' observations.
    assert (counts.backbone_calls, counts.chunks, counts.head_evals, counts.steps) == (2, 8, 8, 32)
    assert [s.tolist() for s in encoded] == [_obs(0)["observation.state"].tolist(),
                                            _obs(4)["observation.state"].tolist()]
    # Call 5 used call 4's intent and call 5's state.
    intent = encode(_obs(4))
    policy.reset()
    policy._loop.intent, policy._loop.counts.steps = intent, 20
    torch.manual_seed(3)
    continued = policy.predict_action_chunk(_obs(5), continue_schedule=True)
    torch.manual_seed(3)
    torch.testing.assert_close(continued, policy.generate_chunk(intent, _obs(5), 1))
    assert policy.call_counts.backbone_calls == 0
    # Without continue_schedule: a full stateless inference, nothing counted.
    policy.reset()
    policy.predict_action_chunk(_obs(0))
    policy.predict_action_chunk(_obs(1))
    assert (policy.call_counts.backbone_calls, policy.call_counts.chunks) == (0, 0)


def test_a_chunk_request_pairs_its_frame_with_the_previous_requests():
    cfg = _policy().config
    cfg.motion_source, cfg.contact_key = "predicted", None
    policy = TidalPolicy(cfg).eval()
    pairs = []
    policy.motion.register_forward_pre_hook(
        lambda mod, args: pairs.append(tuple(round(frame[0, 0, 0, 0].item(), 3) for frame in args)))
    for k in range(4):  # each request stands for N = 4 control steps: its partner is the request before it
        policy.predict_action_chunk({**_obs(k), "observation.image": torch.full((1, 3, 32, 32), k / 10)},
                                    continue_schedule=True)
    assert pairs == [(0.0, 0.0), (0.0, 0.1), (0.1, 0.2), (0.2, 0.3)]
    policy.reset()
    policy.predict_action_chunk({**_obs(9), "observation.image": torch.full((1, 3, 32, 32), 0.9)},
                                continue_schedule=True)
    assert pairs[-1] == (0.9, 0.9)  # reset: ΔI = 0 on the first request again


@pytest.mark.parametrize("schedule", ["replan", "open_loop"])
def test_baseline_schedules_refresh_the_intent_on_every_request(schedule):
    policy = _policy(schedule)
    for k in range(3):
        policy.predict_action_chunk(_obs(k), continue_schedule=True)
    assert (policy.call_counts.backbone_calls, policy.call_counts.head_evals) == (3, 12)  # 4 Euler steps each


def test_the_server_accepts_plugin_policy_types_only(tmp_path, monkeypatch):
    pytest.importorskip("grpc", reason="LeRobot's async inference needs grpcio (pip install 'lerobot[async]')")
    monkeypatch.chdir(tmp_path)  # importing LeRobot's policy_server creates logs/ in the working directory
    from lerobot.async_inference import constants

    from lerobot_policy_tidal.cli.policy_server import accept_plugin_policies

    accept_plugin_policies()
    assert "tidal" in constants.SUPPORTED_POLICIES
    assert "sac" not in constants.SUPPORTED_POLICIES  # lerobot's own non-chunking types stay out
    assert len(constants.SUPPORTED_POLICIES) == len(set(constants.SUPPORTED_POLICIES))


def test_an_observation_past_the_last_sent_action_is_run_even_if_similar(tmp_path, monkeypatch):
    pytest.importorskip("grpc", reason="LeRobot's async inference needs grpcio (pip install 'lerobot[async]')")
    monkeypatch.chdir(tmp_path)
    from lerobot.async_inference.helpers import TimedObservation

    from lerobot_policy_tidal.cli.policy_server import PluginPolicyServer, PluginPolicyServerConfig

    server = PluginPolicyServer(PluginPolicyServerConfig(host="127.0.0.1", port=1))
    server.lerobot_features = {"observation.state": {"dtype": "float32", "shape": (1,), "names": ["x.pos"]}}

    def obs(timestep: int) -> TimedObservation:
        return TimedObservation(timestamp=0.0, timestep=timestep, observation={"x.pos": 0.1 * timestep})

    last = obs(20)
    assert not server._obs_sanity_checks(obs(24), last)  # LeRobot's filter: state within distance 1 of the last run
    server.last_sent_timestep = 24  # the client has executed the whole last chunk: its queue is empty
    assert server._obs_sanity_checks(obs(24), last)
    assert not server._obs_sanity_checks(obs(22), last)  # actions still queued: LeRobot's filter decides
    server._predicted_timesteps.add(24)
    assert not server._obs_sanity_checks(obs(24), last)  # run once per timestep


def _wait_for(predicate, timeout: float, what: str, *procs: subprocess.Popen, logs: tuple[Path, ...] = ()):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        dead = [p for p in procs if p.poll() is not None]
        if dead:
            break
        time.sleep(0.5)
    tails = "\n".join(f"--- {log.name}\n{log.read_text()[-4000:]}" for log in logs if log.is_file())
    pytest.fail(f"{what} not reached within {timeout} s (exited: {[p.args[2] for p in procs if p.poll() is not None]})"
                f"\n{tails}")


def test_lerobot_robot_client_drives_the_robot_through_the_server(tiny_checkpoint, tmp_path):
    pytest.importorskip("grpc", reason="LeRobot's async inference needs grpcio (pip install 'lerobot[async]')")
    from gym_intercept.tiers import TIERS

    port = free_port()
    episodes, server_log, client_log = tmp_path / "episodes.jsonl", tmp_path / "server.log", tmp_path / "client.log"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
    # cwd=tmp_path: both of LeRobot's async processes write logs/<name>_<time>.log into their working directory.
    with open(server_log, "w") as server_out, open(client_log, "w") as client_out:
        server = subprocess.Popen(
            [sys.executable, "-m", "lerobot_policy_tidal.cli.policy_server", "--host=127.0.0.1", f"--port={port}",
             "--fps=50", '--rename_map={"observation.images.workspace": "observation.image"}'],
            stdout=server_out, stderr=subprocess.STDOUT, cwd=tmp_path, env=env)
        client = None
        try:
            _wait_for(lambda: "PolicyServer started" in server_log.read_text(), SERVER_START_S, "server start",
                      server, logs=(server_log,))
            client = subprocess.Popen(
                [sys.executable, "-m", "lerobot.async_inference.robot_client", "--robot.type=intercept_sim",
                 "--robot.image_size=32", "--robot.episode_steps=50", f"--robot.episode_log_path={episodes}",
                 f"--robot.calibration_dir={tmp_path / 'calibration'}", f"--task={TIERS['easy'].description}",
                 f"--server_address=127.0.0.1:{port}", "--policy_type=tidal",
                 f"--pretrained_name_or_path={tiny_checkpoint}", "--policy_device=cpu", "--fps=50",
                 "--actions_per_chunk=5", "--chunk_size_threshold=0.5", "--aggregate_fn_name=weighted_average"],
                stdout=client_out, stderr=subprocess.STDOUT, cwd=tmp_path, env=env)
            _wait_for(lambda: episodes.is_file() and len(episodes.read_text().splitlines()) >= 2, CLIENT_RUN_S,
                      "two logged episodes", server, client, logs=(server_log, client_log))
        finally:
            if client is not None:
                # Ctrl-C: the client disconnects the robot, which logs `interrupted`
                stop(client, signal.SIGINT, timeout=STOP_S)
            stop(server, signal.SIGTERM, timeout=STOP_S)

    records = [json.loads(line) for line in episodes.read_text().splitlines()]
    # The last record may be the episode Ctrl-C cut short (`interrupted`), if it had ticked before the disconnect.
    ends = [r["end"] for r in records]
    assert ends[:2] == ["budget", "budget"] and set(ends[2:-1]) <= {"budget"} and ends[-1] != "success", records
    assert all(r["commands"] > 0 for r in records[:2]), records  # the server's actions reached the robot
    text = server_log.read_text()
    assert "plugin policy types: ['tidal']" in text
    served = re.findall(r"Action chunk #\d+ generated", text)
    schedule = [tuple(map(int, m)) for m in re.findall(r"tidal schedule: (\d+) chunks, (\d+) backbone calls", text)]
    assert len(served) >= 10 and len(schedule) == len(served), (len(served), len(schedule))
    chunks, backbone_calls = schedule[-1]
    # One request, one micro cycle: the backbone ran on request 0, 4, 8, ... (intent_refresh_steps / N = 4).
    assert backbone_calls == (chunks + 3) // 4, schedule[-1]
