"""Real-time chunking's prefix, end to end: `lerobot-eval`'s own loop (in this process, so that what the
policy is handed and what the env executes can both be read) on the real env under `async_delay`, with a
trained checkpoint and its processors.

Under `async_delay` call i's action runs in the control step after call i - 1's, and a chunk computed in call
i with delay d was observed d steps earlier, so its action j falls in the step of call i - d + j. The d
actions training-time RTC clamps (and guided RTC's frozen prefix) are the model's normalized actions; mapped
through the checkpoint's postprocessor they must be, action for action, what the env executed in calls i - d
.. i - 1, and the env's delay must be the d the policy was given.
"""

import json
import sys
from pathlib import Path

import pytest
import torch

from lerobot_policy_tidal import TidalPolicy

CHECKPOINT = Path(__file__).parent / "fixtures" / "replay" / "checkpoint"
PROFILE = (
    "full=80,macro=80,micro=19,queued=0"  # the league's async sweep at d = 4: backbone calls take 4 steps
)


def _run_lerobot_eval(monkeypatch, tmp_path, *policy_args):
    """lerobot-eval's main (its parser, hooks, env, policy, processors and rollout loop) with two spies: the
    rollout's executed actions and each chunk's RTC arguments and result."""
    from lerobot.scripts import lerobot_eval

    rollouts, chunks = [], []
    rollout = lerobot_eval.rollout

    def spy_rollout(*args, **kwargs):
        rollouts.append(rollout(*args, **kwargs))
        return rollouts[-1]

    generate = TidalPolicy.generate_chunk

    def spy_generate(self, intent, obs, flow_steps, noise=None, **rtc):
        chunk = generate(self, intent, obs, flow_steps, noise=noise, **rtc)
        chunks.append(
            {
                "delay": rtc.get("inference_delay"),
                "chunk": chunk.detach().clone(),
                "prefix": None
                if rtc.get("prev_chunk_left_over") is None
                else rtc["prev_chunk_left_over"].clone(),
            }
        )
        return chunk

    monkeypatch.setattr(lerobot_eval, "rollout", spy_rollout)
    monkeypatch.setattr(TidalPolicy, "generate_chunk", spy_generate)
    held_log = tmp_path / "held.jsonl"
    monkeypatch.setattr(
        sys,
        "argv",
        [
            "lerobot-eval",
            f"--policy.path={CHECKPOINT}",
            "--policy.device=cpu",
            *policy_args,
            f"--policy.deployment_latency={PROFILE}",
            "--policy.skip_elapsed_actions=true",
            "--env.type=intercept",
            "--env.task=easy",
            "--env.image_size=32",
            "--env.episode_length=60",
            "--env.protocol=async_delay",
            f"--env.latency_profile={PROFILE}",
            f"--env.held_log_path={held_log}",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            f"--output_dir={tmp_path / 'eval'}",
        ],
    )
    lerobot_eval.eval_main()
    (episode,) = [json.loads(line) for line in held_log.read_text().splitlines()]
    (executed,) = rollouts
    return executed["action"][0], episode["held"], chunks


def _postprocessor():
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_tidal import TidalConfig

    config = TidalConfig.from_pretrained(CHECKPOINT)
    _, post = make_pre_post_processors(config, pretrained_path=str(CHECKPOINT))
    return post


@pytest.mark.parametrize("mode,schedule", [("trained", "replan"), ("guided", "replan"), ("guided", "tidal")])
def test_the_prefix_rtc_is_handed_is_what_the_env_executed_while_the_chunk_computed(
    monkeypatch, tmp_path, mode, schedule
):
    torch.manual_seed(0)
    rtc = (
        ["--policy.rtc_training_max_delay=5", "--policy.rtc_config.mode=trained"]
        if mode == "trained"
        else ["--policy.rtc_config.max_guidance_weight=1"]
    )
    stride = 8 if schedule == "replan" else 4  # the league's RTC rows execute s = 8 actions a chunk
    executed, delays, chunks = _run_lerobot_eval(
        monkeypatch,
        tmp_path,
        f"--policy.inference_schedule={schedule}",
        f"--policy.n_action_steps={stride}",
        "--policy.rtc_config.enabled=true",
        "--policy.rtc_config.execution_horizon=8",
        *rtc,
    )
    post = _postprocessor()
    calls = [i for i in range(len(delays)) if i % stride == 0]  # the calls that computed a chunk
    assert len(chunks) == len(calls) >= 4
    assert chunks[0]["prefix"] is None  # nothing to continue in an episode's first chunk
    checked = 0
    for call, record in zip(calls[1:], chunks[1:]):
        d = record["delay"]
        assert d == delays[call] > 0, (call, d, delays[call])  # the delay the env charged this call
        env_space = torch.stack([post(record["prefix"][:, k])[0] for k in range(d)])
        torch.testing.assert_close(env_space, executed[call - d : call].to(env_space), rtol=0, atol=1e-5)
        if mode == "trained":  # clamped: the chunk's first d actions are the prefix itself
            torch.testing.assert_close(record["chunk"][:, :d], record["prefix"][:, :d])
        # and the env then executes the new chunk from its action d on
        torch.testing.assert_close(
            post(record["chunk"][:, d])[0], executed[call].to(env_space), rtol=0, atol=1e-5
        )
        checked += 1
    assert checked == len(calls) - 1
