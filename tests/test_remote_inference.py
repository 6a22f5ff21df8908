"""LeRobot 0.7's remote inference with TIDAL: the server config generator, a real `lerobot-policy-server` and
a real `lerobot-rollout --inference.type=remote` driving `intercept_sim` on 127.0.0.1, and what each
refuses."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from gym_intercept.sim_robot import ACTION_KEYS, CAMERA_KEY, STATE_KEYS, InterceptSim, InterceptSimConfig
from helpers.cli import BIN, train_tiny_checkpoint

from lerobot_policy_tidal.cli import server_config
from reproduction.processes import free_port, stop

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
# lerobot-policy-server, with TidalPolicy.reset() printing the schedule's counts first: the server resets the
# policy after warmup, when a session opens and closes, and on the client's reset, so the line with the most
# chunks holds the session's chunk requests and backbone calls.
COUNTING_SERVER = """
import sys
from lerobot_policy_tidal.modeling_tidal import TidalPolicy
reset = TidalPolicy.reset
def counted_reset(self):
    c = self.call_counts
    print(f"TIDAL counts chunks={c.chunks} backbone_calls={c.backbone_calls} steps={c.steps}", flush=True)
    reset(self)
TidalPolicy.reset = counted_reset
from lerobot.scripts.lerobot_policy_server import main
sys.exit(main())
"""


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return train_tiny_checkpoint(tmp_path_factory.mktemp("remote"), collect_timeout=240, train_timeout=300)


def _variant(checkpoint: Path, target: Path, **fields) -> Path:
    """A copy of `checkpoint` whose config.json has `fields` changed."""
    shutil.copytree(checkpoint, target)
    config = json.loads((target / "config.json").read_text())
    config.update(fields)
    (target / "config.json").write_text(json.dumps(config))
    return target


def _generate(capsys, *args) -> str:
    """Run the generator in-process; its error line (it exits with one) or its stdout."""
    try:
        server_config.main([str(a) for a in args])
    except SystemExit as e:
        return str(e.code)
    return capsys.readouterr().out


def _robot_args(tmp_path: Path, **extra) -> list[str]:
    return [
        "--strategy.type=base",
        "--robot.type=intercept_sim",
        "--robot.image_size=32",
        "--robot.float_observations=state",
        f"--robot.calibration_dir={tmp_path / 'calibration'}",
        *(f"--robot.{k}={v}" for k, v in extra.items()),
        "--fps=50",
        "--return_to_initial_position=false",
    ]


def test_intercept_sim_reports_the_chosen_floats_and_holds_its_command(tmp_path):
    assert InterceptSim.supports_command_hold
    with pytest.raises(
        ValueError, match=r"float_observations='proprio' is not one of .*--robot.float_observations"
    ):
        InterceptSimConfig(float_observations="proprio")
    robot = InterceptSim(
        InterceptSimConfig(
            calibration_dir=tmp_path / "calibration", image_size=32, task="static", float_observations="state"
        )
    )
    assert list(robot.observation_features) == [*STATE_KEYS, CAMERA_KEY]
    robot.connect()
    try:
        obs = robot.get_observation()
        assert list(obs) == list(robot.observation_features)
        target = np.array([obs[k] for k in STATE_KEYS[:3]]) + np.array([0.10, 0.0, -0.05])
        robot.send_action({**dict(zip(ACTION_KEYS[:3], target.tolist())), "gripper.pos": -1.0})
        start = time.perf_counter()
        for _ in range(1000):
            robot.hold()
        assert time.perf_counter() - start < 0.05  # called on a control tick: returns at once
        time.sleep(0.5)  # 0.11 m at 0.5 m/s: held ticks go on applying the last command
        obs = robot.get_observation()
        np.testing.assert_allclose([obs[k] for k in STATE_KEYS[:3]], target, atol=5e-3)
    finally:
        robot.disconnect()
    full = InterceptSim(InterceptSimConfig(calibration_dir=tmp_path / "calibration"))
    # the default: every float
    assert {"contact", "cube_vx", "drawer_opening"} <= set(full.observation_features)


def test_the_generator_writes_the_server_config_and_refuses_what_cannot_be_served(
    checkpoint, tmp_path, capsys
):
    out = tmp_path / "server.yaml"
    printed = _generate(
        capsys, "--checkpoint", checkpoint, "--out", out, "--port", 17001, "--n-action-steps", 8
    )
    cfg = yaml.safe_load(out.read_text())
    assert cfg["deployment"] == "tidal-intercept" and cfg["robot_type"] == "intercept_sim"
    assert cfg["semantics"] == "intercept-position-v1" and cfg["model"]["repo_or_path"] == str(checkpoint)
    assert cfg["execution"]["action_fps"] == 50 and cfg["execution"]["n_action_steps"] == 8
    assert cfg["zenoh"] == {"mode": "peer", "listen_endpoints": ["tcp/127.0.0.1:17001"]}
    assert [(f["name"], f["shape"], f["kind"]) for f in cfg["features"]] == [
        ("observation.images.workspace", [32, 32, 3], "rgb"),
        ("observation.state", [7], "tensor"),
    ]
    assert cfg["features"][1]["names"] == list(STATE_KEYS) and cfg["action_feature"]["names"] == list(
        ACTION_KEYS
    )
    assert (
        "--robot.float_observations=state" in printed
        and "--inference.endpoint=tcp/127.0.0.1:17001" in printed
    )
    assert " ".join(server_config.SCHEDULE_FLAGS) in printed

    features = json.loads((checkpoint / "config.json").read_text())["input_features"]
    renamed = {
        ("observation.image" if k == "observation.images.workspace" else k): v for k, v in features.items()
    }
    refusals = {
        "missing": (
            ["--checkpoint", tmp_path / "nothing"],
            r"--checkpoint .*nothing does not exist: pass the local pretrained_model directory",
        ),
        "contact gate": (
            ["--checkpoint", _variant(checkpoint, tmp_path / "gate", motion_source="predicted")],
            r"reads \['observation.contact'\], which LeRobot's remote rollout cannot send .*"
            r"--policy.motion_source=none, or .*--policy.contact_key=null",
        ),
        "privileged": (
            [
                "--checkpoint",
                _variant(checkpoint, tmp_path / "privileged", motion_source="privileged", contact_key=None),
            ],
            r"reads \['observation.environment_state'\]",
        ),
        "camera name": (
            ["--checkpoint", _variant(checkpoint, tmp_path / "camera", input_features=renamed)],
            r"cameras are \['observation.image'\]; intercept_sim sends one camera, "
            r"observation.images.workspace",
        ),
        "N not dividing the refresh": (
            ["--checkpoint", checkpoint, "--n-action-steps", 3],
            r"--n-action-steps 3: TidalConfig.intent_refresh_steps",
        ),
        "N of open_loop": (
            [
                "--checkpoint",
                _variant(checkpoint, tmp_path / "open", inference_schedule="open_loop"),
                "--n-action-steps",
                4,
            ],
            r"--n-action-steps 4: an open_loop checkpoint",
        ),
        "deployment name": (["--checkpoint", checkpoint, "--deployment", "tidal/intercept"], r"--deployment"),
    }
    for case, (args, message) in refusals.items():
        line = _generate(capsys, *args, "--out", tmp_path / f"{case}.yaml")
        assert line.startswith("error: ") and "\n" not in line, (case, line)
        assert re.search(message, line), (case, line)
        assert not (tmp_path / f"{case}.yaml").exists(), case


def test_a_remote_rollout_drives_the_robot_on_the_policy_schedule(checkpoint, tmp_path, capsys):
    port = free_port()
    _generate(capsys, "--checkpoint", checkpoint, "--out", tmp_path / "server.yaml", "--port", port)
    cfg = yaml.safe_load((tmp_path / "server.yaml").read_text())
    log = tmp_path / "server.log"
    with open(log, "w") as f:
        server = subprocess.Popen(
            [sys.executable, "-c", COUNTING_SERVER, f"--config_path={tmp_path / 'server.yaml'}"],
            stdout=f,
            stderr=subprocess.STDOUT,
            env=ENV,
        )
    try:
        deadline = time.monotonic() + 120
        while "Policy server ready" not in log.read_text():
            assert server.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.5)
        episodes = tmp_path / "episodes.jsonl"
        rollout = subprocess.run(
            [
                BIN / "lerobot-rollout",
                *_robot_args(
                    tmp_path, episode_steps=100, log_command_times="true", episode_log_path=episodes
                ),
                "--inference.type=remote",
                f"--inference.endpoint=tcp/127.0.0.1:{port}",
                f"--inference.deployment={cfg['deployment']}",
                f"--inference.semantics={cfg['semantics']}",
                *server_config.SCHEDULE_FLAGS,
                "--duration=4",
            ],
            capture_output=True,
            text=True,
            env=ENV,
            timeout=180,
        )
        assert rollout.returncode == 0, rollout.stderr[-4000:]
        # the server releases the session once its close has reset the policy
        deadline = time.monotonic() + 20
        while "Session released" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        stop(server, signal.SIGINT)
    assert "Remote rollout admitted" in rollout.stderr
    records = [json.loads(line) for line in episodes.read_text().splitlines()]
    commands = sum(r["commands"] for r in records)
    gaps = np.concatenate([np.diff(r["command_times_s"]) for r in records])
    # The arm gets a command on (nearly) every 20 ms tick: chunks arrive before the previous one has run out.
    assert commands >= 0.8 * sum(r["sim_steps"] for r in records) and commands > 100, records
    assert 0.018 <= float(np.median(gaps)) <= 0.025, float(np.median(gaps))
    counts = [
        dict(kv.split("=") for kv in line.split()[2:])
        for line in log.read_text().splitlines()
        if line.startswith("TIDAL counts")
    ]
    session = {k: int(v) for k, v in max(counts, key=lambda c: int(c["chunks"])).items()}
    # Each request executes the served N = 4 actions, and the backbone runs every R / N = 16 / 4 requests.
    n = 4
    assert n * (session["chunks"] - 2) <= commands <= n * session["chunks"], (session, commands)
    assert session["backbone_calls"] == math.ceil(session["chunks"] / 4), session
    assert session["steps"] == n * session["chunks"], session


def test_a_remote_rollout_without_a_server_fails_within_the_handshake_timeout(tmp_path):
    port = free_port()  # nothing listens there
    proc = subprocess.Popen(
        [
            BIN / "lerobot-rollout",
            *_robot_args(tmp_path),
            "--inference.type=remote",
            f"--inference.endpoint=tcp/127.0.0.1:{port}",
            "--inference.deployment=tidal-intercept",
            "--inference.semantics=intercept-position-v1",
            "--inference.handshake_timeout_s=2",
            "--duration=30",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    refused = f"Cannot open remote connection to 'tcp/127.0.0.1:{port}'"
    lines, connecting, failed = [], None, None
    try:
        for line in proc.stderr:  # LeRobot logs to stderr
            lines.append(line)
            if connecting is None and "Remote client lerobot_version" in line:
                connecting = time.monotonic()
            if failed is None and refused in line:
                failed = time.monotonic()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    output = "".join(lines)
    assert proc.returncode != 0 and connecting is not None and failed is not None, output[-3000:]
    # The 2 s handshake, then the error: well before LeRobot's default handshake timeout (10 s) would end it.
    # Timed to the error line, not to the process's exit, whose teardown a loaded machine slows.
    assert failed - connecting < 2 + 4, failed - connecting


def test_the_server_refuses_a_feature_the_checkpoint_does_not_read(checkpoint, tmp_path, capsys):
    _generate(capsys, "--checkpoint", checkpoint, "--out", tmp_path / "server.yaml", "--port", free_port())
    cfg = yaml.safe_load((tmp_path / "server.yaml").read_text())
    cfg["features"].append(
        {
            "name": "observation.contact",
            "shape": [1],
            "dtype": "float32",
            "kind": "tensor",
            "names": ["contact"],
            "semantics": cfg["semantics"],
        }
    )
    (tmp_path / "server.yaml").write_text(yaml.safe_dump(cfg))
    proc = subprocess.Popen(
        [BIN / "lerobot-policy-server", f"--config_path={tmp_path / 'server.yaml'}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=ENV,
    )
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            assert "Policy server ready" not in line, "".join(lines)[-3000:]
        proc.wait(timeout=60)
    finally:
        stop(proc, signal.SIGINT)
    assert proc.returncode != 0, "".join(lines)[-3000:]
    assert "not read ['observation.contact']" in lines[-1], "".join(lines)[-2000:]


def test_the_server_names_a_checkpoint_path_that_does_not_exist(checkpoint, tmp_path, capsys):
    _generate(capsys, "--checkpoint", checkpoint, "--out", tmp_path / "server.yaml", "--port", free_port())
    cfg = yaml.safe_load((tmp_path / "server.yaml").read_text())
    missing = "/home/someone/run/checkpoints/last/pretrained_model"  # the setup copied from another machine
    cfg["model"]["repo_or_path"] = missing
    (tmp_path / "server.yaml").write_text(yaml.safe_dump(cfg))
    proc = subprocess.run(
        [BIN / "lerobot-policy-server", f"--config_path={tmp_path / 'server.yaml'}"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
    )
    assert proc.returncode != 0
    last = (proc.stdout + proc.stderr).strip().splitlines()[-1]
    assert f"model.repo_or_path={missing} in the server config does not exist on this machine" in last, last
    assert "HFValidationError" not in proc.stdout + proc.stderr


def test_the_server_names_both_shapes_when_its_action_feature_differs_from_the_checkpoint(
    checkpoint, tmp_path, capsys
):
    """A server YAML written for another robot (here a 3-d action for a 4-d checkpoint): LeRobot's own check
    says only that the action feature differs; the server action hook names both shapes before the policy
    loads."""
    _generate(capsys, "--checkpoint", checkpoint, "--out", tmp_path / "server.yaml", "--port", free_port())
    cfg = yaml.safe_load((tmp_path / "server.yaml").read_text())
    trained = list(cfg["action_feature"]["shape"])
    cfg["action_feature"]["shape"] = [trained[0] - 1]
    cfg["action_feature"]["names"] = cfg["action_feature"]["names"][:-1]
    (tmp_path / "server.yaml").write_text(yaml.safe_dump(cfg))
    proc = subprocess.run(
        [BIN / "lerobot-policy-server", f"--config_path={tmp_path / 'server.yaml'}"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
    )
    assert proc.returncode != 0
    last = (proc.stdout + proc.stderr).strip().splitlines()[-1]
    assert f"action_feature has shape [{trained[0] - 1}], and the checkpoint" in last, last
    assert f"outputs actions of shape {trained}" in last, last
    assert "Policy server ready" not in proc.stdout + proc.stderr
