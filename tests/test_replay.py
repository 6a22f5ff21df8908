"""One fixed checkpoint on fixed episode seeds through `lerobot-eval`, non-paused: the episode seeds, each
call's held steps, how each episode ended and its outcome equal a recorded file. What must not change when
LeRobot or the env's plumbing changes: paired episode seeds, the held-step log, freeze-after-episode-end,
replay.

Record anew (only when a change of these is intended, and say so in the commit):
    TIDAL_RECORD_REPLAY=1 python -m pytest tests/test_replay.py
"""

import json
import os
from pathlib import Path

from helpers.cli import run_cli

FIXTURES = Path(__file__).parent / "fixtures" / "replay"
CHECKPOINT = FIXTURES / "checkpoint"  # a 5-step tiny TIDAL (motion_source=none) from tests/helpers/cli.py
RECORDED = FIXTURES / "recorded.json"


def test_a_fixed_checkpoint_replays_the_recorded_episodes(tmp_path):
    held_log, out = tmp_path / "held.jsonl", tmp_path / "eval"
    # Three episodes in batches of two: lerobot-eval runs whole batches, so the second batch's second env runs
    # seed 10, which it discards; a finished env stays frozen (no unseeded extra episode in the log).
    run_cli(
        "lerobot-eval",
        f"--policy.path={CHECKPOINT}",
        "--policy.device=cpu",
        "--env.type=intercept",
        "--env.task=hard",
        "--env.image_size=32",
        "--env.episode_length=45",
        "--env.protocol=non_paused",
        "--env.latency_profile=heavy",
        f"--env.held_log_path={held_log}",
        "--eval.n_episodes=3",
        "--eval.batch_size=2",
        "--seed=7",
        f"--output_dir={out}",
    )
    metrics = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]
    replay = {
        # Sorted: the env workers of one batch append their episodes in the order they finish.
        "episodes": sorted(
            (json.loads(line) for line in held_log.read_text().splitlines()), key=lambda e: e["seed"]
        ),
        "successes": metrics["successes"],
        "sum_rewards": metrics["sum_rewards"],
    }
    if os.environ.get("TIDAL_RECORD_REPLAY") == "1":
        RECORDED.write_text(json.dumps(replay, indent=1) + "\n")
    recorded = json.loads(RECORDED.read_text())
    assert replay == recorded
    assert [e["seed"] for e in recorded["episodes"]] == [
        7,
        8,
        9,
        10,
    ]  # lerobot-eval's paired seeds: seed + episode
