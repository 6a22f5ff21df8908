"""A short training run on real demonstrations still learns what it learned when its band was fixed, measured
under evaluation's inputs.

The run: 10 `easy` oracle episodes from the collector, `lerobot-train` of the demo's recipe (privileged cue,
the reproduction's small model) for 400 updates on the first 8, then `reproduction.action_error` on the 2
held-out ones, which replays them in the env built as `lerobot-eval` builds it (its observation conversion,
the env's prompt, the checkpoint's processors). The error must fall in the band of
`fixtures/learning_band.json`, fixed from three training seeds on this recipe (CPU retraining is not bit for
bit across machines, so the band is wider than the seeds' spread). Prompting the same weights with the tier's
name instead of its description (what LeRobot 0.7's env path did before the env passed its instruction) must
raise the error clearly: that is the check that this proxy sees an evaluation-side change, not only a
training-side one.
"""

import json
from pathlib import Path

import pytest
from gym_intercept.collect import collect
from helpers.cli import run_cli

from reproduction.action_error import held_out_action_error
from reproduction.presets import QUICK_MODEL

BAND = json.loads((Path(__file__).parent / "fixtures" / "learning_band.json").read_text())


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("band")
    data = collect("easy", BAND["episodes"], root / "data", seed=0, image_size=32, video=False)
    train = BAND["train_episodes"]
    run_cli(
        "lerobot-train",
        "--policy.type=tidal",
        "--policy.motion_source=privileged",
        *QUICK_MODEL,
        "--dataset.repo_id=local/band",
        f"--dataset.root={data}",
        f"--dataset.episodes={list(range(train))}",
        f"--steps={BAND['steps']}",
        "--batch_size=24",
        "--num_workers=0",
        f"--save_freq={BAND['steps']}",
        "--seed=0",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--trackio.enable=false",
        f"--output_dir={root / 'train'}",
        timeout=1200,
    )
    return root / "train" / "checkpoints" / "last" / "pretrained_model", data


def test_a_short_run_lands_in_the_committed_band(trained):
    checkpoint, data = trained
    held_out = list(range(BAND["train_episodes"], BAND["episodes"]))
    error = held_out_action_error(checkpoint, data, held_out)
    low, high = BAND["band"]
    assert low <= error <= high, (
        f"held-out action error {error:.3f} is outside the committed band [{low}, {high}] (references "
        f"{BAND['references']}): what the recipe learns, or what the policy is handed at evaluation, changed"
    )
    mis_prompted = held_out_action_error(checkpoint, data, held_out, instruction="easy")
    assert mis_prompted - error >= BAND["prompt_effect_at_least"], (error, mis_prompted)
