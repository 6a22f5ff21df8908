"""End to end through LeRobot's own CLIs: plugin discovery, training, checkpoint, evaluation on our env."""

import json

import pytest
from chunk_timing import LATENCY_PROFILES, held_pattern, parse_call_pattern
from helpers.cli import run_cli

import lerobot_policy_tidal  # noqa: F401  (registers the call pattern names)

TRAIN_FLAGS = [
    "--steps=20",
    "--batch_size=4",
    "--save_freq=20",
    "--log_freq=10",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--trackio.enable=false",
]


@pytest.fixture(scope="module")
def motion_checkpoint(tmp_path_factory, intercept_dataset):
    out = tmp_path_factory.mktemp("train") / "tidal_motion"
    proc = run_cli(
        "lerobot-train",
        "--policy.type=tidal",
        "--policy.motion_source=predicted",
        "--dataset.repo_id=local/intercept_easy",
        f"--dataset.root={intercept_dataset}",
        *TRAIN_FLAGS,
        "--num_workers=1",
        f"--output_dir={out}",
    )  # the windows reach a spawned loader worker
    assert "stage_mean" in proc.stdout + proc.stderr  # our forward's log dict reached lerobot's logger
    return out / "checkpoints" / "last" / "pretrained_model"


def test_train_writes_a_tidal_checkpoint(motion_checkpoint):
    files = {p.name for p in motion_checkpoint.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= files
    config = json.loads((motion_checkpoint / "config.json").read_text())
    assert config["type"] == "tidal" and config["motion_source"] == "predicted"
    assert (
        config["inference_schedule"] == "tidal"
        and config["chunk_size"] == 16
        and config["n_action_steps"] == 4
    )
    pre = json.loads((motion_checkpoint / "policy_preprocessor.json").read_text())
    names = [s.get("registry_name") for s in pre["steps"]]
    assert names == [
        "rename_observations_processor",
        "to_batch_processor",
        "device_processor",
        "normalizer_processor",
    ]
    normalizer = pre["steps"][3]["config"]
    assert "observation.contact" not in normalizer["normalize_observation_keys"]


def test_eval_runs_the_checkpoint_on_the_interception_env(tmp_path, motion_checkpoint):
    out, held_log = tmp_path / "eval", tmp_path / "held.jsonl"
    # No --env.call_pattern: the plugin fills in the policy's own (tidal at H=16, N=4 under the orin profile).
    run_cli(
        "lerobot-eval",
        f"--policy.path={motion_checkpoint}",
        "--policy.device=cpu",
        "--env.type=intercept",
        "--env.task=easy",
        "--env.image_size=32",
        "--env.protocol=non_paused",
        "--env.latency_profile=orin",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        f"--env.held_log_path={held_log}",
        f"--output_dir={out}",
    )
    held = [json.loads(line)["held"] for line in held_log.read_text().splitlines()]
    assert len(held) == 2
    expected = held_pattern(parse_call_pattern("tidal"), LATENCY_PROFILES["orin"])
    for episode in held:
        assert episode[:32] == [expected[i % len(expected)] for i in range(32)]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    # 20 training steps on 2 demonstrations solve no episode (measured: 0 of 2); a success here would be one
    # the env granted without the cube in the closed drawer. Reward is 1 on the success step only.
    metrics = info["per_task"][0]["metrics"]
    assert metrics["successes"] == [False, False] and metrics["sum_rewards"] == [0.0, 0.0]
    assert info["overall"]["pc_success"] == 0.0
    assert len(list((out / "videos").rglob("*.mp4"))) == 2


def test_a_call_pattern_that_differs_from_the_policys_is_refused_before_the_first_episode(
    tmp_path, motion_checkpoint
):
    with pytest.raises(AssertionError) as err:
        run_cli(
            "lerobot-eval",
            f"--policy.path={motion_checkpoint}",
            "--policy.device=cpu",
            "--policy.inference_schedule=open_loop",
            "--env.type=intercept",
            "--env.task=easy",
            "--env.image_size=32",
            "--env.protocol=non_paused",
            "--env.call_pattern=tidal",
            "--eval.n_episodes=1",
            f"--output_dir={tmp_path / 'eval'}",
        )
    last = str(err.value).strip().splitlines()[-1]
    assert "--env.call_pattern=macro,queued*3,micro" in last and "full,queued*15" in last
    assert "inference_schedule='open_loop'" in last
    assert not (tmp_path / "eval" / "eval_info.json").exists()


def test_an_async_delay_as_long_as_the_chunk_is_refused_before_the_first_episode(tmp_path, motion_checkpoint):
    with pytest.raises(AssertionError) as err:  # full=400 ms: 20 control steps, the chunk holds 16 actions
        run_cli(
            "lerobot-eval",
            f"--policy.path={motion_checkpoint}",
            "--policy.device=cpu",
            "--env.type=intercept",
            "--env.task=easy",
            "--env.image_size=32",
            "--env.protocol=async_delay",
            "--env.latency_profile=full=400,macro=400,micro=19,queued=0",
            "--eval.n_episodes=1",
            f"--output_dir={tmp_path / 'eval'}",
        )
    last = str(err.value).strip().splitlines()[-1]
    assert "a call takes up to 20 control steps" in last and "chunk_size=16" in last
    assert "shorter than 16 steps of 20 ms (< 320 ms each)" in last
    assert not (tmp_path / "eval" / "eval_info.json").exists()


def test_privileged_motion_without_environment_state_is_refused_at_startup(tmp_path, synthetic_dataset):
    with pytest.raises(AssertionError) as err:
        run_cli(
            "lerobot-train",
            "--policy.type=tidal",
            "--policy.motion_source=privileged",
            "--dataset.repo_id=local/synthetic",
            f"--dataset.root={synthetic_dataset}",
            *TRAIN_FLAGS,
            "--num_workers=0",
            f"--output_dir={tmp_path / 'out'}",
        )
    assert "motion_source='privileged' reads `observation.environment_state`" in str(err.value)
    assert "step:" not in str(err.value)  # refused before the first training step


def test_the_reproduction_runs_from_outside_the_repository(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "reproduction", "--help"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "--preset" in proc.stdout
