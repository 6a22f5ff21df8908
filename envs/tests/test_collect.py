"""The collector's LeRobotDataset (loadable, resumable after a kill) and `lerobot-eval` on the env."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import torch
from env_testing import run_lerobot

COLLECT = [
    sys.executable,
    "-m",
    "gym_intercept.collect",
    "--task",
    "easy",
    "--image-size",
    "32",
    "--seed",
    "0",
]


def _load(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/intercept_easy", root=root)


def _episode_columns(dataset, key: str) -> list[torch.Tensor]:
    column = torch.stack(list(dataset.hf_dataset[key]))
    index = torch.stack(list(dataset.hf_dataset["episode_index"]))
    return [column[index == e] for e in range(dataset.num_episodes)]


def test_collector_writes_a_dataset_lerobot_loads(intercept_dataset):
    ds = _load(intercept_dataset)
    assert ds.num_episodes == 2 and ds.fps == 50
    features = ds.meta.features
    assert features["observation.images.workspace"]["shape"] == (32, 32, 3)
    assert features["observation.images.workspace"]["names"] == ["height", "width", "channels"]
    assert features["observation.state"]["shape"] == (7,) and features["observation.environment_state"][
        "shape"
    ] == (7,)
    assert features["observation.contact"]["shape"] == (1,) and features["action"]["shape"] == (4,)
    item = ds[0]
    assert item["observation.images.workspace"].shape == (3, 32, 32)
    assert item["observation.state"].shape == (7,) and item["action"].shape == (4,)
    assert item["task"] == "Intercept the moving red cube, put it in the drawer and close the drawer."
    contact = torch.cat(_episode_columns(ds, "observation.contact"))
    assert set(contact.unique().tolist()) == {0.0, 1.0}  # the grasp shows up in the contact signal
    lengths = ds.meta.episodes["length"]
    assert all(100 < n < 400 for n in lengths)  # whole successful oracle episodes


def test_killed_collection_resumes_without_losing_or_duplicating_episodes(tmp_path, intercept_dataset):
    root = tmp_path / "easy"
    command = [*COLLECT, "--episodes", "3", "--root", str(root), "--checkpoint-every", "1"]
    state_file = root / ".collect" / "state.json"
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not (state_file.is_file() and json.loads(state_file.read_text())["episodes"] >= 1):
        assert proc.poll() is None and time.monotonic() < deadline, (
            "the collector ended before its first checkpoint"
        )
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    assert json.loads(state_file.read_text())["episodes"] < 3  # killed midway

    subprocess.run(command, check=True, capture_output=True, timeout=300)
    resumed, reference = _load(root), _load(intercept_dataset)
    assert resumed.num_episodes == 3
    assert torch.stack(list(resumed.hf_dataset["index"])).tolist() == list(range(resumed.num_frames))
    # Same base seed: the first two episodes are the ones an uninterrupted run collected.
    for key in ("action", "observation.state"):
        for got, want in zip(
            _episode_columns(resumed, key)[:2], _episode_columns(reference, key), strict=True
        ):
            assert torch.equal(got, want)
    assert json.loads(state_file.read_text())["attempts"] == [0, 1, 2]


def test_collector_refuses_a_root_collected_with_other_settings(intercept_dataset):
    proc = subprocess.run(
        [*COLLECT[:-2], "--seed", "1", "--episodes", "3", "--root", str(intercept_dataset)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode != 0 and "was collected with" in proc.stderr


def test_lerobot_eval_runs_a_trained_policy_on_the_env(tmp_path, intercept_dataset):
    """A built-in policy (tiny ACT, 2 training steps) through lerobot's own CLIs; the env is found via
    --env.discover_packages_path, under measured non-paused latency in an AsyncVectorEnv."""
    train = tmp_path / "train"
    run_lerobot(
        "lerobot-train",
        "--policy.type=act",
        "--policy.dim_model=32",
        "--policy.n_heads=2",
        "--policy.dim_feedforward=64",
        "--policy.n_encoder_layers=1",
        "--policy.n_decoder_layers=1",
        "--policy.use_vae=false",
        "--policy.chunk_size=8",
        "--policy.n_action_steps=8",
        "--policy.pretrained_backbone_weights=null",
        "--dataset.repo_id=local/intercept_easy",
        f"--dataset.root={intercept_dataset}",
        "--steps=2",
        "--batch_size=2",
        "--num_workers=0",
        "--save_freq=2",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        "--trackio.enable=false",
        f"--output_dir={train}",
    )
    out, log = tmp_path / "eval", tmp_path / "held.jsonl"
    run_lerobot(
        "lerobot-eval",
        f"--policy.path={train / 'checkpoints' / 'last' / 'pretrained_model'}",
        "--policy.device=cpu",
        "--env.discover_packages_path=gym_intercept",
        "--env.type=intercept",
        "--env.task=easy",
        "--env.image_size=32",
        "--env.episode_length=80",
        "--env.protocol=non_paused",
        "--env.latency_source=measured",
        f"--env.held_log_path={log}",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        f"--output_dir={out}",
    )
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    # Two training steps solve no episode (measured: 0 of 2); lerobot's count and the env's own log agree.
    assert overall["n_episodes"] == 2 and overall["pc_success"] == 0.0
    assert info["per_task"][0]["metrics"]["successes"] == [False, False]
    assert len(list((out / "videos").rglob("*.mp4"))) == 2
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert sorted(r["seed"] for r in records) == [1000, 1001]  # one record per episode, from two workers
    for record in records:
        assert record["end"] == "truncated"  # the env terminates an episode on success only
        assert np.sum(record["held"]) + len(record["held"]) >= 80  # truncated: the 80-step budget is used up
