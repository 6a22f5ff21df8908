"""The `intercept_sim` robot on the wall clock: alone (50 Hz real-time ticks, held commands, automatic
resets, the episode log) and driven by a real `lerobot-rollout` with a checkpoint from a real
`lerobot-train`."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from gym_intercept.sim_robot import ACTION_KEYS, ENV_STATE_KEYS, STATE_KEYS, InterceptSim, InterceptSimConfig
from gym_intercept.tiers import TIERS
from helpers.cli import BIN, train_tiny_checkpoint
from helpers.cli import run as _run

DT = 0.02
RECORD_FIELDS = {
    "episode",
    "seed",
    "tier",
    "success",
    "end",
    "duration_s",
    "sim_steps",
    "commands",
    "ticks_missed",
}


def _robot(tmp_path: Path, **kwargs) -> InterceptSim:
    config = InterceptSimConfig(
        calibration_dir=tmp_path / "calibration",
        image_size=32,
        episode_log_path=str(tmp_path / "episodes.jsonl"),
        **kwargs,
    )
    return InterceptSim(config)


def _records(robot: InterceptSim) -> list[dict]:
    path = Path(robot.config.episode_log_path)
    return [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []


def _wait_for_records(robot: InterceptSim, n: int, timeout: float) -> list[dict]:
    deadline = time.monotonic() + timeout
    while len(records := _records(robot)) < n and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(records) >= n, f"{len(records)} episodes logged after {timeout} s, expected {n}"
    return records


def test_ticks_on_the_wall_clock_and_resets_after_the_budget(tmp_path):
    robot = _robot(tmp_path, task="easy", episode_steps=25, seed=7, wait_for_first_command=False)
    robot.connect()
    try:
        obs = robot.get_observation()
        assert set(obs) == set(robot.observation_features)
        assert obs["workspace"].shape == (32, 32, 3) and obs["workspace"].dtype == np.uint8
        assert obs["drawer_opening"] == pytest.approx(0.15, abs=1e-3)
        first = _wait_for_records(robot, 2, timeout=10)
        assert robot.is_connected
        time.sleep(0.1)  # a few ticks into the next episode
    finally:
        robot.disconnect()
    assert not robot.is_connected
    records = _records(robot)
    for k, record in enumerate(records):
        assert set(record) == RECORD_FIELDS
        assert (record["episode"], record["seed"], record["tier"]) == (k, 7 + k, "easy")
        assert record["commands"] == 0 and not record["success"]
        # Real time: one tick per 20 ms slot, the slots it skipped included, never faster.
        slots = record["sim_steps"] + record["ticks_missed"]
        assert slots * DT - 1e-3 <= record["duration_s"] < (slots + 2) * DT + 1e-3, record
    assert [r["end"] for r in first[:2]] == ["budget", "budget"] and first[0]["sim_steps"] == 25
    assert records[-1]["end"] == "interrupted"  # disconnect logs the episode it cut short


def test_holds_the_last_command_and_rejects_foreign_actions(tmp_path):
    robot = _robot(tmp_path, task="static", episode_steps=100)
    robot.connect()
    try:
        before = robot.get_observation()
        time.sleep(0.2)
        # the world waits for a first command
        assert robot.get_observation()["workspace"] is before["workspace"]
        home = np.array([before[k] for k in STATE_KEYS[:3]])
        target = home + np.array([0.10, -0.05, -0.08])
        sent = robot.send_action({**dict(zip(ACTION_KEYS[:3], target.tolist())), "gripper.pos": 5.0})
        assert sent["gripper.pos"] == 1.0  # clipped to the gripper's range
        time.sleep(0.6)  # 0.14 m at 0.5 m/s takes 0.28 s: one command, many ticks
        obs = robot.get_observation()
        np.testing.assert_allclose([obs[k] for k in STATE_KEYS[:3]], target, atol=5e-3)
        assert obs["gripper_opening.pos"] < 0.01
        with pytest.raises(ValueError, match=r"missing \['gripper.pos'\], unexpected \['gripper'\]"):
            robot.send_action({**dict(zip(ACTION_KEYS[:3], target.tolist())), "gripper": 0.0})
        with pytest.raises(ValueError, match="non-finite"):
            robot.send_action(dict.fromkeys(ACTION_KEYS, float("nan")))
    finally:
        robot.disconnect()
    assert _records(robot)[0]["commands"] == 1
    with pytest.raises(ConnectionError, match="not connected"):
        robot.get_observation()
    with pytest.raises(ValueError, match="episode_steps"):
        InterceptSimConfig(episode_steps=0)
    with pytest.raises(ValueError, match="Unknown interception tier"):
        InterceptSimConfig(task="medium")


def test_an_oracle_at_50_hz_succeeds_and_the_cell_resets(tmp_path):
    from gym_intercept.env import InterceptEnv
    from gym_intercept.oracle import InterceptOracle

    oracle = InterceptOracle(InterceptEnv(task="static", pixels=False, render_mode=None))
    robot = _robot(tmp_path, task="static", log_command_times=True)
    robot.connect()
    try:
        deadline = time.monotonic() + 12
        while not _records(robot) and time.monotonic() < deadline:
            tick = time.monotonic()
            obs = robot.get_observation()
            action = oracle.act(
                {
                    "agent_pos": np.array([obs[k] for k in STATE_KEYS], np.float32),
                    "contact": np.array([obs["contact"]], np.float32),
                    "environment_state": np.array([obs[k] for k in ENV_STATE_KEYS], np.float32),
                }
            )
            robot.send_action(dict(zip(ACTION_KEYS, action.tolist())))
            time.sleep(max(0.0, DT - (time.monotonic() - tick)))
        (record,) = _records(robot)
        assert record["success"] and record["end"] == "success", record
        times = record.pop("command_times_s")
        assert set(record) == RECORD_FIELDS and record["commands"] == len(times) > 0
        # Arrivals since the reset, one per command sent every 20 ms (the first starts the episode).
        gaps = np.diff(times)
        assert abs(times[0]) < 0.01 and times[-1] <= record["duration_s"] and (gaps >= 0).all(), times[:5]
        assert 0.018 <= float(np.median(gaps)) < 0.05, float(np.median(gaps))
        assert robot.get_observation()["drawer_opening"] == pytest.approx(0.15, abs=0.01)  # a fresh episode
    finally:
        robot.disconnect()


def test_deployment_md_lists_every_robot_config_field_with_its_default():
    import ast
    from dataclasses import fields

    from lerobot.robots.config import RobotConfig

    text = (Path(__file__).resolve().parents[1] / "docs" / "deployment.md").read_text()
    table = text.split("| field | default | meaning |\n|---|---|---|\n", 1)[1].split("\n\n", 1)[0]
    documented = {}
    for row in table.splitlines():
        name, default = (cell.strip().strip("`") for cell in row.strip("|").split(" | ")[:2])
        documented[name] = ast.literal_eval(default)
    inherited = {f.name for f in fields(RobotConfig)}
    assert documented == {f.name: f.default for f in fields(InterceptSimConfig) if f.name not in inherited}


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return train_tiny_checkpoint(tmp_path_factory.mktemp("sim_robot"), collect_timeout=240, train_timeout=300)


# sync: select_action on every tick; rtc: LeRobot's real-time chunking, predict_action_chunk in a background
# thread guided towards the previous chunk (weight 1: the one-step micro loop reproduces the frozen prefix).
INFERENCE = {
    "sync": ["--inference.type=sync"],
    "rtc": [
        "--inference.type=rtc",
        "--inference.rtc.execution_horizon=8",
        "--inference.rtc.max_guidance_weight=1",
    ],
    # Trained RTC: the previous chunk's actions within the delay clamped into the next (LeRobot's admission
    # bounds: rtc_training_max_delay <= execution_horizon <= H - rtc_training_max_delay).
    "rtc_trained": [
        "--inference.type=rtc",
        "--inference.rtc.mode=trained",
        "--inference.rtc.execution_horizon=8",
    ],
}


def _declared_trained_with_prefixes(checkpoint: Path, target: Path, max_delay: int) -> Path:
    """The checkpoint with its config saying rtc_training_max_delay=max_delay: the tiny model was trained
    without prefixes, so this drives the trained-RTC plumbing, not its skill (tests/test_trained_rtc.py tests
    the skill)."""
    target.mkdir()
    for item in checkpoint.iterdir():
        if item.name != "config.json":
            (target / item.name).symlink_to(item.resolve())
    config = json.loads((checkpoint / "config.json").read_text())
    (target / "config.json").write_text(json.dumps({**config, "rtc_training_max_delay": max_delay}))
    return target


@pytest.mark.parametrize("inference", sorted(INFERENCE))
def test_lerobot_rollout_drives_the_robot(tiny_checkpoint, tmp_path, inference):
    log = tmp_path / "episodes.jsonl"
    if inference == "rtc_trained":
        tiny_checkpoint = _declared_trained_with_prefixes(tiny_checkpoint, tmp_path / "checkpoint", 4)
    proc = _run(
        BIN / "lerobot-rollout",
        "--robot.type=intercept_sim",
        "--robot.image_size=32",
        "--robot.episode_steps=50",
        f"--robot.episode_log_path={log}",
        f"--robot.calibration_dir={tmp_path / 'calibration'}",
        f"--policy.path={tiny_checkpoint}",
        *INFERENCE[inference],
        "--duration=3",
        "--fps=50",
        "--return_to_initial_position=false",
        f"--task={TIERS['easy'].description}",
        timeout=240,
    )
    records = [json.loads(line) for line in log.read_text().splitlines()]
    # The physics runs on the wall clock, so where the 3 s stop falls in an episode varies: every episode
    # before the last ran out its 50-tick budget; the last did too or was cut short (`interrupted`).
    *complete, last = records
    assert len(complete) >= 2 and all(r["end"] == "budget" and r["sim_steps"] == 50 for r in complete), (
        records
    )
    assert (last["end"], last["sim_steps"] == 50) in {("budget", True), ("interrupted", False)}, records
    assert sum(r["commands"] for r in records) > 0, records  # the policy's actions reached the robot
    output = proc.stdout + proc.stderr
    assert "intercept_sim episode 0 (easy, seed 0): budget after 50 ticks" in output
    assert "Rollout finished" in output


def test_the_wall_clock_league_runs_a_row_with_its_settings_and_scores_the_episodes_that_ended(
    tiny_checkpoint, tmp_path
):
    """reproduction.wallclock's asynchronous-chunking row (LeRobot's `rtc` engine, guidance off) in a real
    lerobot-rollout: its checkpoint carries the row's schedule and the backbone's repeat count, and the row's
    episodes are the robot's records that ended (the one the stop cut short is left out)."""
    import os

    from reproduction import stages, wallclock

    run = tmp_path / "run"
    for recipe in {row.recipe for row in wallclock.ROWS}:
        target = stages.checkpoint(run, recipe, wallclock.SEED)
        target.parent.mkdir(parents=True)
        target.symlink_to(tiny_checkpoint)
    row = next(r for r in wallclock.ROWS if r.name == "async_chunking")
    (cell,) = wallclock.measure(
        run, tmp_path / "out", 3, 4.0, {**os.environ, "OMP_NUM_THREADS": "1"}, rows=[row], episode_steps=50
    )
    config = json.loads((tmp_path / "out" / "checkpoints" / row.name / "config.json").read_text())
    assert (config["inference_schedule"], config["n_action_steps"], config["backbone_compute_repeats"]) == (
        "replan",
        8,
        3,
    )
    assert "--inference.type=rtc" in cell["argv"] and "--inference.rtc.enabled=false" in cell["argv"]
    ended = [r for r in cell["records"] if r["end"] != "interrupted"]
    assert cell["episodes"] == len(ended) >= 2 and cell["successes"] == sum(r["success"] for r in ended)
    assert cell["commands_per_s"] > 0
