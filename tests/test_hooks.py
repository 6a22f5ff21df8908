"""Every LeRobot or draccus function the plugins wrap is checked when the wrapper is installed: fed a changed
signature (as a LeRobot release that renamed a parameter would), each install fails naming its wrapper and the
installed LeRobot, instead of wrapping it wrongly."""

import importlib
import sys

import pytest

from lerobot_policy_tidal import cli_hooks

# (installer, module holding the wrapped function, attribute path, wrapper's name in the message)
HOOKS = [
    ("_surface_config_errors", "draccus.parsers.decoding", "decode_dataclass", "parser hook"),
    (
        "_check_checkpoints_before_loading",
        "lerobot.configs.policies",
        "PreTrainedConfig.from_pretrained",
        "checkpoint hook",
    ),
    (
        "_check_the_server_checkpoint_path",
        "lerobot.remote_inference.deployment",
        "resolve_artifact",
        "server checkpoint hook",
    ),
    (
        "_check_the_server_action_shape",
        "lerobot.remote_inference.deployment",
        "load_deployment",
        "server action hook",
    ),
    (
        "_check_features_when_building_the_policy",
        "lerobot.policies.factory",
        "validate_visual_features_consistency",
        "feature hook",
    ),
    (
        "_check_training_inputs_before_the_first_step",
        "lerobot.configs.train",
        "TrainPipelineConfig.validate",
        "training-input hook",
    ),
    ("_render_the_tidal_model_card", "lerobot.common.train_utils", "generate_model_card", "model-card hook"),
    (
        "_check_the_rollout_rate",
        "lerobot.rollout.configs",
        "RolloutConfig.__post_init__",
        "rollout-rate hook",
    ),
]


def _changed(*args, renamed=None, **kwargs):  # a release that renamed every parameter
    raise AssertionError("never called")


@pytest.mark.parametrize("installer,module,attribute,hook", HOOKS)
def test_each_wrapper_refuses_a_changed_signature(monkeypatch, installer, module, attribute, hook):
    owner = importlib.import_module(module)
    *path, name = attribute.split(".")
    for part in path:
        owner = getattr(owner, part)
    changed = classmethod(_changed) if name == "from_pretrained" else _changed
    monkeypatch.setattr(owner, name, changed)
    with pytest.raises(
        cli_hooks.HookSignatureError,
        match=rf"{hook} wraps .*{name}\(.*installed LeRobot \S+ has "
        r"\(args, renamed, kwargs\)",
    ):
        getattr(cli_hooks, installer)()


@pytest.mark.parametrize("installer,module,attribute,hook", HOOKS)
def test_each_wrapper_is_installed_once_on_the_lerobot_it_is_written_for(installer, module, attribute, hook):
    owner = sys.modules[module] if module in sys.modules else importlib.import_module(module)
    *path, name = attribute.split(".")
    for part in path:
        owner = getattr(owner, part)
    getattr(
        cli_hooks, installer
    )()  # already installed by the plugin's import: a second install changes nothing
    wrapped = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
    assert getattr(getattr(wrapped, "__func__", wrapped), "_tidal_hook", False), (module, attribute)


def test_the_envs_call_pattern_hook_refuses_a_changed_signature(monkeypatch):
    from gym_intercept import eval_hooks
    from lerobot.configs.eval import EvalPipelineConfig

    monkeypatch.setattr(EvalPipelineConfig, "__post_init__", lambda self, strict=True: None)
    with pytest.raises(RuntimeError, match=r"written for LeRobot .* has __post_init__\(self, strict=True\)"):
        eval_hooks.install()
