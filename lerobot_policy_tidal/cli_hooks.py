"""Small wrappers around lerobot and draccus, installed when the plugin is imported, so that bad input to
`lerobot-train` / `lerobot-eval` / `lerobot-rollout` ends in the plugin's own one-line message.

Why wrappers: lerobot's CLIs parse with draccus and load checkpoints in lerobot code that the plugin cannot
change; lerobot imports the plugin before it parses (plugin discovery). Each wrapper
- calls the wrapped function unchanged for valid input and only adds a check or a clearer error;
- is installed at most once (marked with `_tidal_hook`);
- checks the name and signature of what it wraps against LeRobot WRITTEN_FOR and fails, naming itself and the
  installed LeRobot, where they changed (`HookSignatureError`).

docs/reliability.md tables the wrappers and lists the messages.
"""

from __future__ import annotations

import functools
import inspect
import logging
import sys
import typing
from pathlib import Path

from lerobot_policy_tidal.checks import (
    CheckpointError,
    check_checkpoint_path,
    check_input_features,
    check_training_paths,
    hub_checkpoint_error,
)
from lerobot_policy_tidal.repo_ids import is_hub_repo_id

WRITTEN_FOR = ">=0.7.1,<0.8"  # the LeRobot versions whose functions the wrappers below are written against
OWN_PACKAGES = ("lerobot_policy_tidal", "gym_intercept")
# LeRobot configs whose own __post_init__ messages draccus would bury the same way (lerobot-rollout's).
SURFACED_LEROBOT_CONFIGS = ("lerobot.rollout.configs.RolloutConfig",)

VIDEO_BACKEND_NOTE = (
    "Video decoding uses pyav: torchcodec is installed but cannot load FFmpeg 4-8 shared libraries (on "
    "Debian "
    "12: "
    "apt-get install libavutil57 libavcodec59 libavformat59 libavdevice59 libavfilter8 libswscale6 "
    "libswresample4). "
    "Pass --dataset.video_backend=pyav to choose pyav explicitly."
)


SERVER_SCRIPT = "lerobot.scripts.lerobot_policy_server"  # lerobot-policy-server's module


def install() -> None:
    """Install every wrapper of this module once (plugin import runs it); see the module docstring."""
    _surface_config_errors()
    _check_training_inputs_before_the_first_step()
    _check_checkpoints_before_loading()
    _check_the_server_checkpoint_path()
    _check_the_server_action_shape()
    _check_features_when_building_the_policy()
    _render_the_tidal_model_card()
    _check_the_rollout_rate()
    _shorten_torchcodec_warning()


def _mark(fn):
    fn._tidal_hook = True
    return fn


class HookSignatureError(RuntimeError):
    """A function a wrapper is written for is gone from the installed LeRobot, or takes other parameters."""


def _wrappable(original, where: str, parameters: tuple[str, ...], hook: str):
    """`original`, checked: None where it is already wrapped; a HookSignatureError where it is missing or its
    first parameters are not `parameters`."""
    if getattr(original, "_tidal_hook", False):
        return None
    found = None if original is None else tuple(inspect.signature(original).parameters)
    if found is None or found[: len(parameters)] != parameters:
        import lerobot

        has = "no such function" if found is None else f"({', '.join(found)})"
        raise HookSignatureError(
            f"lerobot_policy_tidal's {hook} wraps {where}({', '.join(parameters)}) as in LeRobot "
            f"{WRITTEN_FOR}; the "
            f"installed LeRobot {getattr(lerobot, '__version__', '?')} has {has}. Install a LeRobot "
            f"{WRITTEN_FOR} or a "
            "lerobot_policy_tidal written for this one (docs/reliability.md lists every wrapper)."
        )
    return original


def _surface_config_errors() -> None:
    """draccus turns a ValueError raised by a config's __post_init__ into "Couldn't instantiate class X using
    the given arguments." and drops the message (draccus.parsers.decoding.decode_dataclass). For the plugin's
    own configs (TidalConfig, InterceptEnvConfig), lerobot-rollout's RolloutConfig and the plugin's
    call-pattern check the wrapper re-raises it as a DecodingError carrying the config's message, which
    lerobot's parser prints as `error: ...` before exiting with status 1."""
    try:
        from draccus.parsers import decoding
        from draccus.utils import DecodingError, ParsingError
    except ImportError:
        return
    original = _wrappable(
        getattr(decoding, "decode_dataclass", None),
        "draccus.parsers.decoding.decode_dataclass",
        ("cls", "d", "path"),
        "parser hook",
    )
    if original is None:
        return

    @_mark
    @functools.wraps(original)
    def decode_dataclass(cls, d, path=()):
        try:
            return original(cls, d, path)
        except DecodingError:
            raise
        except ParsingError as e:
            cause = e.__cause__
            origin = typing.get_origin(cls) or cls
            module = getattr(origin, "__module__", "")
            own = (
                module.split(".")[0] in OWN_PACKAGES
                or f"{module}.{origin.__name__}" in SURFACED_LEROBOT_CONFIGS
            )
            if own and isinstance(cause, (ValueError, TypeError)):
                raise DecodingError(tuple(path), str(cause)) from cause
            raise

    decoding.decode_dataclass = decode_dataclass
    decoding.get_decoding_fn.cache_clear()  # cached partials hold the unwrapped function


def _check_checkpoints_before_loading() -> None:
    """`PreTrainedConfig.from_pretrained` is where `--policy.path` is first read (lerobot-eval: while parsing;
    lerobot-train: in TrainPipelineConfig.validate). A local path that does not exist is otherwise reported as
    an invalid Hub repo id, and a truncated model.safetensors as a header error naming no file."""
    from lerobot.configs.policies import PreTrainedConfig

    bound = PreTrainedConfig.__dict__.get("from_pretrained")
    original = _wrappable(
        getattr(bound, "__func__", None),
        "lerobot.configs.policies.PreTrainedConfig.from_pretrained",
        ("cls", "pretrained_name_or_path"),
        "checkpoint hook",
    )
    if original is None:
        return

    @_mark
    @functools.wraps(original)
    def from_pretrained(cls, pretrained_name_or_path, *args, **kwargs):
        if check_checkpoint_path(pretrained_name_or_path):
            return original(cls, pretrained_name_or_path, *args, **kwargs)
        try:
            return original(cls, pretrained_name_or_path, *args, **kwargs)
        except OSError as e:  # the Hub download: not found, offline, no connection
            raise hub_checkpoint_error(str(pretrained_name_or_path), e) from e

    PreTrainedConfig.from_pretrained = classmethod(from_pretrained)


def _check_the_server_checkpoint_path() -> None:
    """`lerobot-policy-server` resolves its YAML's `model.repo_or_path` with `resolve_artifact`, which takes
    any path that is not a local directory for a Hub repo id: a checkpoint path copied from another machine
    ends in an HFValidationError about repo id syntax. The wrapper names the path and the fix first. The
    server imports that module before it loads plugins; elsewhere it is left unimported (it pulls in
    Zenoh)."""
    deployment = sys.modules.get("lerobot.remote_inference.deployment")
    if deployment is None:
        return
    original = _wrappable(
        getattr(deployment, "resolve_artifact", None),
        "lerobot.remote_inference.deployment.resolve_artifact",
        ("repo_or_path", "revision"),
        "server checkpoint hook",
    )
    if original is None:
        return

    @_mark
    @functools.wraps(original)
    def resolve_artifact(repo_or_path, revision):
        text = str(repo_or_path)
        if not Path(text).expanduser().exists() and not is_hub_repo_id(text):
            raise CheckpointError(
                f"model.repo_or_path={text} in the server config does not exist on this machine (and is not "
                "a "
                "Hub "
                "repo id): copy the checkpoint's pretrained_model directory here and point "
                "model.repo_or_path "
                "at "
                "it, or name a Hub repo id."
            )
        return original(repo_or_path, revision)

    deployment.resolve_artifact = resolve_artifact


def _check_the_server_action_shape() -> None:
    """`lerobot-policy-server` compares its YAML's `action_feature` with the checkpoint's action only after
    loading the policy, and says "Canonical action feature differs from policy output_features." naming
    neither shape. The wrapper reads the checkpoint's config.json first and names both, for any policy type.
    Installed where the server has imported lerobot.remote_inference.deployment, as the checkpoint-path
    hook; the server script binds the function by name before it loads plugins, so every binding of it in a
    loaded LeRobot module is replaced."""
    deployment = sys.modules.get("lerobot.remote_inference.deployment")
    if deployment is None:
        return
    original = _wrappable(
        getattr(deployment, "load_deployment", None),
        "lerobot.remote_inference.deployment.load_deployment",
        ("cfg",),
        "server action hook",
    )
    if original is None:
        return

    @_mark
    @functools.wraps(original)
    def load_deployment(cfg):
        import json

        config_file = Path(str(cfg.model.repo_or_path)).expanduser() / "config.json"
        served = None if cfg.action_feature is None else list(cfg.action_feature.shape)
        try:
            saved = (
                json.loads(config_file.read_text()) if served is not None and config_file.is_file() else {}
            )
        except (UnicodeDecodeError, json.JSONDecodeError):
            saved = {}  # a corrupt config.json is named by the checkpoint hook, when LeRobot reads it
        trained = saved.get("output_features", {}).get("action", {}).get("shape")
        if trained is not None and list(trained) != served:
            raise ValueError(
                f"The server config's action_feature has shape {served}, and the checkpoint "
                f"{config_file.parent} outputs actions of shape {list(trained)} (output_features.action "
                f"in its config.json): give action_feature the shape {list(trained)} with one name per "
                "component (python -m lerobot_policy_tidal.cli.server_config writes it for a TIDAL "
                "checkpoint), or serve a checkpoint trained on this robot's actions."
            )
        return original(cfg)

    for module in ("lerobot.remote_inference.deployment", "lerobot.remote_inference", SERVER_SCRIPT):
        if getattr(sys.modules.get(module), "load_deployment", None) is original:
            setattr(sys.modules[module], "load_deployment", load_deployment)


def _check_features_when_building_the_policy() -> None:
    """`make_policy` (lerobot.policies.factory) compares only camera names of the checkpoint with the env's or
    dataset's features, right after building the policy. For a TIDAL config the wrapper first compares the
    shapes recorded in `input_features` and requires every key the policy reads. lerobot skips this call when
    `--rename_map` is given."""
    from lerobot.policies import factory

    original = _wrappable(
        getattr(factory, "validate_visual_features_consistency", None),
        "lerobot.policies.factory.validate_visual_features_consistency",
        ("cfg", "features"),
        "feature hook",
    )
    if original is None:
        return

    @_mark
    @functools.wraps(original)
    def validate_visual_features_consistency(cfg, features):
        from lerobot_policy_tidal.configuration_tidal import TidalConfig

        if isinstance(cfg, TidalConfig):
            check_input_features(cfg, features)
        return original(cfg, features)

    factory.validate_visual_features_consistency = validate_visual_features_consistency


def _check_training_inputs_before_the_first_step() -> None:
    """lerobot-train validates its config (TrainPipelineConfig.validate) before it loads the dataset or builds
    the policy. For a TIDAL run the wrapper then also refuses an output_dir that cannot be written (lerobot
    would train and die at the first checkpoint) and a dataset a stopped collector left unfinished (lerobot
    would end in a Hub-offline error naming no cause), each naming the fix (checks.check_training_paths)."""
    from lerobot.configs.train import TrainPipelineConfig

    original = _wrappable(
        TrainPipelineConfig.__dict__.get("validate"),
        "lerobot.configs.train.TrainPipelineConfig.validate",
        ("self",),
        "training-input hook",
    )
    if original is None:
        return

    @_mark
    @functools.wraps(original)
    def validate(self) -> None:
        original(self)
        from lerobot_policy_tidal.configuration_tidal import TidalConfig

        if isinstance(self.policy, TidalConfig):
            check_training_paths(self.output_dir, getattr(self.dataset, "root", None))

    TrainPipelineConfig.validate = validate


def _render_the_tidal_model_card() -> None:
    """`publish_trained_model` (lerobot-train --policy.push_to_hub=true) renders every policy's card with one
    free function and validates it against a fixed huggingface.co; for a TIDAL config the wrapper returns
    TIDAL's card, validated against HF_ENDPOINT (hub.generate_model_card)."""
    from lerobot.common import train_utils

    original = _wrappable(
        getattr(train_utils, "generate_model_card", None),
        "lerobot.common.train_utils.generate_model_card",
        ("model_cfg", "cfg", "dataset_meta"),
        "model-card hook",
    )
    if original is None:
        return

    @_mark
    @functools.wraps(original)
    def generate_model_card(model_cfg, cfg=None, dataset_meta=None):
        from lerobot_policy_tidal.configuration_tidal import TidalConfig
        from lerobot_policy_tidal.hub import generate_model_card as tidal_card

        if isinstance(model_cfg, TidalConfig):
            return tidal_card(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
        return original(model_cfg, cfg=cfg, dataset_meta=dataset_meta)

    train_utils.generate_model_card = generate_model_card


def _check_the_rollout_rate() -> None:
    """`lerobot-rollout` reads `--policy.path` in RolloutConfig.__post_init__ and runs its loop at `--fps` (30
    by default). A TIDAL policy counts its chunk, N and deployment latency in control steps at
    `deployment_fps`, the rate of its training data: the wrapper refuses another `--fps` before anything
    connects (the parser hook prints it as `error: ...`). lerobot-rollout imports that module before it loads
    plugins; elsewhere it is left unimported."""
    configs = sys.modules.get("lerobot.rollout.configs")
    if configs is None:
        return
    RolloutConfig = configs.RolloutConfig  # noqa: N806

    original = _wrappable(
        RolloutConfig.__dict__.get("__post_init__"),
        "lerobot.rollout.configs.RolloutConfig.__post_init__",
        ("self",),
        "rollout-rate hook",
    )
    if original is None:
        return

    @_mark
    @functools.wraps(original)
    def __post_init__(self) -> None:
        original(self)
        from lerobot_policy_tidal.checks import check_rollout_rate
        from lerobot_policy_tidal.configuration_tidal import TidalConfig

        if isinstance(self.policy, TidalConfig):
            check_rollout_rate(self.policy, self.fps)

    RolloutConfig.__post_init__ = __post_init__


class _TorchcodecNote(logging.Filter):
    """lerobot logs the whole torchcodec load traceback (about 200 lines, one per FFmpeg version tried) each
    time it picks a default video backend on a machine without FFmpeg's shared libraries. The filter replaces
    it with one line, once per process."""

    shown = False

    def filter(self, record: logging.LogRecord) -> bool:
        if "'torchcodec' is installed but cannot" not in str(record.msg):
            return True
        if self.shown:
            return False
        self.shown = True
        record.msg, record.args, record.exc_info = VIDEO_BACKEND_NOTE, (), None
        return True


def _shorten_torchcodec_warning() -> None:
    logger = logging.getLogger("lerobot.utils.import_utils")
    if not any(isinstance(f, _TorchcodecNote) for f in logger.filters):
        logger.addFilter(_TorchcodecNote())
