"""Cost per macro step (one intent-backbone call, paper §III-A) next to one micro step (one head evaluation).

    python -m lerobot_policy_tidal.cli.time_backbone --backbone-path DIR_OR_REPO [--device cuda] [--threads 1]

Times a transformers backbone (extra `hf`) and the default conv_transformer with the same action head.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_tidal.configuration_tidal import TidalConfig
from lerobot_policy_tidal.modeling_tidal import TidalPolicy


def median_ms(fn, repeats: int, *, warmup: int = 3, device: str = "cpu") -> float:
    """Median wall time of `fn()` in ms over `repeats` calls, after `warmup` calls (allocator, lazy inits)."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        samples.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(samples)


def measure_macro_step_ms(
    backbone_path: str | None,
    *,
    image_size: int = 64,
    cameras: int = 1,
    state_dim: int = 4,
    action_dim: int = 4,
    task: str = "pick up the cube",
    repeats: int = 20,
    device: str = "cpu",
) -> dict[str, float]:
    """Median ms of one macro step (backbone + intent_proj) and one micro step (one head evaluation).

    `backbone_path=None` measures the default conv_transformer backbone with the same head, for comparison.
    """
    feats = {
        f"observation.images.cam{i}": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size))
        for i in range(cameras)
    }
    feats["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    extra = {"backbone": "transformers", "backbone_path": backbone_path} if backbone_path else {}
    cfg = TidalConfig(
        device=device,
        input_features=feats,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
        **extra,
    )
    torch.manual_seed(0)
    policy = TidalPolicy(cfg).to(device).eval()
    obs = {k: torch.rand(1, 3, image_size, image_size, device=device) for k in feats if "images" in k}
    obs["observation.state"] = torch.randn(1, state_dim, device=device)
    obs["task"] = [task]

    with torch.no_grad():
        intent = policy.encode_intent(obs)
        macro = median_ms(lambda: policy.encode_intent(obs), repeats, device=device)
        micro = median_ms(lambda: policy.generate_chunk(intent, obs, 1), repeats, device=device)
    return {
        "macro_ms": macro,
        "micro_ms": micro,
        "intent_tokens": float(intent.shape[1]),
        "backbone_params_m": sum(p.numel() for p in policy.backbone.parameters()) / 1e6,
    }


def main(argv: list[str] | None = None) -> None:
    """The command line: time a `transformers` backbone's macro step against the default one's and print the
    table."""
    parser = argparse.ArgumentParser(
        description="Cost per macro step of a transformers intent backbone vs the default."
    )
    parser.add_argument(
        "--backbone-path",
        required=True,
        help="local dir or Hub repo id (e.g. a SigLIP or SmolVLM checkpoint; the cost depends on the "
        "architecture, so a random model with the same config times the same)",
    )
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--cameras", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    kw = dict(image_size=args.image_size, cameras=args.cameras, repeats=args.repeats, device=args.device)
    rows = [
        ("conv_transformer (default)", measure_macro_step_ms(None, **kw)),
        (f"transformers: {args.backbone_path}", measure_macro_step_ms(args.backbone_path, **kw)),
    ]
    print(
        f"device={args.device} threads={torch.get_num_threads()} image={args.image_size}px "
        f"cameras={args.cameras} "
        f"repeats={args.repeats} (median ms)"
    )
    print(f"{'backbone':44s} {'params(M)':>9s} {'tokens':>6s} {'macro ms':>9s} {'micro ms':>9s}")
    for name, r in rows:
        print(
            f"{name:44s} {r['backbone_params_m']:9.2f} {int(r['intent_tokens']):6d} {r['macro_ms']:9.2f} "
            f"{r['micro_ms']:9.2f}"
        )


if __name__ == "__main__":
    main()
