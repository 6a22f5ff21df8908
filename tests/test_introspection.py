"""What LeRobot and draccus read off our classes by introspection: real types, not annotation strings.

A module with `from __future__ import annotations` turns every annotation into a string; code that compares
`inspect.signature(...).annotation` with a class (issubclass, `is`) then sees `"TidalConfig"`.
"""

import dataclasses
import inspect
import typing

import draccus
import pytest
from gym_intercept.lerobot_config import InterceptEnvConfig
from gym_intercept.sim_robot import InterceptSim, InterceptSimConfig
from lerobot.configs import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.robots.config import RobotConfig

from lerobot_policy_tidal import (
    TidalConfig,
    TidalPolicy,
    configuration_tidal,
    make_tidal_pre_post_processors,
    modeling_tidal,
    processor_tidal,
)


def test_policy_init_annotates_config_with_the_config_class():
    annotation = inspect.signature(TidalPolicy.__init__).parameters["config"].annotation
    assert annotation is TidalConfig
    assert issubclass(annotation, PreTrainedConfig) and TidalPolicy.config_class is TidalConfig


def test_processor_factory_signature_holds_real_types():
    params = inspect.signature(make_tidal_pre_post_processors).parameters
    assert params["config"].annotation is TidalConfig
    assert not any(isinstance(p.annotation, str) for p in params.values()), params
    # lerobot's make_pre_post_processors passes dataset_meta only to factories that declare it.
    assert list(params) == ["config", "dataset_stats"]


@pytest.mark.parametrize(
    "module",
    [
        modeling_tidal,
        configuration_tidal,
        processor_tidal,
        inspect.getmodule(InterceptEnvConfig),
        inspect.getmodule(InterceptSimConfig),
    ],
    ids=lambda m: m.__name__,
)
def test_introspected_modules_keep_annotations_evaluated(module):
    assert "annotations" not in vars(module), f"{module.__name__} has `from __future__ import annotations`"


def test_policy_methods_lerobot_calls_have_real_annotations():
    for name in ("__init__", "forward", "predict_action_chunk", "select_action"):
        params = inspect.signature(getattr(TidalPolicy, name)).parameters
        strings = {k: p.annotation for k, p in params.items() if isinstance(p.annotation, str)}
        assert not strings, (name, strings)
    # lerobot's RTC check binds predict_action_chunk(batch, inference_delay=..., prev_chunk_left_over=...).
    inspect.signature(TidalPolicy.predict_action_chunk).bind(
        None, {}, inference_delay=0, prev_chunk_left_over=None
    )


@pytest.mark.parametrize(
    "cls", [TidalConfig, InterceptEnvConfig, InterceptSimConfig], ids=lambda c: c.__name__
)
def test_config_fields_have_real_types_that_resolve(cls):
    own = vars(cls)["__annotations__"]  # fields declared by this class (lerobot's base classes are not ours)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name in own}
    assert set(fields) == set(own) and fields
    strings = {name: f.type for name, f in fields.items() if isinstance(f.type, str)}
    assert not strings, strings
    hints = typing.get_type_hints(cls)
    for name, f in fields.items():
        assert hints[name] == f.type, name


def test_tidal_config_types_hold_what_draccus_decodes():
    hints = typing.get_type_hints(TidalConfig)
    assert hints["chunk_size"] is int and hints["optimizer_betas"] == tuple[float, float]
    assert hints["intent_refresh_steps"] == int | None and hints["privileged_motion_indices"] == list[int]
    cfg = draccus.decode(
        TidalConfig,
        {
            "chunk_size": 8,
            "n_action_steps": 2,
            "optimizer_betas": [0.8, 0.9],
            "privileged_motion_indices": [0, 2],
        },
    )
    assert cfg.optimizer_betas == (0.8, 0.9) and isinstance(cfg.optimizer_betas, tuple)
    assert draccus.encode(cfg)["optimizer_betas"] == [0.8, 0.9]


def test_intercept_env_config_types_hold_what_draccus_decodes():
    hints = typing.get_type_hints(InterceptEnvConfig)
    assert hints["image_size"] is int and hints["render_size"] == int | None and hints["task"] == str | None
    env = draccus.decode(EnvConfig, {"type": "intercept", "task": "hard", "image_size": 32})
    assert type(env) is InterceptEnvConfig and env.features["pixels"].shape == (32, 32, 3)


def test_sim_robot_init_and_config_types_are_real():
    assert inspect.signature(InterceptSim.__init__).parameters["config"].annotation is InterceptSimConfig
    assert InterceptSim.config_class is InterceptSimConfig
    hints = typing.get_type_hints(InterceptSimConfig)
    assert hints["episode_steps"] == int | None and hints["wait_for_first_command"] is bool
    robot = draccus.decode(
        RobotConfig, {"type": "intercept_sim", "task": "hard", "image_size": 32, "episode_steps": 50}
    )
    assert type(robot) is InterceptSimConfig and (robot.task, robot.image_size, robot.episode_steps) == (
        "hard",
        32,
        50,
    )


def test_cli_choices_parse_through_draccus_like_lerobot_train_and_eval():
    @dataclasses.dataclass
    class Cli:  # the shape of lerobot's TrainPipelineConfig / EvalPipelineConfig: choice fields by `.type`
        policy: PreTrainedConfig | None = None
        env: EnvConfig | None = None

    cli = draccus.parse(
        config_class=Cli,
        args=[
            "--policy.type=tidal",
            "--policy.device=cpu",
            "--policy.chunk_size=8",
            "--policy.n_action_steps=2",
            "--policy.intent_refresh_steps=8",
            "--policy.optimizer_betas=[0.8,0.9]",
            "--env.type=intercept",
            "--env.task=hard",
            "--env.image_size=32",
            "--env.render_size=48",
        ],
    )
    assert type(cli.policy) is TidalConfig and type(cli.env) is InterceptEnvConfig
    assert (cli.policy.chunk_size, cli.policy.intent_refresh_steps, cli.policy.optimizer_betas) == (
        8,
        8,
        (0.8, 0.9),
    )
    assert (cli.env.task, cli.env.image_size, cli.env.render_size) == ("hard", 32, 48)


def test_lerobot_resolves_the_policy_class_and_processor_factory_by_name():
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    assert get_policy_class("tidal") is TidalPolicy
    cfg = TidalConfig(device="cpu")
    pre, post = make_pre_post_processors(cfg)  # found as processor_tidal.make_tidal_pre_post_processors
    assert [type(s).__name__ for s in post.steps] == ["UnnormalizerProcessorStep", "DeviceProcessorStep"]
