"""Checks that turn bad input into one message naming what is wrong, where, and the fix.

- Non-finite data (`DataChecks`, held by the policy): `check_dataset_stats` (dataset statistics, once in
  `TidalPolicy.__init__`), `check_batch` (every training batch, top of `forward`), `check_loss` (the loss).
- Observations a checkpoint was not trained for: `check_input_features` (config's `input_features`
  against the env's or dataset's features, when lerobot builds the policy).
- Checkpoint paths and files: `check_checkpoint_path` (before `config.json` is read).

docs/reliability.md lists every check and the message a user sees.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import struct
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from draccus.utils import DecodingError
from lerobot.configs.types import FeatureType
from lerobot.utils.constants import ACTION, OBS_IMAGE
from torch import Tensor

from lerobot_policy_tidal.repo_ids import is_hub_repo_id

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


class NonFiniteDataError(ValueError):
    """A dataset feature holds NaN or inf."""


class NonFiniteLossError(FloatingPointError):
    """The training loss is NaN or inf."""


class ObservationMismatchError(ValueError):
    """The env or dataset provides observations of another shape than the checkpoint was trained on."""


class CheckpointError(DecodingError):
    """A checkpoint path that does not exist, or a checkpoint file that is missing or corrupt.

    A DecodingError, because lerobot reads `--policy.path` while it parses the command line: lerobot's
    parser prints a DecodingError as one `error:` line and exits 1 instead of showing a traceback.
    """

    def __init__(self, message: str):
        super().__init__((), message)


# Non-finite data -----------------------------------------------------------------------------------


class DataChecks:
    """The training-data checks of one policy: the dataset statistics when it is built, then every batch and
    loss. `fps` (from the dataset) turns batch timestamps into frame numbers: lerobot's preprocessor drops
    `frame_index` from training batches."""

    def __init__(self, config, dataset_stats: Mapping | None = None, dataset_meta=None):
        self.config = config
        self.fps = getattr(dataset_meta, "fps", None)
        check_dataset_stats(dataset_stats, config, dataset_meta)
        check_episode_lengths(config, dataset_meta)
        check_dataset_rate(config, self.fps)

    def batch(self, batch: Mapping) -> None:
        check_batch(batch, self.config, self.fps)

    def loss(self, loss: Tensor, batch: Mapping, policy) -> None:
        check_loss(loss, batch, policy)


def check_dataset_stats(stats: Mapping | None, config, dataset_meta=None) -> None:
    """Every statistic of every feature the policy reads or predicts must be finite.

    On failure, the data files are scanned for the first non-finite frames (episode, frame).
    """
    if not stats:
        return
    keys = [*config.input_features, *config.output_features]
    for key in keys:
        bad = [stat for stat, value in (stats.get(key) or {}).items() if not _finite(value)]
        if bad:
            where = _locate_in_data_files(dataset_meta, key)
            raise NonFiniteDataError(
                f"Dataset statistics of {key} are not finite (NaN or inf in {', '.join(bad)}): the dataset "
                "holds "
                f"NaN or inf in {key}{where}. Repair or drop those frames, then recompute meta/stats.json."
            )


class ShortEpisodesError(ValueError):
    """Most episodes of the dataset are shorter than the policy's training window."""


def check_episode_lengths(config, dataset_meta) -> None:
    """A window reaches `config.window_size` frames past its first; LeRobot pads frames past an episode's end,
    and the loss skips padded targets. When most episodes are shorter than a window, most samples carry little
    or no target: refuse, naming the lengths and the settings that set the window."""
    episodes = getattr(dataset_meta, "episodes", None)
    if episodes is None or "length" not in getattr(episodes, "column_names", episodes):
        return
    lengths = sorted(int(n) for n in episodes["length"])
    if not lengths or lengths[len(lengths) // 2] >= config.window_size:
        return
    raise ShortEpisodesError(
        f"The dataset's episodes are {lengths[0]}-{lengths[-1]} frames long (median "
        f"{lengths[len(lengths) // 2]}), "
        f"shorter than TIDAL's training window of {config.window_size} frames "
        f"(chunk_size={config.chunk_size} "
        f"actions from the last of latency_stages={config.latency_stages} stages, N={config.n_action_steps} "
        "apart): "
        "most samples would carry no target. Record longer episodes, or lower --policy.chunk_size / "
        "--policy.latency_stages."
    )


class RateMismatchError(ValueError):
    """The policy's control rate is not the rate its data was recorded, or its env runs, at."""


def check_dataset_rate(config, fps: float | None) -> None:
    """TIDAL counts chunks, N, the refresh period and the deployment latency's held steps in dataset frames:
    they are control steps only at the rate the data was recorded at, which the checkpoint then records as
    `deployment_fps` (checked against the env or robot it runs on)."""
    if fps is None or math.isclose(float(fps), config.deployment_fps):
        return
    raise RateMismatchError(
        f"The dataset is recorded at {float(fps):g} fps and "
        f"--policy.deployment_fps={config.deployment_fps:g}: "
        "TIDAL counts its chunk, N and the deployment latency in the dataset's frames, so each would last "
        f"{float(fps) / config.deployment_fps:.2f} times as long as it does in the data. Pass "
        f"--policy.deployment_fps={float(fps):g} (the rate the robot or env must run at), or record at "
        f"{config.deployment_fps:g} fps."
    )


def check_rollout_rate(config, fps: float) -> None:
    """`lerobot-rollout --fps` must be the rate the policy counts its control steps at."""
    if not math.isclose(float(fps), config.deployment_fps):
        raise RateMismatchError(
            f"--fps={float(fps):g}, and this TIDAL policy counts its control steps at deployment_fps="
            f"{config.deployment_fps:g} (the rate its training data was recorded at): its chunks would play "
            f"{config.deployment_fps / float(fps):.2f} times as slowly as in the data. Pass "
            f"--fps={config.deployment_fps:g}."
        )


# Every training batch is checked: the float tensors are summed on the device and the sums checked with
# one host sync; only a non-finite sum triggers the element-wise search. Cost measured on 2 (shared) CPU
# cores with the default model (4 observation offsets): 4 ms per batch at 64 px / batch 8 (0.13 % of a
# 3.3 s training step), 22 ms at 32 px / batch 24 (0.3 % of 7.3 s).
def check_batch(batch: Mapping, config, fps: float | None = None) -> None:
    """Every float tensor of a training batch must be finite; the first non-finite value is named by feature,
    episode and frame (fps turns timestamps into frames)."""
    order = [*config.input_features, *config.output_features]
    keys = sorted(batch, key=lambda k: order.index(k) if k in order else len(order))  # observations first
    tensors = [
        (k, batch[k])
        for k in keys
        if isinstance(batch[k], Tensor) and batch[k].is_floating_point() and batch[k].numel()
    ]
    if not tensors:
        return
    sums = torch.stack([v.sum(dtype=torch.float32) for _, v in tensors])
    if bool(torch.isfinite(sums).all()):
        return
    for key, value in tensors:
        finite = torch.isfinite(value)
        if bool(finite.all()):
            continue  # the sum overflowed; the values are finite
        raise NonFiniteDataError(
            f"Training batch: {key} holds NaN or inf at "
            f"{_locate_in_batch(batch, key, ~finite, config, fps)}. "
            "Repair or drop those frames of the dataset, or leave that episode out "
            "(--dataset.episodes=[...])."
        )


def check_loss(loss: Tensor, batch: Mapping, policy) -> None:
    """A non-finite loss stops training before the optimizer step writes it into the weights."""
    if bool(torch.isfinite(loss).all()):
        return
    broken = [name for name, p in policy.named_parameters() if not bool(torch.isfinite(p).all())]
    episodes = _batch_values(batch, "episode_index")
    cfg = policy.config
    cause = (
        f"{len(broken)} parameter tensors are already non-finite (e.g. {broken[0]})"
        if broken
        else "the inputs and weights are finite, so the model diverged in this step"
    )
    raise NonFiniteLossError(
        f"TIDAL training loss is {loss.item()} (batch episodes {episodes[:8]}): {cause}. Lower "
        f"--policy.optimizer_lr (now {cfg.optimizer_lr}) or --policy.optimizer_grad_clip_norm "
        f"(now {cfg.optimizer_grad_clip_norm}), or train without AMP (--policy.use_amp=false)."
    )


# Observations against the checkpoint ---------------------------------------------------------------


def _benchmark_camera() -> str | None:
    """The interception env's camera key, where the benchmark is installed (the policy runs without it)."""
    try:
        from gym_intercept.lerobot_config import CAMERA_KEY
    except ImportError:
        return None
    return CAMERA_KEY


def check_input_features(config, provided: Mapping) -> None:
    """`config.input_features` (the trained shapes) against the features of the env or dataset."""
    trained = config.input_features
    missing = sorted(k for k in config.read_keys if k in trained and k not in provided)
    if missing:
        key = missing[0]
        hint = "Evaluate on the observations it was trained on, or retrain on these."
        camera = _benchmark_camera()
        if key == OBS_IMAGE and camera in provided:
            # Checkpoints trained on interception data collected before the env named its camera read
            # `observation.image`.
            hint = (
                "It was trained on data collected before the camera was named: pass "
                f"--rename_map='{json.dumps({camera: OBS_IMAGE})}'."
            )
        raise ObservationMismatchError(
            f"The policy was trained with {key} (shape {tuple(trained[key].shape)}), which the env or "
            "dataset "
            f"does not provide (it provides {sorted(k for k in provided if k != ACTION)}). {hint}"
        )
    for key, feature in trained.items():
        if key not in provided:
            continue
        want, got = tuple(feature.shape), tuple(provided[key].shape)
        if want != got:
            hint = ""
            if feature.type is FeatureType.VISUAL and len(want) == 3 and want[1] == want[2]:
                hint = f" (for gym_intercept: --env.image_size={want[1]})"
            raise ObservationMismatchError(
                f"The policy was trained on {key} of shape {want} (input_features in its config.json), but "
                "the "
                f"env or dataset provides {got}. Evaluate with the observations it was trained on{hint}, or "
                "retrain on these."
            )


def check_frame_shapes(config, batch: Mapping) -> None:
    """The first observation of a run against the trained camera shapes: where no env or dataset features were
    compared before the policy was built (lerobot-rollout on a robot, a policy server), a camera of another
    size would otherwise run with every action changed."""
    for key in config.visual_keys:
        frame = batch.get(key)
        if frame is None or not hasattr(frame, "shape"):
            continue
        want, got = tuple(config.input_features[key].shape), tuple(frame.shape[-3:])
        if want != got:
            raise ObservationMismatchError(
                f"The policy was trained on {key} of shape {want} (channels, height, width; input_features "
                "in "
                "its "
                f"config.json), but this run's first observation has {got}. Give it frames of that size (for "
                f"intercept_sim: --robot.image_size={want[1]}; for gym_intercept: "
                f"--env.image_size={want[1]}), or "
                "retrain on these."
            )


# Training runs --------------------------------------------------------------------------------------

MIN_FREE_BYTES = 200 * 2**20  # a TIDAL checkpoint with its training state, several times over


def check_training_paths(output_dir, dataset_root) -> None:
    """Before the first step: the run's checkpoints can be written, and a local dataset is complete
    (finalised, every parquet file ending in its footer)."""
    out = Path(output_dir).absolute()
    ancestor = out if out.exists() else next(p for p in out.parents if p.exists())
    if not ancestor.is_dir():
        raise NotADirectoryError(
            f"--output_dir={output_dir} lies under {ancestor}, which is a file: the checkpoints "
            "could not be saved. Pass a directory path."
        )
    try:
        with tempfile.TemporaryFile(dir=ancestor):
            pass
    except OSError as e:
        raise PermissionError(
            f"--output_dir={output_dir} cannot be written ({ancestor}: {e.strerror}): lerobot-train "
            "would train and then fail at its first checkpoint. Pass a writable --output_dir."
        ) from None
    free = shutil.disk_usage(ancestor).free
    if free < MIN_FREE_BYTES:
        raise OSError(
            f"--output_dir={output_dir} has {free / 2**20:.0f} MB free on its disk, less than the "
            f"{MIN_FREE_BYTES / 2**20:.0f} MB the checkpoints need: free space or pass another --output_dir."
        )
    if dataset_root is None:
        return
    meta = Path(dataset_root) / "meta"
    if (meta / "info.json").is_file() and not (meta / "episodes").is_dir():
        raise FileNotFoundError(
            f"--dataset.root={dataset_root} is unfinished: it has meta/info.json but no meta/episodes/ (a "
            "collector "
            "stopped before it finalised the dataset). Rerun the collector with the same --root to finish it "
            "(python -m gym_intercept.collect resumes), then train."
        )
    root = Path(dataset_root)
    for path in sorted((*root.glob("data/**/*.parquet"), *(meta / "episodes").glob("**/*.parquet"))):
        if not _parquet_complete(path):
            raise FileNotFoundError(
                f"--dataset.root={dataset_root} is unfinished: {path.relative_to(root)} ends before its "
                "parquet footer "
                "(a collector stopped while writing it). Rerun the collector with the same --root to finish "
                "it "
                "(python -m gym_intercept.collect resumes from its last checkpoint), then train."
            )


PARQUET_MAGIC = b"PAR1"  # a parquet file starts and ends with it; the footer is written last


def _parquet_complete(path: Path) -> bool:
    with path.open("rb") as f:
        head = f.read(4)
        f.seek(0, os.SEEK_END)
        if f.tell() < 12:
            return False
        f.seek(-4, os.SEEK_END)
        return head == PARQUET_MAGIC and f.read(4) == PARQUET_MAGIC


# Checkpoints ---------------------------------------------------------------------------------------


def check_checkpoint_path(path: str | os.PathLike) -> bool:
    """A local checkpoint directory must exist and hold an intact config.json and *.safetensors files.

    Returns False for a string that names no local path and is a valid Hub repo id: that is left to the Hub
    download (see `hub_checkpoint_error`). True for a local checkpoint that passed.
    """
    text = str(path)
    local = Path(text).expanduser()
    if not local.exists():
        if is_hub_repo_id(text):
            return False
        raise CheckpointError(
            f"Checkpoint path {text} does not exist (and is not a Hub repo id): pass the pretrained_model "
            "directory of a training run, e.g. --policy.path=OUTPUT_DIR/checkpoints/last/pretrained_model."
        )
    if not local.is_dir():
        raise CheckpointError(
            f"Checkpoint path {text} is a file: pass the directory that holds {CONFIG_NAME} and "
            f"{WEIGHTS_NAME} (e.g. {local.parent})."
        )
    config_file = local / CONFIG_NAME
    if not config_file.is_file():
        inner = next(
            (
                c
                for c in (local / "pretrained_model", local / "checkpoints/last/pretrained_model")
                if (c / CONFIG_NAME).is_file()
            ),
            None,
        )
        hint = f"did you mean {inner}?" if inner else "pass the pretrained_model directory of a checkpoint"
        raise CheckpointError(f"Checkpoint directory {text} has no {CONFIG_NAME}: {hint}.")
    try:
        json.loads(config_file.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(
            f"Checkpoint file {config_file} is corrupt (not valid JSON: {e}): restore it or use another "
            "checkpoint."
        ) from None
    for weights in sorted(local.glob("*.safetensors")):
        problem = safetensors_problem(weights)
        if problem:
            raise CheckpointError(
                f"Checkpoint file {weights} is corrupt ({problem}): restore it or use another checkpoint "
                "(e.g. an earlier step under checkpoints/)."
            )
    if not (local / WEIGHTS_NAME).is_file() and not any(local.glob("adapter_*")):
        raise CheckpointError(
            f"Checkpoint directory {text} has no {WEIGHTS_NAME}: the checkpoint is incomplete; use another "
            "one."
        )
    return True


def hub_checkpoint_error(text: str, error: Exception) -> CheckpointError:
    """For a checkpoint string that is no local path and whose Hub download failed."""
    cause = (str(error).strip().splitlines() or [type(error).__name__])[0]
    return CheckpointError(
        f"Checkpoint {text} is neither a local directory (there is none at {Path(text).absolute()}) nor "
        "loadable "
        f"from the Hub ({type(error).__name__}: {cause}): pass the pretrained_model directory of a training "
        "run, "
        "e.g. --policy.path=OUTPUT_DIR/checkpoints/last/pretrained_model, or a Hub repo id that exists."
    )


CHECKSUM_KEY = (
    "tidal.sha256"  # safetensors metadata: {tensor name: sha256 of its bytes}, written when a policy saves
)


def tensor_sha256(tensor: Tensor) -> str:
    """The sha256 of a tensor's bytes, as stored."""
    return hashlib.sha256(
        tensor.detach().contiguous().cpu().reshape(-1).view(torch.uint8).numpy()
    ).hexdigest()


def write_checksums(directory: Path) -> None:
    """Record every tensor's sha256 in the metadata of each weight file under `directory` (written anew beside
    it, then moved over it, so an interrupted write leaves the old file)."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    for path in sorted(Path(directory).glob("model*.safetensors")):
        with safe_open(str(path), "pt") as f:
            metadata = dict(f.metadata() or {})
        tensors = load_file(str(path))
        metadata[CHECKSUM_KEY] = json.dumps({name: tensor_sha256(t) for name, t in sorted(tensors.items())})
        partial = path.with_name(path.name + ".partial")
        save_file(tensors, str(partial), metadata=metadata)
        os.replace(partial, path)


def check_checksums(path: str | os.PathLike, state: Mapping[str, Tensor]) -> None:
    """Every tensor of a weight file must still have the sha256 recorded when it was saved: a flipped bit that
    decodes as a finite number changes actions with no other sign. A file without checksums (written by
    another tool) is warned about."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        recorded = (f.metadata() or {}).get(CHECKSUM_KEY)
    if recorded is None:
        logging.getLogger(__name__).warning(
            "%s records no tensor checksums (written by another tool than TidalPolicy.save_pretrained): its "
            "weights cannot be checked for corruption that decodes as finite numbers.",
            path,
        )
        return
    recorded = json.loads(recorded)
    changed = sorted(name for name, tensor in state.items() if recorded.get(name) != tensor_sha256(tensor))
    if changed:
        raise CheckpointError(
            f"Checkpoint file {path}: {len(changed)} tensor(s) differ from the checksums recorded when it "
            "was "
            "saved "
            f"({', '.join(changed[:3])}{' ...' if len(changed) > 3 else ''}): its bytes are corrupt. Restore "
            "it or "
            "use another checkpoint (e.g. an earlier step under checkpoints/)."
        )


def safetensors_problem(path: Path) -> str | None:
    """What is wrong with a .safetensors file, judged from its header and size; None if it looks intact."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            return f"{size} bytes, shorter than the 8-byte header length"
        (header_len,) = struct.unpack("<Q", head)
        if header_len > size - 8:
            return (
                f"corrupt header: its length field says {header_len} bytes, more than the file's {size}"
                if header_len > 100_000_000
                # the safetensors format caps a header at 100 MB
                else f"truncated: the header alone needs {header_len} bytes, the file has {size}"
            )
        try:
            header = json.loads(f.read(header_len))
        except (UnicodeDecodeError, json.JSONDecodeError):
            return "corrupt header: not the JSON a safetensors header is"
    if not isinstance(header, dict):
        return "corrupt header: not the JSON a safetensors header is"
    ends = [v["data_offsets"][1] for k, v in header.items() if k != "__metadata__" and isinstance(v, dict)]
    expected = 8 + header_len + max(ends, default=0)
    if size < expected:
        return f"truncated: {size} bytes of the {expected} its header declares"
    return None


# Helpers ------------------------------------------------------------------------------------------


def _finite(value) -> bool:
    """False for a numeric statistic holding NaN or inf; True otherwise (also for non-numeric ones)."""
    if isinstance(value, Tensor):
        value = value.detach().cpu().numpy()
    try:
        return bool(np.isfinite(np.asarray(value, dtype=np.float64)).all())
    except (TypeError, ValueError):
        return True


def _batch_values(batch: Mapping, key: str) -> list[int]:
    value = batch.get(key)
    if isinstance(value, Tensor):
        return [int(v) for v in value.reshape(-1).tolist()]
    return []


def _locate_in_batch(batch: Mapping, key: str, bad: Tensor, config, fps: float | None) -> str:
    """'episode E, frame F' of the first bad element: from frame_index, else from timestamp * fps."""
    sample = int(bad.flatten(1).any(1).nonzero()[0]) if bad.dim() > 1 else int(bad.nonzero()[0])
    episodes, frames = _batch_values(batch, "episode_index"), _batch_values(batch, "frame_index")
    timestamps = batch.get("timestamp")
    if not frames and fps and isinstance(timestamps, Tensor):
        frames = [round(t * fps) for t in timestamps.reshape(-1).tolist()]
    if sample >= len(episodes) or sample >= len(frames):
        index = _batch_values(batch, "index")
        return f"dataset index {index[sample]}" if sample < len(index) else f"sample {sample} of the batch"
    frame = frames[sample]
    # A windowed key is (B, T, *shape): offset t of the window is frame_index + delta_indices[t].
    feature = config.input_features.get(key) or config.output_features.get(key)
    deltas = config.action_delta_indices if key == ACTION else config.observation_delta_indices
    if feature is not None and deltas and bad.dim() == len(feature.shape) + 2:
        step = int(bad[sample].flatten(1).any(1).nonzero()[0])
        frame += deltas[step]
        pad = batch.get(f"{key}_is_pad")
        if isinstance(pad, Tensor) and pad.dim() == 2 and bool(pad[sample, step]):
            frame = f"{frame} (past the episode end: its last frame)"
    return f"episode {episodes[sample]}, frame {frame}"


def _locate_in_data_files(dataset_meta, key: str, limit: int = 3) -> str:
    """' (episode E, frame F; ...)' from the dataset's parquet files; '' where they cannot be read."""
    root = getattr(dataset_meta, "root", None)
    if root is None or (dataset_meta.features.get(key) or {}).get("dtype") in ("image", "video"):
        return ""
    try:
        import pyarrow.parquet as pq

        hits, total = [], 0
        for file in sorted(Path(root).glob("data/**/*.parquet")):
            table = pq.read_table(file, columns=["episode_index", "frame_index", key])
            column = table.column(key).combine_chunks()
            values = np.asarray(column.flatten() if hasattr(column, "flatten") else column, dtype=np.float64)
            rows = values.reshape(len(table), -1)
            bad = np.flatnonzero(~np.isfinite(rows).all(axis=1))
            total += bad.size
            episodes, frames = (
                table.column("episode_index").to_numpy(),
                table.column("frame_index").to_numpy(),
            )
            hits += [f"episode {episodes[i]}, frame {frames[i]}" for i in bad[: limit - len(hits)]]
    except Exception:  # noqa: BLE001 - the location is a courtesy; the statistics error stands without it
        return ""
    if not total:
        return ""
    more = f"; {total - len(hits)} more frames" if total > len(hits) else ""
    return f" ({'; '.join(hits)}{more})"
