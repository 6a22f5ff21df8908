"""VLASH's state roll-forward (`roll_forward_max_delay`): trained on chunks that start o steps after their
image with the state advanced to the command of action o - 1, and run with the state advanced to the previous
chunk's last executed command, each chunk played from its action 0."""

import pytest
import torch
from gym_intercept.env import InterceptEnv
from lerobot.utils.constants import ACTION, OBS_STATE
from test_policy import make_policy_and_data

from lerobot_policy_tidal import TidalConfig, modeling_tidal
from lerobot_policy_tidal.inference_schedule import InferenceLoop

VLASH = dict(
    roll_forward_max_delay=4,
    roll_forward_state_dims=[0],
    roll_forward_action_dims=[1],
    training_alignment="aligned",
    motion_source="none",
)


def test_a_training_chunk_starts_o_steps_after_its_image_on_the_state_its_command_has_reached(
    synthetic_dataset, monkeypatch
):
    torch.manual_seed(0)
    _, policy, dataset, pre, _ = make_policy_and_data(synthetic_dataset, **VLASH)
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    stats = LeRobotDatasetMetadata("local/synthetic", root=synthetic_dataset).stats
    batch = pre(next(iter(torch.utils.data.DataLoader(dataset, batch_size=8))))
    assert batch[ACTION].shape[1] == 16 + 4  # the window reaches the longest offset's chunk
    offsets = torch.tensor([0, 1, 2, 3, 4, 4, 1, 0])
    monkeypatch.setattr(modeling_tidal, "roll_forward_offsets", lambda *a, **k: offsets)
    seen = {}
    fuse = policy.fuse_state
    monkeypatch.setattr(policy, "fuse_state", lambda obs: seen.setdefault("state", fuse(obs)))
    loss_function = modeling_tidal.flow_matching_loss

    def spy(v, x0, x1, weights, **kwargs):
        seen["x1"] = x1
        return loss_function(v, x0, x1, weights, **kwargs)

    monkeypatch.setattr(modeling_tidal, "flow_matching_loss", spy)
    policy.forward(batch)
    state, x1 = seen["state"], seen["x1"]
    for m, o in enumerate(offsets.tolist()):
        torch.testing.assert_close(x1[m], batch[ACTION][m, o : o + 16])  # targets from t + o
        torch.testing.assert_close(state[m, 1:], batch[OBS_STATE][m, 1:])  # the other elements as recorded
        if o == 0:
            torch.testing.assert_close(state[m, 0], batch[OBS_STATE][m, 0])
            continue
        # the command of action o - 1, in the state's normalised units: raw target -> state normalisation
        raw = batch[ACTION][m, o - 1, 1] * torch.as_tensor(stats[ACTION]["std"][1]) + torch.as_tensor(
            stats[ACTION]["mean"][1]
        )
        expected = (raw - torch.as_tensor(stats[OBS_STATE]["mean"][0])) / torch.as_tensor(
            stats[OBS_STATE]["std"][0]
        )
        torch.testing.assert_close(state[m, 0], expected.float(), rtol=1e-4, atol=1e-4)


def test_the_roll_forward_map_is_saved_with_the_checkpoint(synthetic_dataset, tmp_path):
    _, policy, *_ = make_policy_and_data(synthetic_dataset, **VLASH)
    policy.save_pretrained(tmp_path)
    loaded = modeling_tidal.TidalPolicy.from_pretrained(tmp_path)
    torch.testing.assert_close(loaded.roll_forward_scale, policy.roll_forward_scale)
    torch.testing.assert_close(loaded.roll_forward_shift, policy.roll_forward_shift)
    assert not torch.equal(policy.roll_forward_scale, torch.ones(1))  # from the dataset's statistics


@pytest.mark.parametrize(
    "settings,message",
    [
        (dict(training_alignment="misaligned"), "set --policy.training_alignment=aligned"),
        (
            dict(deployment_latency="orin", skip_elapsed_actions=True),
            "play from action 0; turn skip_elapsed_actions off",
        ),
        (dict(roll_forward_state_dims=[0, 1]), "must pair state and action elements one to one"),
    ],
)
def test_settings_the_roll_forward_cannot_run_with_are_refused(settings, message):
    with pytest.raises(ValueError, match=message):
        TidalConfig(device="cpu", **{**VLASH, "training_alignment": "aligned", **settings})


def test_a_chunk_is_computed_on_the_state_the_previous_chunks_last_executed_command_reaches():
    """Asynchronous chunking (replan, 8 actions a chunk) with a 4-step call under `async_delay`, in the real
    env: each chunk after the first is computed on its observation (4 steps old) rolled forward by the action
    the env executed in the control step just before the chunk takes over, and played from its action 0."""
    profile = "full=80,macro=80,micro=20,queued=0"
    config = TidalConfig(
        device="cpu", inference_schedule="replan", n_action_steps=8, deployment_latency=profile
    )
    chunks, rolled = [], []

    def generate(intent, obs, flow_steps, **rtc):
        chunk = torch.stack([torch.full((16,), float(len(chunks))), torch.arange(16.0)], dim=-1)[None]
        chunks.append(obs)
        return chunk

    def roll(obs, action):
        rolled.append(tuple(action[0].tolist()))
        return ("rolled", obs)

    loop = InferenceLoop(lambda obs: 0, generate, schedule="replan", **config.plan_kwargs, roll_forward=roll)
    env = InterceptEnv(
        task="easy",
        pixels=False,
        protocol="async_delay",
        latency_profile=profile,
        call_pattern=config.call_pattern,
    )
    env.reset(seed=0)
    ran = {}
    for _ in range(40):
        c, j = loop.step("obs")[0].tolist()
        info = env.step(InterceptEnv.ACTION_LOW)[4]
        ran[info["sim_steps"]] = (c, j)
    starts = sorted((step, c) for step, (c, j) in ran.items() if j == 0)
    assert [c for _, c in starts] == list(range(len(starts)))  # every chunk played from its action 0
    assert chunks[0] == "obs" and all(obs == ("rolled", "obs") for obs in chunks[1:])
    for k, (step, c) in enumerate(starts[1:], start=1):
        assert rolled[k - 1] == ran[step - 1] == (c - 1, 7), (k, step)  # the previous chunk's last action
