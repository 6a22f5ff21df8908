"""`make demo`: oracle data -> `lerobot-train --policy.type=tidal` -> `lerobot-eval`, paused and non-paused.

Every stage runs LeRobot's own CLIs (or our collector) as a subprocess and is skipped when its output
exists, so an interrupted demo resumes. Sized to show the chain on a CPU in a few minutes, not to train
a good policy (docs/reproduction.md runs the experiments).

    python examples/demo.py [--out outputs/demo] [--episodes 30] [--steps 500] [--eval-episodes 6]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from gym_intercept.tiers import TIERS

BIN = Path(sys.executable).parent


def run(cmd: list[str]) -> None:
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"))
    parser.add_argument("--task", default="easy", choices=sorted(TIERS))
    parser.add_argument("--episodes", type=int, default=30, help="oracle episodes to collect")
    parser.add_argument("--steps", type=int, default=500, help="training steps")
    parser.add_argument("--eval-episodes", type=int, default=6)
    args = parser.parse_args()
    out = args.out.resolve()
    data, train = out / "data", out / "train"

    # Collection resumes by itself: rerunning it with a complete dataset is a no-op.
    run([sys.executable, "-m", "gym_intercept.collect", "--task", args.task, "--episodes", str(args.episodes),
         "--root", str(data)])

    ckpt = train / "checkpoints" / "last" / "pretrained_model"
    if not ckpt.exists():
        run([str(BIN / "lerobot-train"), "--policy.type=tidal", "--policy.motion_source=privileged",
             f"--dataset.repo_id=local/intercept_{args.task}", f"--dataset.root={data}",
             f"--steps={args.steps}", "--batch_size=16", "--num_workers=1", f"--save_freq={args.steps}",
             "--log_freq=100", "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false",
             f"--output_dir={train}"])

    results = {}
    for protocol in ("paused", "non_paused"):
        eval_dir = out / f"eval_{protocol}"
        info = eval_dir / "eval_info.json"
        if not info.exists():
            run([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--policy.device=cpu",
                 "--env.type=intercept", f"--env.task={args.task}", f"--env.protocol={protocol}",
                 "--env.latency_source=declared", "--env.latency_profile=orin", "--env.call_pattern=tidal",
                 f"--eval.n_episodes={args.eval_episodes}", "--eval.batch_size=2", f"--output_dir={eval_dir}"])
        results[protocol] = json.loads(info.read_text())["overall"]

    print(f"\nTIDAL (privileged motion cue) on {args.task}, {args.eval_episodes} episodes per protocol:")
    print("| protocol | success | episodes |\n|---|---|---|")
    for protocol, overall in results.items():
        print(f"| {protocol} | {overall['pc_success']:.0f} % | {overall['n_episodes']} |")
    print(f"\nvideos: {out}/eval_*/videos")


if __name__ == "__main__":
    main()
