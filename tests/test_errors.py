"""Bad input explains itself: every error below ends in one line that names the field, file or feature and the
fix.

The CLI cases run this venv's `lerobot-train` / `lerobot-eval` as subprocesses, two at a time (they fail while
parsing or starting up); the other cases call the checks in-process. docs/reliability.md lists the messages.
"""

import json
import logging
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
TINY = [
    "--policy.backbone_dim=32",
    "--policy.backbone_layers=1",
    "--policy.dim_model=32",
    "--policy.n_head_layers=1",
    "--policy.dim_feedforward=64",
]
TRAIN = [
    "--steps=2",
    "--batch_size=2",
    "--num_workers=0",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--trackio.enable=false",
    *TINY,
]
NAN_AT = (1, 7)  # (episode, frame) of the NaN in the NaN dataset's observation.state


def cli(name: str, *args: str) -> tuple[int, str]:
    # About 10 s of CPU each; the generous timeout is for a machine shared with other jobs.
    proc = subprocess.run(
        [str(BIN / name), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=900,
        env=ENV,
    )
    return proc.returncode, proc.stdout


def last_line(output: str) -> str:
    return [line for line in output.splitlines() if line.strip()][-1]


NAN_FRAMES = 32  # frames per episode of the NaN dataset: longer than TIDAL's 28-frame training window


def write_nan_dataset(root: Path, episodes: int = 2, frames: int = NAN_FRAMES, nan: bool = True) -> Path:
    """32 px image, 2-d state and action; observation.state (and so action) is NaN at NAN_AT unless
    `nan=False`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.image": {
            "dtype": "image",
            "shape": (32, 32, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    }
    ds = LeRobotDataset.create("local/nan", fps=50, features=features, root=root, use_videos=False)
    for episode in range(episodes):
        for frame in range(frames):
            state = np.array([frame / frames, episode], dtype=np.float32)
            if nan and (episode, frame) == NAN_AT:
                state[0] = np.nan
            ds.add_frame(
                {
                    "observation.image": np.full((32, 32, 3), 7 * frame, np.uint8),
                    "observation.state": state,
                    "action": state + 0.1,
                    "task": "reach",
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Every CLI case, started as soon as its inputs exist; {case: (returncode, output)} plus the paths
    used."""
    tmp = tmp_path_factory.mktemp("errors")
    pool = ThreadPoolExecutor(max_workers=2)
    jobs = {
        "train_policy_field": pool.submit(
            cli,
            "lerobot-train",
            "--policy.type=tidal",
            "--policy.n_action_steps=32",
            "--dataset.repo_id=local/none",
            *TRAIN,
            f"--output_dir={tmp / 'o1'}",
        ),
        "eval_env_field": pool.submit(
            cli,
            "lerobot-eval",
            "--policy.type=tidal",
            "--env.type=intercept",
            "--env.task=medium",
            f"--output_dir={tmp / 'o2'}",
        ),
        "eval_missing_path": pool.submit(
            cli,
            "lerobot-eval",
            f"--policy.path={tmp / 'no_such_run'}",
            "--env.type=intercept",
            f"--output_dir={tmp / 'o3'}",
        ),
    }
    nan_root = write_nan_dataset(tmp / "nan")
    short_root = write_nan_dataset(tmp / "short", frames=16, nan=False)  # episodes shorter than the window
    mounts = []
    jobs["train_nan"] = pool.submit(
        cli,
        "lerobot-train",
        "--policy.type=tidal",
        "--dataset.repo_id=local/nan",
        f"--dataset.root={nan_root}",
        *TRAIN,
        f"--output_dir={tmp / 'o4'}",
    )
    data = tmp / "easy"
    collect = subprocess.run(
        [
            sys.executable,
            "-m",
            "gym_intercept.collect",
            "--task",
            "easy",
            "--episodes",
            "2",
            "--root",
            str(data),
            "--image-size",
            "32",
            "--no-video",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env=ENV,
    )
    assert collect.returncode == 0, collect.stderr[-3000:]
    healthy = cli(
        "lerobot-train",
        "--policy.type=tidal",
        "--dataset.repo_id=local/easy",
        f"--dataset.root={data}",
        *TRAIN,
        f"--output_dir={tmp / 'healthy'}",
    )
    assert healthy[0] == 0, healthy[1][-4000:]
    checkpoint = tmp / "healthy" / "checkpoints" / "last" / "pretrained_model"
    corrupt = tmp / "corrupt"
    shutil.copytree(checkpoint, corrupt)
    weights = corrupt / "model.safetensors"
    os.truncate(weights, weights.stat().st_size // 2)
    eval_args = ["--env.type=intercept", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu"]
    jobs["eval_corrupt"] = pool.submit(
        cli, "lerobot-eval", f"--policy.path={corrupt}", *eval_args, f"--output_dir={tmp / 'o6'}"
    )
    jobs["eval_image_size"] = pool.submit(
        cli,
        "lerobot-eval",
        f"--policy.path={checkpoint}",
        "--env.image_size=64",
        *eval_args,
        f"--output_dir={tmp / 'o7'}",
    )
    # Weights whose bytes are NaN (0xFF...) with the header intact.
    nan_weights = tmp / "nan_weights"
    shutil.copytree(checkpoint, nan_weights)
    with open(nan_weights / "model.safetensors", "r+b") as f:
        f.seek(-4096, os.SEEK_END)
        f.write(b"\xff" * 4096)
    jobs["eval_nan_weights"] = pool.submit(
        cli, "lerobot-eval", f"--policy.path={nan_weights}", *eval_args, f"--output_dir={tmp / 'o8'}"
    )
    # One flipped bit in a weight: the lowest mantissa bit of the file's last float32, a finite number still.
    flipped = tmp / "flipped_bit"
    shutil.copytree(checkpoint, flipped)
    with open(flipped / "model.safetensors", "r+b") as f:
        f.seek(-4, os.SEEK_END)
        low = f.read(1)[0]
        f.seek(-4, os.SEEK_END)
        f.write(bytes([low ^ 0x01]))
    jobs["eval_flipped_bit"] = pool.submit(
        cli, "lerobot-eval", f"--policy.path={flipped}", *eval_args, f"--output_dir={tmp / 'o8b'}"
    )
    # A dataset a killed collector left: its files, without the episode index it writes when it finishes.
    unfinished = tmp / "unfinished"
    shutil.copytree(data, unfinished)
    shutil.rmtree(unfinished / "meta" / "episodes")
    jobs["train_unfinished"] = pool.submit(
        cli,
        "lerobot-train",
        "--policy.type=tidal",
        "--dataset.repo_id=local/u",
        f"--dataset.root={unfinished}",
        *TRAIN,
        f"--output_dir={tmp / 'o9'}",
    )
    (tmp / "a_file").write_text("")
    jobs["train_output_under_a_file"] = pool.submit(
        cli,
        "lerobot-train",
        "--policy.type=tidal",
        "--dataset.repo_id=local/easy",
        f"--dataset.root={data}",
        *TRAIN,
        f"--output_dir={tmp / 'a_file' / 'out'}",
    )
    jobs["train_short_episodes"] = pool.submit(
        cli,
        "lerobot-train",
        "--policy.type=tidal",
        "--dataset.repo_id=local/short",
        f"--dataset.root={short_root}",
        *TRAIN,
        f"--output_dir={tmp / 'o10'}",
    )
    # A checkpoint whose action has another size than the env's (its config.json says 14).
    wide = tmp / "wide_action"
    shutil.copytree(checkpoint, wide)
    config = json.loads((wide / "config.json").read_text())
    config["output_features"]["action"]["shape"] = [14]
    (wide / "config.json").write_text(json.dumps(config))
    jobs["eval_action_size"] = pool.submit(
        cli, "lerobot-eval", f"--policy.path={wide}", *eval_args, f"--output_dir={tmp / 'o11'}"
    )
    jobs["train_latency_value"] = pool.submit(
        cli,
        "lerobot-train",
        "--policy.type=tidal",
        "--policy.deployment_latency=full=abc",
        "--dataset.repo_id=local/none",
        *TRAIN,
        f"--output_dir={tmp / 'o12'}",
    )
    jobs["rollout_no_policy"] = pool.submit(
        cli, "lerobot-rollout", "--robot.type=intercept_sim", "--inference.type=sync", "--duration=1"
    )
    for name, options in (("ro", "ro,size=4m"), ("full", "size=1m")):
        mount = tmp / f"mount_{name}"
        mount.mkdir()
        if subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(mount)]).returncode == 0:
            mounts.append(mount)
            jobs[f"train_output_{name}"] = pool.submit(
                cli,
                "lerobot-train",
                "--policy.type=tidal",
                "--dataset.repo_id=local/easy",
                f"--dataset.root={data}",
                *TRAIN,
                f"--output_dir={mount / 'out'}",
            )
    results = {case: job.result() for case, job in jobs.items()}
    pool.shutdown()
    for mount in mounts:
        subprocess.run(["umount", str(mount)])
    results.update(
        healthy=healthy,
        collect=(collect.returncode, collect.stdout + collect.stderr),
        paths={
            "checkpoint": checkpoint,
            "corrupt": corrupt,
            "nan": nan_root,
            "missing": tmp / "no_such_run",
            "nan_weights": nan_weights,
            "flipped": flipped,
            "unfinished": unfinished,
            "a_file": tmp / "a_file",
            "mount_ro": tmp / "mount_ro",
        },
    )
    return results


# Through the real CLIs ------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["healthy", "collect"])
def test_healthy_runs_print_no_library_traceback(runs, case):
    output = runs[case][1]
    assert "Traceback" not in output, output[max(0, output.find("Traceback") - 300) :][:4000]
    torchcodec = [line for line in output.splitlines() if "torchcodec" in line]
    assert len(torchcodec) <= 1  # at most the one-line note naming the video backend
    assert all("Video decoding uses pyav" in line for line in torchcodec)


@pytest.mark.parametrize(
    "case, message",
    [
        (
            "train_policy_field",
            "PreTrainedConfig: TidalConfig.n_action_steps (32) must not exceed chunk_size (16)",
        ),
        ("eval_env_field", "error: `env`: Unknown interception tier task='medium'; choose one of"),
        ("eval_missing_path", "error: Checkpoint path {missing} does not exist (and is not a Hub repo id)"),
        ("eval_corrupt", "error: Checkpoint file {corrupt}/model.safetensors is corrupt (truncated:"),
        (
            "eval_image_size",
            "The policy was trained on observation.images.workspace of shape (3, 32, 32) (input_features in "
            "its config.json), but the env or dataset provides (3, 64, 64). Evaluate with the "
            "observations it was trained on (for gym_intercept: --env.image_size=32)",
        ),
        (
            "train_nan",
            "Dataset statistics of observation.state are not finite (NaN or inf in min, max, mean, std",
        ),
        ("eval_nan_weights", "Checkpoint file {nan_weights}/model.safetensors holds NaN or inf in"),
        (
            "eval_flipped_bit",
            "Checkpoint file {flipped}/model.safetensors: 1 tensor(s) differ from the checksums "
            "recorded when it was saved",
        ),
        (
            "train_unfinished",
            "--dataset.root={unfinished} is unfinished: it has meta/info.json but no meta/episodes/",
        ),
        ("train_output_under_a_file", "--output_dir={a_file}/out lies under {a_file}, which is a file"),
        (
            "train_short_episodes",
            "The dataset's episodes are 16-16 frames long (median 16), shorter than TIDAL's "
            "training window of 28 frames",
        ),
        ("rollout_no_policy", "error: --policy.path is required for rollout"),
        (
            "eval_action_size",
            "error: This policy predicts actions of shape (14,) and the intercept env takes (4,): "
            "tcp_target_x, tcp_target_y, tcp_target_z, gripper. It was trained on another robot's "
            "data: evaluate it where its actions come from, or train on the env's demonstrations",
        ),
        (
            "train_latency_value",
            "Bad TidalConfig.deployment_latency='full=abc' (missing ['macro', 'micro', 'queued'])",
        ),
        ("train_output_ro", "cannot be written ({mount_ro}: Read-only file system)"),
        ("train_output_full", "MB free on its disk, less than the 200 MB the checkpoints need"),
    ],
)
def test_cli_error_ends_in_its_cause_and_fix(runs, case, message):
    if case not in runs:
        pytest.skip(f"{case}: this machine does not let the tests mount a tmpfs")
    returncode, output = runs[case]
    assert returncode == 1
    assert message.format(**runs["paths"]) in last_line(output), output[-3000:]
    if case == "train_nan":
        assert f"in observation.state (episode {NAN_AT[0]}, frame {NAN_AT[1]})" in last_line(output)
    if case.startswith("train_"):
        assert "step:" not in output  # refused before the first training step


# The parsers in-process: every invalid field's own message is the last line -----------------------------


@pytest.mark.parametrize(
    "arg, message",
    [
        ("--policy.latency_stages=0", "TidalConfig.latency_stages must be >= 1, got 0."),
        (
            "--policy.inference_schedule=fast",
            "TidalConfig.inference_schedule must be one of ['tidal', 'open_loop', 'replan'], got 'fast'",
        ),
        (
            "--policy.intent_refresh_steps=6",
            "TidalConfig.intent_refresh_steps (6) must be a positive multiple of n_action_steps (4)",
        ),
        ("--policy.flow_beta_alpha=-1", "Beta parameters must be > 0, got (-1.0, 1.0)"),
    ],
)
def test_train_parser_shows_the_config_message(monkeypatch, capsys, arg, message):
    from lerobot.configs import parser
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_policy_tidal  # noqa: F401  (registers `tidal` and installs the parser hook, as lerobot-train does)

    @parser.wrap()
    def main(cfg: TrainPipelineConfig):
        return cfg

    monkeypatch.setattr(
        sys, "argv", ["lerobot-train", "--policy.type=tidal", arg, "--dataset.repo_id=local/x"]
    )
    with pytest.raises(SystemExit) as exit_:
        main()
    assert exit_.value.code == 1
    assert message in last_line(capsys.readouterr().err)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env.protocol=nonpaused"], "error: `env`: Unknown protocol='nonpaused'; choose one of"),
        (["--env.image_size=8"], "error: `env`: image_size=8 must be an int between 16 and 512"),
        (
            ["--policy.path={checkpoint}", "--policy.n_action_steps=32"],
            "error: TidalConfig.n_action_steps (32) must not exceed chunk_size (16)",
        ),
    ],
)
def test_eval_parser_shows_the_config_message(runs, monkeypatch, capsys, args, message):
    from lerobot.configs import parser
    from lerobot.configs.eval import EvalPipelineConfig

    import lerobot_policy_tidal  # noqa: F401  (registers `intercept` and installs the parser hook)

    @parser.wrap()
    def main(cfg: EvalPipelineConfig):
        return cfg

    args = [arg.format(**runs["paths"]) for arg in args]
    monkeypatch.setattr(sys, "argv", ["lerobot-eval", "--env.type=intercept", *args])
    with pytest.raises(SystemExit) as exit_:
        main()
    assert exit_.value.code == 1
    assert message in last_line(capsys.readouterr().err)


# Non-finite values in training ------------------------------------------------------------------------


def _config_and_dataset(root: Path):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_policy_tidal import TidalConfig

    cfg = TidalConfig(
        device="cpu", backbone_dim=32, backbone_layers=1, dim_model=32, n_head_layers=1, dim_feedforward=64
    )
    meta = LeRobotDatasetMetadata("local/nan", root=root)
    features = dataset_to_policy_features(meta.features)
    cfg.output_features = {k: f for k, f in features.items() if k == "action"}
    cfg.input_features = {k: f for k, f in features.items() if k != "action"}
    return (
        cfg,
        LeRobotDataset("local/nan", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta)),
        meta,
    )


def test_nan_in_a_training_batch_names_feature_episode_and_frame(runs):
    """Finite statistics, a NaN frame: the batch check finds it in a preprocessed batch, as lerobot-train
    feeds it."""
    from torch.utils.data import default_collate

    from lerobot_policy_tidal import TidalPolicy, make_tidal_pre_post_processors
    from lerobot_policy_tidal.checks import NonFiniteDataError

    cfg, dataset, meta = _config_and_dataset(runs["paths"]["nan"])
    stats = {
        key: {name: np.nan_to_num(np.asarray(value, dtype=np.float32), nan=0.5) for name, value in st.items()}
        for key, st in meta.stats.items()
    }
    policy = TidalPolicy(cfg, dataset_stats=stats, dataset_meta=meta)
    preprocessor, _ = make_tidal_pre_post_processors(cfg, stats)
    episode, frame = NAN_AT
    deltas = [d for d in cfg.observation_delta_indices or [] if 0 < d <= frame]
    start = frame - (
        deltas[0] if deltas else 0
    )  # the NaN sits inside the observation window, not at its start
    batch = preprocessor(default_collate([dataset[0], dataset[NAN_FRAMES * episode + start]]))
    with pytest.raises(
        NonFiniteDataError,
        match=rf"observation\.state holds NaN or inf at episode {episode}, "
        rf"frame {frame}\. Repair or drop those frames",
    ):
        policy.forward(batch)


def test_nan_loss_stops_training_before_the_optimizer_step(runs):
    from torch.utils.data import default_collate

    from lerobot_policy_tidal import TidalPolicy
    from lerobot_policy_tidal.checks import NonFiniteLossError

    cfg, dataset, _ = _config_and_dataset(runs["paths"]["nan"])
    policy = TidalPolicy(cfg)
    batch = default_collate([dataset[0], dataset[1]])  # episode 0: finite
    policy.forward(batch)
    with torch.no_grad():
        policy.head.action_out.weight.fill_(float("nan"))
    with pytest.raises(
        NonFiniteLossError,
        match=r"TIDAL training loss is nan .*head\.action_out\.weight.*"
        r"Lower --policy\.optimizer_lr",
    ):
        policy.forward(batch)


# Observations against the checkpoint, checkpoint files, video backend ------------------------------------


def test_state_width_and_missing_key_are_named():
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_policy_tidal import TidalConfig
    from lerobot_policy_tidal.checks import ObservationMismatchError, check_input_features

    cfg = TidalConfig(device="cpu", motion_source="privileged")
    cfg.input_features = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        "observation.contact": PolicyFeature(FeatureType.STATE, (1,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (7,)),
    }
    provided = dict(cfg.input_features)
    provided["observation.state"] = PolicyFeature(FeatureType.STATE, (5,))
    with pytest.raises(
        ObservationMismatchError, match=r"observation\.state of shape \(7,\).*provides \(5,\)"
    ):
        check_input_features(cfg, provided)
    del provided["observation.environment_state"]
    with pytest.raises(
        ObservationMismatchError,
        match=r"trained with observation\.environment_state \(shape \(7,\)\)"
        r", which the env or dataset does not provide",
    ):
        check_input_features(cfg, provided)


def test_checkpoint_paths_name_what_is_wrong(runs, tmp_path, monkeypatch):
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_policy_tidal.checks import CheckpointError, check_checkpoint_path

    run = tmp_path / "run"
    shutil.copytree(runs["paths"]["checkpoint"], run / "checkpoints" / "last" / "pretrained_model")
    with pytest.raises(
        CheckpointError, match=r"has no config\.json: did you mean .*checkpoints/last/pretrained_model"
    ):
        check_checkpoint_path(run)
    broken = run / "checkpoints" / "last" / "pretrained_model"
    (broken / "config.json").write_text('{"type": "tidal", ')
    with pytest.raises(CheckpointError, match=r"config\.json is corrupt \(not valid JSON"):
        check_checkpoint_path(broken)
    head = broken / "model.safetensors"
    (broken / "config.json").write_text("{}")
    os.truncate(head, 20)
    with pytest.raises(
        CheckpointError, match=r"model\.safetensors is corrupt \(truncated: the header alone needs"
    ):
        check_checkpoint_path(broken)
    head.write_bytes(
        b"\xde\xad\xbe\xef\xde\xad\xbe\xef" + b"{}" * 64
    )  # a garbage header length, not a short file
    with pytest.raises(
        CheckpointError, match=r"model\.safetensors is corrupt \(corrupt header: its length field says"
    ):
        check_checkpoint_path(broken)
    head.write_bytes((6).to_bytes(8, "little") + b"{nope}" + b"\0" * 64)
    with pytest.raises(
        CheckpointError, match=r"corrupt \(corrupt header: not the JSON a safetensors header is\)"
    ):
        check_checkpoint_path(broken)
    assert check_checkpoint_path("user/some-model") is False  # a Hub repo id is left to the Hub download
    monkeypatch.chdir(tmp_path)  # a relative path that is also a valid repo id, offline
    with pytest.raises(
        CheckpointError,
        match=r"Checkpoint run/ckpt is neither a local directory \(there is none at "
        r".*/run/ckpt\) nor loadable from the Hub",
    ):
        PreTrainedConfig.from_pretrained("run/ckpt")


def test_a_pattern_name_before_the_plugin_registers_any_says_how_to_register_them():
    proc = subprocess.run(
        [sys.executable, "-c", "from chunk_timing import parse_call_pattern\nparse_call_pattern('tidal')"],
        capture_output=True,
        text=True,
        timeout=120,
        env=ENV,
    )
    assert (
        "registered pattern (none yet: importing lerobot_policy_tidal registers tidal, open_loop, replan)"
        in last_line(proc.stderr)
    ), proc.stderr[-2000:]


def test_torchcodec_load_failure_becomes_one_line():
    import lerobot_policy_tidal  # noqa: F401  (installs the filter)
    from lerobot_policy_tidal.cli_hooks import VIDEO_BACKEND_NOTE

    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("lerobot.utils.import_utils")
    logger.addHandler(handler)
    try:
        for _ in range(2):
            logger.warning(
                "Traceback ...\n" * 50
                + "'torchcodec' is installed but cannot be loaded (see the error above)."
            )
    finally:
        logger.removeHandler(handler)
    assert len(records) <= 1 and all(r.getMessage() == VIDEO_BACKEND_NOTE for r in records)


@pytest.mark.parametrize(
    "text, repo_id",
    [
        ("org/name", True),
        ("gpt2", True),
        ("./org/name", False),
        ("/abs/dir", False),
        ("~/ckpt", False),
        ("a/b/c", False),
        ("tests", False),  # an existing relative directory is a path, even if it reads as an id
    ],
)
def test_one_rule_tells_a_hub_repo_id_from_a_local_path(text, repo_id, monkeypatch):
    from lerobot_policy_tidal.repo_ids import is_hub_repo_id

    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    assert is_hub_repo_id(text) is repo_id


def test_a_collection_killed_after_a_checkpoint_is_refused_by_training_and_finished_by_the_collector(
    tmp_path,
):
    """kill -9 between the third episode's save and the next checkpoint: the dataset is finalised up to
    episode 2, and the third episode's parquet file has no footer (what lerobot-train would meet as a pyarrow
    error)."""
    import signal
    import time

    from lerobot_policy_tidal.checks import check_training_paths

    root = tmp_path / "easy"
    argv = [
        sys.executable,
        "-m",
        "gym_intercept.collect",
        "--task",
        "easy",
        "--episodes",
        "6",
        "--root",
        str(root),
        "--image-size",
        "32",
        "--no-video",
        "--checkpoint-every",
        "2",
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    info, deadline = root / "meta" / "info.json", time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            saved = json.loads(info.read_text())["total_episodes"]
        except (OSError, ValueError, KeyError):
            saved = 0
        if saved >= 3:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    assert proc.wait(timeout=60) == -signal.SIGKILL, "the collector ended before its third episode was saved"
    open_file = [p for p in root.glob("data/**/*.parquet") if not p.read_bytes().endswith(b"PAR1")]
    assert open_file, "the kill landed after the file was closed; the case needs a file still being written"

    code, output = cli(
        "lerobot-train",
        "--policy.type=tidal",
        "--dataset.repo_id=local/killed",
        f"--dataset.root={root}",
        *TRAIN,
        f"--output_dir={tmp_path / 'out'}",
    )
    assert code != 0
    assert last_line(output) == (
        f"FileNotFoundError: --dataset.root={root} is unfinished: {open_file[0].relative_to(root)} ends "
        "before its "
        "parquet footer (a collector stopped while writing it). Rerun the collector with the same --root to "
        "finish it "
        "(python -m gym_intercept.collect resumes from its last checkpoint), then train."
    )
    assert "Parquet magic bytes" not in output

    resumed = subprocess.run(argv, capture_output=True, text=True, timeout=600, env=ENV)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert json.loads(info.read_text())["total_episodes"] == 6
    check_training_paths(tmp_path / "out2", root)  # the finished dataset passes


def test_a_dataset_recorded_at_another_rate_is_refused_and_its_rate_is_checked_against_the_env(tmp_path):
    """TIDAL counts its chunk, N and latency in dataset frames: a 30 fps dataset trains only with
    deployment_fps=30, which the checkpoint records, and the 50 Hz env then refuses it before the first
    episode."""
    from gym_intercept.eval_hooks import RateMismatchError as EnvRateMismatch
    from gym_intercept.eval_hooks import resolve_call_pattern
    from gym_intercept.lerobot_config import InterceptEnvConfig
    from helpers.data import write_synthetic_dataset
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_policy_tidal import TidalConfig, TidalPolicy
    from lerobot_policy_tidal.checks import RateMismatchError

    root = write_synthetic_dataset(tmp_path / "thirty", fps=30)
    meta = LeRobotDatasetMetadata("local/synthetic", root=root)
    features = dataset_to_policy_features(meta.features)

    def build(**overrides):
        config = TidalConfig(
            device="cpu",
            input_features={k: f for k, f in features.items() if k != "action"},
            output_features={"action": features["action"]},
            **overrides,
        )
        return TidalPolicy(config, dataset_stats=meta.stats, dataset_meta=meta)

    with pytest.raises(
        RateMismatchError,
        match=r"recorded at 30 fps and --policy.deployment_fps=50: .* "
        r"Pass --policy.deployment_fps=30",
    ):
        build(deployment_latency="orin", skip_elapsed_actions=True)
    policy = build(deployment_fps=30)
    policy.save_pretrained(tmp_path / "ckpt")
    config = TidalConfig.from_pretrained(tmp_path / "ckpt")
    assert config.deployment_fps == 30
    with pytest.raises(EnvRateMismatch, match=r"deployment_fps=30 .* the intercept env steps at 50 Hz"):
        resolve_call_pattern(config, InterceptEnvConfig(task="easy", protocol="paused"))
    resolve_call_pattern(
        TidalConfig(device="cpu"), InterceptEnvConfig(task="easy", protocol="paused")
    )  # 50 Hz: runs


def test_a_saved_policy_records_its_tensors_checksums_and_a_file_without_them_is_warned_about(
    tmp_path, caplog
):
    from safetensors import safe_open

    from lerobot_policy_tidal import TidalPolicy
    from lerobot_policy_tidal.checks import CHECKSUM_KEY

    fixture = Path(__file__).parent / "fixtures" / "replay" / "checkpoint"  # written before checksums existed
    with caplog.at_level("WARNING", logger="lerobot_policy_tidal.checks"):
        policy = TidalPolicy.from_pretrained(fixture)
    assert any("records no tensor checksums" in r.getMessage() for r in caplog.records)
    policy.save_pretrained(tmp_path / "saved")
    with safe_open(str(tmp_path / "saved" / "model.safetensors"), "pt") as f:
        recorded = json.loads(f.metadata()[CHECKSUM_KEY])
        assert set(recorded) == set(f.keys())
    caplog.clear()
    with caplog.at_level("WARNING", logger="lerobot_policy_tidal.checks"):
        TidalPolicy.from_pretrained(tmp_path / "saved")  # intact: loads, nothing to warn about
    assert not [r for r in caplog.records if "checksum" in r.getMessage()]


def _default_sigint() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])


def test_ctrl_c_during_lerobot_eval_keeps_the_finished_episodes_and_ends_in_one_line(tmp_path):
    import signal
    import time

    from helpers.cli import BIN

    checkpoint = Path(__file__).parent / "fixtures" / "replay" / "checkpoint"
    out = tmp_path / "eval"
    # Output to files, not pipes: a child that fills a pipe nobody reads while the test polls would block.
    stdout_file, stderr_file = (tmp_path / "stdout.txt").open("w"), (tmp_path / "stderr.txt").open("w")
    proc = subprocess.Popen(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--env.type=intercept",
            "--env.task=easy",
            "--env.image_size=32",
            "--env.episode_length=30",
            "--eval.n_episodes=50",
            "--eval.batch_size=1",
            f"--output_dir={out}",
        ],
        stdout=stdout_file,
        stderr=stderr_file,
        text=True,
        # A terminal's Ctrl-C reaches a process whose SIGINT is neither ignored nor blocked; a child inherits
        # both from the test's process, where code run earlier in the same worker may have set them.
        preexec_fn=_default_sigint,
    )
    log = out / "episodes.jsonl"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and not (log.is_file() and len(log.read_text().splitlines()) >= 2):
        assert proc.poll() is None, "lerobot-eval ended before two episodes were logged"
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=120)
    stdout_file.close(), stderr_file.close()
    stderr = (tmp_path / "stderr.txt").read_text()
    assert proc.returncode == 130, stderr[-3000:]
    records = [r for r in map(json.loads, log.read_text().splitlines()) if r["end"] != "interrupted"]
    assert len(records) >= 2 and all(r["end"] in ("terminated", "truncated") for r in records)
    assert [r["seed"] for r in records] == list(
        range(1000, 1000 + len(records))
    )  # lerobot-eval's episode seeds
    last = stderr.strip().splitlines()[-1]
    assert last == (
        f"lerobot-eval interrupted: {len(records)} finished episode(s) recorded in {log} (one JSON line "
        "each: seed, end 'terminated' = success, held steps); eval_info.json was not written."
    ), last
    assert not (out / "eval_info.json").exists()


def test_a_first_frame_of_another_size_is_refused_where_no_features_were_compared():
    """lerobot-rollout builds the policy from its checkpoint alone (intercept_sim is no LeRobot SimRobot, so
    no descriptor check runs): the first observation of a run is checked against the trained camera shape."""
    from lerobot_policy_tidal import TidalPolicy
    from lerobot_policy_tidal.checks import ObservationMismatchError

    policy = TidalPolicy.from_pretrained(Path(__file__).parent / "fixtures" / "replay" / "checkpoint").eval()
    obs = {key: torch.rand(1, *feature.shape) for key, feature in policy.config.input_features.items()}
    camera = policy.config.visual_keys[0]
    wide = {**obs, camera: torch.rand(1, 3, 64, 64), "task": ["t"]}
    for call in (policy.select_action, policy.predict_action_chunk):
        policy.reset()
        with pytest.raises(
            ObservationMismatchError,
            match=rf"{camera} of shape \(3, 32, 32\) .* first observation has "
            r"\(3, 64, 64\).*--robot.image_size=32",
        ):
            call(wide)
    policy.reset()
    assert policy.select_action({**obs, "task": ["t"]}).shape == (1, 4)


def test_lerobot_rollout_at_another_rate_than_the_policys_is_refused_before_anything_connects():
    from helpers.cli import BIN

    checkpoint = Path(__file__).parent / "fixtures" / "replay" / "checkpoint"
    proc = subprocess.run(
        [
            str(BIN / "lerobot-rollout"),
            "--robot.type=intercept_sim",
            "--robot.image_size=32",
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--inference.type=sync",
            "--duration=1",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )  # --fps: LeRobot's 30
    assert proc.returncode == 1
    assert last_line(proc.stdout + proc.stderr) == (
        "error: --fps=30, and this TIDAL policy counts its control steps at deployment_fps=50 (the rate its "
        "training "
        "data was recorded at): its chunks would play 1.67 times as slowly as in the data. Pass --fps=50."
    )
