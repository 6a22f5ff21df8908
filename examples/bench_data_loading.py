"""What one training sample costs LeRobot's data loading, with TIDAL's windows and without: prints a table.

    python examples/bench_data_loading.py --root results/quick/data/mixed [--samples 300]

lerobot-train reads every sample through `LeRobotDataset.__getitem__`: one Arrow query per windowed key,
per sample. TIDAL's misaligned training asks for every `observation.*` key at the stage offsets (and the
motion frame pair before them) and for the action window up to the last stage's chunk, so its samples cost
more queries than a one-frame, one-chunk policy's. Run it on an otherwise idle machine: one process, one
torch thread, medians over `--repeats` passes.
"""

import argparse
import os
import random
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
from lerobot.datasets.factory import resolve_delta_timestamps  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata  # noqa: E402
from lerobot.utils.feature_utils import dataset_to_policy_features  # noqa: E402

from lerobot_policy_tidal import TidalConfig  # noqa: E402


def per_sample_ms(dataset: LeRobotDataset, indices: list[int], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        for i in indices:
            dataset[i]
        times.append((time.perf_counter() - began) / len(indices) * 1000)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", required=True, help="a dataset written by python -m gym_intercept.collect")
    parser.add_argument("--repo-id", default="local/intercept_mixed")
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    indices = random.Random(0).sample(range(meta.total_frames), min(args.samples, meta.total_frames))
    features = dataset_to_policy_features(meta.features)
    rows = []
    for label, config in (
        (
            "one frame, one chunk (an aligned, motion-free policy)",
            TidalConfig(device="cpu", training_alignment="aligned", motion_source="none"),
        ),
        ("TIDAL's defaults (misaligned stages, motion frame pair)", TidalConfig(device="cpu")),
    ):
        config.input_features = {k: f for k, f in features.items() if k != "action"}
        config.output_features = {"action": features["action"]}
        windows = resolve_delta_timestamps(config, meta)
        dataset = LeRobotDataset(args.repo_id, root=args.root, delta_timestamps=windows, video_backend="pyav")
        # the sample's own row, then each window
        rows_read = 1 + sum(len(v) for v in (windows or {}).values())
        rows.append((label, len(windows or {}), rows_read, per_sample_ms(dataset, indices, args.repeats)))
    print(
        f"{meta.total_frames} frames, {args.samples} random samples, median of {args.repeats} passes, "
        "1 torch thread\n"
    )
    print("| windows | windowed keys | rows read per sample | ms per sample | samples/s per loader worker |")
    print("|---|---|---|---|---|")
    for label, keys, frames, ms in rows:
        print(f"| {label} | {keys} | {frames} | {ms:.1f} | {1000 / ms:.0f} |")


if __name__ == "__main__":
    main()
