"""Write the `lerobot-policy-server` YAML that serves a TIDAL checkpoint to `intercept_sim`, and print both
commands (the benchmark's simulated robot: needs the `sim` extra, lerobot_env_intercept).

    python -m lerobot_policy_tidal.cli.server_config --checkpoint DIR [--out server.yaml] [--port 7447] \\
        [--deployment tidal-intercept] [--n-action-steps K] [--device cpu]
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import shlex
import sys
from pathlib import Path

from chunk_timing import CONTROL
from gym_intercept.lerobot_config import CAMERA_KEY as CAMERA_FEATURE
from gym_intercept.lerobot_config import SEMANTICS
from gym_intercept.sim_robot import ACTION_KEYS, STATE_KEYS
from gym_intercept.tiers import TIERS

from lerobot_policy_tidal.inference_schedule import InferenceSchedule

ACTION_FPS = CONTROL.fps  # intercept_sim's physics and the collected data
DEFAULT_PORT = 7447
# The client requests when about one tick of the slice is left and appends the reply: each request then
# executes the whole served slice, which is what TIDAL's schedule counts it as (LeRobot's aligned default
# requests every tick).
SCHEDULE_FLAGS = ("--inference.chunk_merge=append", f"--inference.refill_seconds={CONTROL.dt:g}")
# one Zenoh key segment, as LeRobot checks it
DEPLOYMENT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")


class ServerConfigError(ValueError):
    """A checkpoint or an option that cannot be served to intercept_sim; the message names the field and the
    fix."""


def load_checkpoint_config(checkpoint: Path):
    """The TidalConfig of a local pretrained_model directory."""
    import draccus
    from lerobot.configs import PreTrainedConfig

    from lerobot_policy_tidal.checks import CheckpointError, check_checkpoint_path
    from lerobot_policy_tidal.configuration_tidal import TidalConfig

    if not checkpoint.exists():
        raise ServerConfigError(
            f"--checkpoint {checkpoint} does not exist: pass the local pretrained_model directory "
            "of a training run (OUTPUT_DIR/checkpoints/last/pretrained_model)."
        )
    try:
        check_checkpoint_path(checkpoint)
    except CheckpointError as e:
        raise ServerConfigError(f"--checkpoint: {e}") from e
    try:
        config = PreTrainedConfig.from_pretrained(checkpoint)
    except (ValueError, TypeError, OSError, draccus.utils.ParsingError) as e:
        raise ServerConfigError(
            f"--checkpoint {checkpoint}: its config.json does not load ({e}); pass a checkpoint "
            "written by lerobot-train with this version of lerobot_policy_tidal."
        ) from e
    if not isinstance(config, TidalConfig):
        raise ServerConfigError(
            f"--checkpoint {checkpoint} is a {config.type!r} policy; this tool writes the "
            "server config of a TIDAL checkpoint (config.json type 'tidal')."
        )
    return config


def served_features(config) -> list[dict]:
    """The server's observation features: exactly `config.read_keys`, as intercept_sim's remote rollout sends
    them.

    LeRobot 0.7.1's remote rollout packs every float robot feature into `observation.state` and sends only
    that and the camera frames, so a checkpoint that reads the contact or the environment state cannot be
    served."""
    separate = [key for key in config.read_keys if key not in (*config.visual_keys, "observation.state")]
    if separate:
        raise ServerConfigError(
            f"This checkpoint (motion_source='{config.motion_source}', contact_key={config.contact_key!r}) "
            "reads "
            f"{separate}, which LeRobot's remote rollout cannot send (it packs every float robot feature "
            "into "
            "observation.state): serve a model trained with --policy.motion_source=none, or with "
            "--policy.motion_source=predicted --policy.contact_key=null."
        )
    if config.visual_keys != [CAMERA_FEATURE]:
        raise ServerConfigError(
            f"This checkpoint's cameras are {config.visual_keys}; intercept_sim sends one camera, "
            f"{CAMERA_FEATURE}: train on data from gym_intercept.collect, which records it under that name."
        )
    state = tuple(config.input_features["observation.state"].shape)
    if state != (len(STATE_KEYS),):
        raise ServerConfigError(
            f"This checkpoint's observation.state has shape {list(state)}; intercept_sim reports "
            f"{len(STATE_KEYS)} floats {list(STATE_KEYS)}: train on gym_intercept data."
        )
    action = tuple(config.action_feature.shape)
    if action != (len(ACTION_KEYS),):
        raise ServerConfigError(
            f"This checkpoint's action has shape {list(action)}; intercept_sim takes "
            f"{len(ACTION_KEYS)} values {list(ACTION_KEYS)}: train on gym_intercept data."
        )
    channels, height, width = config.input_features[CAMERA_FEATURE].shape
    return [
        {
            "name": CAMERA_FEATURE,
            "shape": [height, width, channels],
            "dtype": "uint8",
            "kind": "rgb",
            "semantics": SEMANTICS,
        },
        {
            "name": "observation.state",
            "shape": [len(STATE_KEYS)],
            "dtype": "float32",
            "kind": "tensor",
            "names": list(STATE_KEYS),
            "semantics": SEMANTICS,
        },
    ]


def check_n_action_steps(config, steps: int | None) -> None:
    """`execution.n_action_steps` replaces the checkpoint's N on the server (its config validation runs
    again)."""
    if steps is None:
        return
    if config.inference_schedule == InferenceSchedule.OPEN_LOOP and steps != config.chunk_size:
        raise ServerConfigError(
            f"--n-action-steps {steps}: an open_loop checkpoint executes its whole chunk (chunk_size "
            f"{config.chunk_size}) per request; leave --n-action-steps out."
        )
    try:
        dataclasses.replace(config, n_action_steps=steps)
    except ValueError as e:
        raise ServerConfigError(f"--n-action-steps {steps}: {e}") from e


def server_config(
    checkpoint: Path,
    *,
    deployment: str = "tidal-intercept",
    host: str = "127.0.0.1",
    port: int = DEFAULT_PORT,
    n_action_steps: int | None = None,
    device: str = "cpu",
    warmup_calls: int = 2,
    action_deadline_s: float = 5.0,
    idle_timeout_s: float = 10.0,
) -> dict:
    """The server config (a dict in the YAML's layout) for `checkpoint` and intercept_sim."""
    checkpoint = Path(checkpoint).expanduser().absolute()
    config = load_checkpoint_config(checkpoint)
    features = served_features(config)
    check_n_action_steps(config, n_action_steps)
    execution = {
        "supported_modes": ["chunk"],
        "action_fps": ACTION_FPS,
        "action_deadline_s": action_deadline_s,
        "idle_timeout_s": idle_timeout_s,
        "warmup_calls": warmup_calls,
    }
    if n_action_steps is not None:
        execution["n_action_steps"] = n_action_steps
    return {
        "deployment": deployment,
        "semantics": SEMANTICS,
        "robot_type": "intercept_sim",
        "model": {"repo_or_path": str(checkpoint), "device": device},
        "execution": execution,
        "zenoh": {"mode": "peer", "listen_endpoints": [f"tcp/{host}:{port}"]},
        "features": features,
        "action_feature": {
            "name": "action",
            "shape": [len(ACTION_KEYS)],
            "dtype": "float32",
            "kind": "tensor",
            "names": list(ACTION_KEYS),
            "semantics": SEMANTICS,
        },
    }


def validate(path: Path) -> None:
    """Parse the written file as lerobot-policy-server does (draccus, `ServerConfig.__post_init__`)."""
    import draccus

    try:
        from lerobot.remote_inference.configs import ServerConfig
    except ImportError as e:
        raise ServerConfigError(
            f"LeRobot's remote inference is not installed ({e}): pip install 'lerobot_policy_tidal[remote]'."
        ) from e
    try:
        draccus.parse(ServerConfig, config_path=str(path), args=[])
    except (draccus.utils.ParsingError, ValueError) as e:
        cause = e.__cause__ or e
        raise ServerConfigError(
            f"the written config is not one lerobot-policy-server accepts: {cause}"
        ) from e


def remote_inference_args(cfg: dict) -> list[str]:
    """The `--inference.*` flags that connect lerobot-rollout to this server."""
    endpoint = cfg["zenoh"]["listen_endpoints"][0]
    host = endpoint.removeprefix("tcp/").rpartition(":")[0]
    if host in ("0.0.0.0", "[::]"):  # listening on every interface: the client names the server's address
        endpoint = f"tcp/<server address>:{endpoint.rpartition(':')[2]}"
    return [
        "--inference.type=remote",
        f"--inference.endpoint={endpoint}",
        f"--inference.deployment={cfg['deployment']}",
        f"--inference.semantics={cfg['semantics']}",
    ]


def rollout_command(cfg: dict, *, task: str = "easy") -> list[str]:
    """The `lerobot-rollout` command that drives intercept_sim from this server, one request per served
    slice."""
    image_size = cfg["features"][0]["shape"][0]
    return [
        "lerobot-rollout",
        "--strategy.type=base",
        "--robot.type=intercept_sim",
        f"--robot.task={task}",
        f"--robot.image_size={image_size}",
        "--robot.float_observations=state",
        *remote_inference_args(cfg),
        *SCHEDULE_FLAGS,
        f"--fps={cfg['execution']['action_fps']:g}",
        "--duration=60",
        "--return_to_initial_position=false",
        f"--task={TIERS[task].description}",
    ]


def main(argv: list[str] | None = None) -> None:
    """The command line: write the server YAML and print the server and rollout commands."""
    parser = argparse.ArgumentParser(
        prog="python -m lerobot_policy_tidal.cli.server_config", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--checkpoint", type=Path, required=True, help="a TIDAL pretrained_model directory")
    parser.add_argument("--out", type=Path, default=Path("server.yaml"), help="the YAML to write")
    parser.add_argument("--deployment", default="tidal-intercept", help="the name clients connect to")
    parser.add_argument("--host", default="127.0.0.1", help="address the server listens on")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port the server listens on")
    parser.add_argument(
        "--n-action-steps",
        type=int,
        default=None,
        help="actions the server sends per request (execution.n_action_steps; default: the "
        "checkpoint's N, or chunk_size for open_loop). A reply must arrive within this many "
        f"{CONTROL.period_ms:g} ms ticks of its observation (the client's queue runs dry, or its aligned "
        "merge "
        "drops the reply): raise it when the turnaround is longer (docs/deployment.md)",
    )
    parser.add_argument("--device", default="cpu", help="model.device on the server (cpu, cuda, ...)")
    parser.add_argument(
        "--warmup-calls", type=int, default=2, help="predictions before the server reports ready"
    )
    args = parser.parse_args(argv)
    try:
        if not 0 < args.port < 65536:
            raise ServerConfigError(f"--port {args.port}: pass a TCP port in 1..65535.")
        if not DEPLOYMENT_NAME.fullmatch(args.deployment):
            raise ServerConfigError(
                f"--deployment {args.deployment!r}: use letters, digits, '_', '.' and '-' "
                "(first a letter or digit, at most 128), e.g. tidal-intercept."
            )
        if args.warmup_calls < 1:
            raise ServerConfigError(f"--warmup-calls {args.warmup_calls}: the server needs at least 1.")
        cfg = server_config(
            args.checkpoint,
            deployment=args.deployment,
            host=args.host,
            port=args.port,
            n_action_steps=args.n_action_steps,
            device=args.device,
            warmup_calls=args.warmup_calls,
        )
        import tempfile

        import yaml

        text = yaml.safe_dump(cfg, sort_keys=False)
        with tempfile.TemporaryDirectory() as tmp:  # written only once the server's parser accepts it
            (Path(tmp) / "server.yaml").write_text(text)
            validate(Path(tmp) / "server.yaml")
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    except ServerConfigError as e:
        sys.exit(f"error: {e}")
    print(
        f"Wrote {args.out}. Serve it, wait for 'Policy server ready', then roll out:\n"
        f"  lerobot-policy-server --config_path={shlex.quote(str(args.out))}\n"
        f"  {shlex.join(rollout_command(cfg))}"
    )


if __name__ == "__main__":
    main()
