"""Per-tick compute of `select_action` with and without `async_intent_refresh`, on a backbone of >= 100 ms.

The backbone is the `transformers` adapter (`--policy.backbone=transformers`) on a randomly initialised
mid-size ViT (default: the ViT-S/16 shape, 12 layers of width 384, 224 px, patch 16: 197 tokens,
about 0.12 s of one core of this machine) saved to a temporary
directory, so nothing is downloaded. The loop is paced at the env's control period (50 Hz, 20 ms): each tick
calls `select_action` on a new observation, then sleeps until the next tick, as a robot loop does; a tick's
compute is the time `select_action` takes. Prints, per mode, the median, p99 and max over all ticks but
the episode's first (whose intent is always computed synchronously), the same per call kind, and how old the
intent used by each micro step is (control steps since the frame it encodes).

Threads: `torch.set_num_threads(--threads)` (default 1) before anything runs. The value is process-wide and
each thread that runs torch kernels applies it, so the caller's micro steps and the background backbone
each run on `--threads` intra-op threads: with 1 on a 2-core machine each gets one core, and the synchronous
run uses the same single thread so that both modes' backbones cost the same. Python's GIL is released inside
torch kernels, so the two threads only contend for it in Python-level code between kernels.

    python examples/bench_async_refresh.py [--ticks 200] [--threads 1] [--layers 6] [--width 384]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import torch
from chunk_timing import CONTROL
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_tidal import TidalConfig, TidalPolicy


def save_vit(path: str, layers: int, width: int, heads: int, image_size: int, patch: int) -> str:
    import transformers as tf

    torch.manual_seed(0)
    config = tf.ViTConfig(
        hidden_size=width,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        intermediate_size=4 * width,
        image_size=image_size,
        patch_size=patch,
    )
    tf.ViTModel(config, add_pooling_layer=False).save_pretrained(path)
    tf.ViTImageProcessor(
        image_mean=[0.5] * 3, image_std=[0.5] * 3, size={"height": image_size, "width": image_size}
    ).save_pretrained(path)
    return path


def make_policy(backbone_path: str, camera: int, **overrides) -> TidalPolicy:
    cfg = TidalConfig(
        device="cpu",
        backbone="transformers",
        backbone_path=backbone_path,
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, camera, camera)),
            "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        **overrides,
    )
    torch.manual_seed(0)
    return TidalPolicy(cfg).eval()


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


def episode(policy: TidalPolicy, ticks: int, camera: int, period_s: float):
    """Per tick (call kind, wall ms, caller-thread CPU ms, intent age at a micro step or None); backbone
    calls."""
    sched = policy._loop
    g = torch.Generator().manual_seed(1)
    frames = [
        {
            "observation.image": torch.rand(1, 3, camera, camera, generator=g),
            "observation.state": torch.randn(1, 7, generator=g),
        }
        for _ in range(ticks)
    ]
    policy.reset()
    out = []
    next_tick = time.perf_counter()
    for t, obs in enumerate(frames):
        plan = sched.plan(t)
        t0, c0 = time.perf_counter(), time.thread_time()
        policy.select_action(obs)
        wall, cpu = (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3
        kind = "first" if t == 0 else plan.kind.value
        out.append((kind, wall, cpu, t - sched.intent_step if plan.resample else None))
        next_tick += period_s
        time.sleep(max(0.0, next_tick - time.perf_counter()))
    backbone_calls = policy.call_counts.backbone_calls
    policy.reset()
    return out, backbone_calls


def stats(values: list[float]) -> str:
    if not values:
        return "- | - | -"
    return f"{statistics.median(values):.2f} | {percentile(values, 99):.2f} | {max(values):.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--ticks", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads of each worker")
    parser.add_argument("--layers", type=int, default=12)
    parser.add_argument("--width", type=int, default=384)
    parser.add_argument("--heads", type=int, default=6)
    parser.add_argument(
        "--image-size", type=int, default=224, help="the ViT's input size (cameras are resized)"
    )
    parser.add_argument("--patch", type=int, default=16)
    parser.add_argument("--camera", type=int, default=96, help="camera image size in px")
    parser.add_argument(
        "--period-ms", type=float, default=CONTROL.period_ms, help="control period of the loop"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    period_s = args.period_ms / 1e3

    with tempfile.TemporaryDirectory() as tmp:
        path = save_vit(
            os.path.join(tmp, "vit"), args.layers, args.width, args.heads, args.image_size, args.patch
        )
        sync = make_policy(path, args.camera)
        asyn = make_policy(path, args.camera, async_intent_refresh=True)
    cfg = sync.config

    obs = {
        "observation.image": torch.rand(1, 3, args.camera, args.camera),
        "observation.state": torch.randn(1, 7),
    }
    with torch.no_grad():
        for _ in range(3):
            sync.encode_intent(obs)
        backbone, backbone_cpu = [], []
        for _ in range(10):
            t0, c0 = time.perf_counter(), time.thread_time()
            sync.encode_intent(obs)
            backbone.append((time.perf_counter() - t0) * 1e3)
            backbone_cpu.append((time.thread_time() - c0) * 1e3)
    backbone_ms = statistics.median(backbone)
    episode(sync, 2 * cfg.resolved_refresh_steps, args.camera, period_s)  # warm-up of both paths
    episode(asyn, 2 * cfg.resolved_refresh_steps, args.camera, period_s)

    runs, calls = {}, {}
    load_before = os.getloadavg()[0]
    for name, policy in (("off", sync), ("on", asyn)):
        runs[name], calls[name] = episode(policy, args.ticks, args.camera, period_s)

    print(
        f"ViT {args.layers} layers x {args.width}, {args.image_size} px / patch {args.patch} "
        f"({(args.image_size // args.patch) ** 2 + 1} tokens), camera {args.camera} px; backbone forward "
        "median "
        f"{backbone_ms:.1f} ms wall ({backbone_ms / args.period_ms:.1f} control periods), "
        f"{statistics.median(backbone_cpu):.1f} ms CPU; H={cfg.chunk_size} "
        f"N={cfg.n_action_steps}, refresh every {cfg.resolved_refresh_steps} ticks; {args.ticks} ticks at "
        f"{args.period_ms:g} ms; torch threads {args.threads}; {os.cpu_count()} CPUs, 1-min load average "
        f"{load_before:.1f} -> {os.getloadavg()[0]:.1f}\n"
    )
    print(
        "Per-tick compute of select_action (ms): wall time, and CPU time of the calling thread, which other "
        "processes do not inflate."
    )
    print(
        "| async_intent_refresh | ticks | wall median | wall p99 | wall max | CPU median | CPU p99 | CPU max "
        "|"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, rows in runs.items():
        groups = [("all but the first", [r for r in rows if r[0] != "first"])]
        groups += [(kind, [r for r in rows if r[0] == kind]) for kind in ("macro", "micro", "queued")]
        groups.append(("first (synchronous first intent)", rows[:1]))
        for label, sel in groups:
            if name == "on" and label == "macro":
                label = "macro (launch + micro step)"
            print(
                f"| {name} | {label} ({len(sel)}) | {stats([r[1] for r in sel])} | "
                f"{stats([r[2] for r in sel])} |"
            )

    print()
    for clock, col in (("wall", 1), ("CPU", 2)):
        micro_off = statistics.median(r[col] for r in runs["off"] if r[0] == "micro")
        micro_on = statistics.median(r[col] for r in runs["on"] if r[0] == "micro")
        worst = max(r[col] for r in runs["on"] if r[0] != "first")
        print(
            f"{clock}: worst tick with the option (episode start excluded) {worst:.2f} ms = "
            f"{worst / micro_off:.2f} x the median micro step without it ({micro_off:.2f} ms), "
            f"{worst / micro_on:.2f} x with it ({micro_on:.2f} ms); target <= 2x: "
            f"{'met' if worst <= 2 * max(micro_off, micro_on) else 'NOT met'}"
        )
    for name, rows in runs.items():
        ages = [r[3] for r in rows if r[3] is not None]
        print(
            f"intent age at the micro steps, option {name}: max {max(ages)} control steps, median "
            f"{statistics.median(ages):g}; {calls[name]} backbone calls in {args.ticks} ticks (an executed "
            f"action is up to {cfg.n_action_steps - 1} steps older than its micro step)"
        )


if __name__ == "__main__":
    main()
