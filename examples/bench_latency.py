"""Latency benchmark of the default TIDAL model (paper Table I, measured on this machine).

Median latency of: backbone forward, one micro step (one head evaluation from fresh noise), one full
open-loop inference (backbone + the baselines' Euler steps), and `select_action` over `STEPS` control steps
per schedule, all in one process. Prints the micro/full ratio, the share of `select_action` time spent outside
the network forwards, and the update rate each schedule gives at the env's control period.

    python examples/bench_latency.py [--image-size 64] [--repeats 200] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from chunk_timing import CONTROL
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_tidal import TidalConfig, TidalPolicy
from lerobot_policy_tidal.cli.time_backbone import median_ms
from lerobot_policy_tidal.inference_schedule import plan_step

STEPS = 64  # control steps per select_action run: a whole number of every schedule's cycle at the defaults


def make_policy(schedule: str, image_size: int, state_dim: int, action_dim: int) -> TidalPolicy:
    cfg = TidalConfig(
        device="cpu",
        inference_schedule=schedule,
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
            "observation.state": PolicyFeature(FeatureType.STATE, (state_dim,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
    )
    torch.manual_seed(0)
    return TidalPolicy(cfg).eval()


def timed_select_action(policy: TidalPolicy, obs: dict, steps: int) -> tuple[float, float]:
    """(total ms, ms inside backbone/head forwards) over `steps` select_action calls."""
    inside = [0.0]
    sched = policy._loop
    encode, generate = sched.encode, sched.generate

    def timed(fn):
        def wrapper(*args):
            t0 = time.perf_counter()
            out = fn(*args)
            inside[0] += time.perf_counter() - t0
            return out

        return wrapper

    sched.encode, sched.generate = timed(encode), timed(generate)
    try:
        policy.reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            policy.select_action(obs)
        total = time.perf_counter() - t0
    finally:
        sched.encode, sched.generate = encode, generate
    return total * 1e3, inside[0] * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--state-dim", type=int, default=4)
    parser.add_argument("--action-dim", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument(
        "--episodes", type=int, default=20, help=f"{STEPS}-step select_action runs per schedule"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    policy = make_policy("tidal", args.image_size, args.state_dim, args.action_dim)
    obs = {
        "observation.image": torch.rand(1, 3, args.image_size, args.image_size),
        "observation.state": torch.randn(1, args.state_dim),
        "task": ["intercept the moving cube and put it into the drawer"],
    }
    with torch.inference_mode():
        intent = policy.encode_intent(obs)
        backbone = median_ms(lambda: policy.encode_intent(obs), args.repeats)
        micro = median_ms(lambda: policy.generate_chunk(intent, obs, 1), args.repeats)
        full_steps = TidalConfig(device="cpu", inference_schedule="open_loop").resolved_flow_steps
        full = median_ms(
            lambda: policy.generate_chunk(policy.encode_intent(obs), obs, full_steps), args.repeats
        )

    n_params = sum(p.numel() for p in policy.parameters())
    print(
        f"TIDAL default model: {n_params / 1e6:.2f} M parameters, image {args.image_size}px, "
        f"torch threads {args.threads}, {args.repeats} repeats (medians)\n"
    )
    print("| component | median latency (ms) |")
    print("|---|---|")
    print(f"| backbone forward | {backbone:.2f} |")
    print(f"| micro step (1 head evaluation) | {micro:.2f} |")
    print(f"| full inference (backbone + {full_steps} Euler steps) | {full:.2f} |")
    print(f"| ratio micro / full | {micro / full:.3f} |\n")

    print(
        f"| schedule | backbone calls / {STEPS} steps | head evals / {STEPS} steps | select_action median "
        "(ms/step) "
        f"| outside forwards | mean T_inf per update (ms) | update rate at {CONTROL.fps:g} Hz |"
    )
    print("|---|---|---|---|---|---|---|")
    for schedule in ("open_loop", "replan", "tidal"):
        pol = make_policy(schedule, args.image_size, args.state_dim, args.action_dim)
        with torch.inference_mode():
            runs = [timed_select_action(pol, obs, STEPS) for _ in range(args.episodes)]
        counts = pol.call_counts
        total = statistics.median(r[0] for r in runs)
        outside = statistics.median((r[0] - r[1]) / r[0] for r in runs)
        execute = plan_step(schedule, 0, **pol.config.plan_kwargs).execute  # actions run per chunk update
        t_inf = total / counts.chunks  # compute time per chunk update
        rate = 1e3 / (t_inf + execute * CONTROL.period_ms)
        print(
            f"| {schedule} | {counts.backbone_calls} | {counts.head_evals} | {total / STEPS:.3f} | "
            f"{outside * 100:.2f} % | {t_inf:.2f} | {rate:.1f} Hz |"
        )


if __name__ == "__main__":
    main()
