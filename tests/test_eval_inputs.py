"""What a policy is handed at evaluation is what it was trained on.

Each demonstration's first frame is read from the collected LeRobotDataset, as lerobot-train's dataset reads
it, and the same state is produced by the env as lerobot-eval builds and converts it (LeRobot's `make_env`,
its vector env, `prepare_canonical_observation`, the prompt from `env.call("task_description")`), reset with
the seed the collector used for that episode. Every key a TIDAL policy reads, and the prompt, must be equal: a
mismatch here trains a policy on one input and evaluates it on another, which costs success silently.
"""

import pytest
import torch
from gym_intercept.collect import collect, episode_origins
from gym_intercept.lerobot_config import InterceptEnvConfig
from gym_intercept.tiers import TIERS
from torch.utils.data import default_collate


@pytest.fixture(scope="module")
def demonstrations(tmp_path_factory):
    """Two PNG-frame demonstrations, one of `static` and one of `easy` (two different prompts)."""
    root = collect(
        "static,easy", 2, tmp_path_factory.mktemp("inputs") / "data", seed=0, image_size=32, video=False
    )
    return root


def _episodes(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/inputs", root=root)
    starts = [int(i) for i in dataset.meta.episodes["dataset_from_index"]]
    return dataset, list(zip(starts, episode_origins(root), strict=True))


def _eval_observation(tier: str, seed: int, use_async_envs: bool) -> dict:
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import prepare_canonical_observation

    envs = make_env(InterceptEnvConfig(task=tier, image_size=32), n_envs=1, use_async_envs=use_async_envs)
    (env,) = [env for suite in envs.values() for env in suite.values()]
    try:
        observation, _ = env.reset(seed=[seed])
        assert env.metadata.get("canonical_observations"), "lerobot-eval would take another conversion path"
        observation = prepare_canonical_observation(observation)
        observation["task"] = list(env.call("task_description"))
    finally:
        env.close()
    return observation


def _policy_inputs(observation: dict) -> dict:
    """The observation entries and the prompt: what any policy on this env can read."""
    return {k: v for k, v in observation.items() if k.startswith("observation.")} | {
        "task": observation["task"]
    }


@pytest.mark.parametrize("use_async_envs", [False, True], ids=["sync", "async"])
def test_the_env_prompts_the_policy_with_the_demonstrations_task(demonstrations, use_async_envs):
    dataset, episodes = _episodes(demonstrations)
    prompts = set()
    for start, (tier, seed) in episodes:
        trained = dataset[start]["task"]
        evaluated = _eval_observation(tier, seed, use_async_envs)["task"]
        assert evaluated == [trained], (
            f"{tier}: the policy was trained on {trained!r}, evaluated on {evaluated}"
        )
        prompts.add(trained)
    assert len(prompts) == 2  # both tiers' prompts were checked


def test_a_demonstrations_first_frame_reaches_the_policy_as_in_training(demonstrations):
    dataset, episodes = _episodes(demonstrations)
    for start, (tier, seed) in episodes:
        trained = default_collate([dataset[start]])
        evaluated = _eval_observation(tier, seed, use_async_envs=False)
        trained, evaluated = _policy_inputs(trained), _policy_inputs(evaluated)
        assert (
            set(evaluated)
            == set(trained)
            >= {
                "observation.images.workspace",
                "observation.state",
                "observation.contact",
                "observation.environment_state",
                "task",
            }
        )
        assert evaluated.pop("task") == trained.pop("task")
        for key, value in trained.items():
            got = evaluated[key]
            # LeRobotDataset returns a one-entry feature (the contact) as a scalar per frame, the env as (1,).
            assert got.dtype == value.dtype == torch.float32 and got.numel() == value.numel(), key
            got = got.reshape(value.shape)
            # PNG frames decode exactly; the float entries were stored as float32
            assert torch.equal(got, value), f"{key}: max difference {float((got - value).abs().max())}"


def test_an_explicit_instruction_reaches_the_policy():
    assert InterceptEnvConfig(task="hard").instruction == TIERS["hard"].description
    from lerobot.envs.factory import make_env

    envs = make_env(InterceptEnvConfig(task="easy", image_size=32, instruction="catch it"), n_envs=2)
    (env,) = [env for suite in envs.values() for env in suite.values()]
    try:
        env.reset(seed=[0, 1])
        assert env.call("task_description") == ("catch it", "catch it")
    finally:
        env.close()


def test_a_policy_records_its_training_prompts_and_warns_once_on_another(demonstrations, caplog):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_policy_tidal import TidalConfig, TidalPolicy

    meta = LeRobotDatasetMetadata("local/inputs", root=demonstrations)
    features = dataset_to_policy_features(meta.features)
    cfg = TidalConfig(
        device="cpu",
        backbone_dim=32,
        backbone_layers=1,
        dim_model=32,
        n_head_layers=1,
        dim_feedforward=64,
        input_features={k: f for k, f in features.items() if k != "action"},
        output_features={"action": features["action"]},
    )
    policy = TidalPolicy(cfg, dataset_stats=meta.stats, dataset_meta=meta).eval()
    trained = sorted(t.description for t in (TIERS["static"], TIERS["easy"]))
    assert cfg.training_tasks == trained
    image = {"observation.images.workspace": torch.zeros(1, 3, 32, 32)}
    with caplog.at_level("WARNING", logger="lerobot_policy_tidal.modeling_tidal"):
        policy.encode_intent({**image, "task": [trained[0]]})
        assert not caplog.records  # a training prompt: silent
        for _ in range(2):
            policy.encode_intent({**image, "task": ["easy"]})
    (record,) = caplog.records  # once per prompt
    assert "prompted with 'easy', which is not among the prompts it was trained on" in record.getMessage()
    assert trained[0] in record.getMessage() and "--env.instruction" in record.getMessage()
    policy.train()
    policy.encode_intent({**image, "task": ["another"]})  # training reads the dataset's own prompts
    assert len(caplog.records) == 1
