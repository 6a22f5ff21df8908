"""`make demo`: oracle data -> `lerobot-train --policy.type=tidal` -> `lerobot-eval`, paused and non-paused.

Every stage runs LeRobot's own CLIs (or our collector) as a subprocess and is skipped when its output
exists, so an interrupted demo resumes. The recipe is one that learns `easy` on a CPU in minutes: 32 px
PNG frames, the reproduction's small model (`QUICK_MODEL`), 1,500 steps, and the privileged motion cue
(the true target state: docs/motion.md; the reproduction trains the learned cue). The same checkpoint is
then run with TIDAL's schedule and, as the batch-and-execute baseline, open-loop (one chunk of 16 per
inference), under non-paused physics with the `orin` latency profile.

The console shows one line and one progress bar per stage and the time it took; each stage's own output goes
to the log file it names (`<out>/logs/`), whose last lines are shown if the stage fails.

    python examples/demo.py [--out outputs/demo] [--episodes 60] [--steps 1500] [--eval-episodes 10]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

from gym_intercept.tiers import TIERS
from tqdm import tqdm

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
# (label, --policy.inference_schedule, --env.protocol): the rows of the demo's table.
ROWS = (
    ("TIDAL", "tidal", "paused"),
    ("TIDAL", "tidal", "non_paused"),
    ("open-loop", "open_loop", "non_paused"),
)
# The progress bar each CLI draws (tqdm) in its log: "<label>: ...| done/total [": the demo's bars follow
# them.
PROGRESS = {  # (pattern, unit)
    "collect": (re.compile(r"collect \w+:[^|]*\|[^|]*\| *(\d+)/(\d+) \["), "ep"),
    "train": (re.compile(r"Training:[^|]*\|[^|]*\| *(\d+)/(\d+) \["), "step"),
    "eval": (re.compile(r"Stepping through eval batches:[^|]*\|[^|]*\| *(\d+)/(\d+) \["), "ep"),
}
FAILED_LINES = 25  # lines of a failed stage's log shown on the console


class StageFailed(RuntimeError):
    pass


def stage(number: int, count: int, title: str, cmd: list[str], log: Path, progress: str, total: int) -> float:
    """Run one stage with its output in `log`, a progress bar read off that output, and its time printed."""
    print(f"[{number}/{count}] {title}  (log: {log})", flush=True)
    start = time.perf_counter()
    log.parent.mkdir(parents=True, exist_ok=True)
    pattern, unit = PROGRESS[progress]
    with log.open("w") as out, tqdm(total=total, desc=f"      {progress}", leave=False, unit=unit) as bar:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
        while proc.poll() is None:
            time.sleep(0.5)
            found = pattern.findall(log.read_text(errors="replace")[-4000:])
            if found and int(found[-1][0]) != bar.n:
                bar.update(int(found[-1][0]) - bar.n)
    elapsed = time.perf_counter() - start
    if proc.returncode != 0:
        tail = log.read_text(errors="replace").splitlines()[-FAILED_LINES:]
        print("\n".join(tail), file=sys.stderr)
        raise StageFailed(
            f"[{number}/{count}] {title} failed (exit {proc.returncode}); its whole output is in {log}"
        )
    print(f"      done in {elapsed / 60:.1f} min", flush=True)
    return elapsed


def main() -> None:
    sys.path.insert(0, str(REPO))  # the reproduction package lives beside examples/, not in the install
    from reproduction.presets import QUICK_MODEL

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"))
    parser.add_argument("--task", default="easy", choices=sorted(TIERS))
    parser.add_argument("--episodes", type=int, default=60, help="oracle episodes to collect")
    parser.add_argument("--steps", type=int, default=1500, help="training steps")
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per row of the table")
    parser.add_argument("--num-workers", type=int, default=2, help="lerobot-train's data-loader workers")
    args = parser.parse_args()
    out = args.out.resolve()
    data, train, logs = out / "data", out / "train", out / "logs"
    start = time.perf_counter()
    count = 2 + len(ROWS)

    try:
        # Collection resumes by itself: rerunning it with a complete dataset is a no-op.
        stage(
            1,
            count,
            f"collect {args.episodes} `{args.task}` oracle episodes",
            [
                sys.executable,
                "-m",
                "gym_intercept.collect",
                "--task",
                args.task,
                "--episodes",
                str(args.episodes),
                "--root",
                str(data),
                "--image-size",
                "32",
                "--no-video",
            ],
            logs / "collect.log",
            "collect",
            args.episodes,
        )

        ckpt = train / "checkpoints" / "last" / "pretrained_model"
        if ckpt.exists():
            print(f"[2/{count}] train: {ckpt} exists, kept", flush=True)
        else:
            stage(
                2,
                count,
                f"train TIDAL for {args.steps} steps (lerobot-train)",
                [
                    str(BIN / "lerobot-train"),
                    "--policy.type=tidal",
                    "--policy.motion_source=privileged",
                    *QUICK_MODEL,
                    f"--dataset.repo_id=local/intercept_{args.task}",
                    f"--dataset.root={data}",
                    f"--steps={args.steps}",
                    "--batch_size=24",
                    f"--num_workers={args.num_workers}",
                    f"--save_freq={args.steps}",
                    "--log_freq=150",
                    "--seed=0",
                    "--policy.device=cpu",
                    "--policy.push_to_hub=false",
                    "--trackio.enable=false",
                    f"--output_dir={train}",
                ],
                logs / "train.log",
                "train",
                args.steps,
            )

        results = []
        for number, (label, schedule, protocol) in enumerate(ROWS, start=3):
            eval_dir = out / f"eval_{schedule}_{protocol}"
            info = eval_dir / "eval_info.json"
            if info.exists():
                print(f"[{number}/{count}] evaluate {label} {protocol}: {info} exists, kept", flush=True)
            else:
                stage(
                    number,
                    count,
                    f"evaluate {label}, {protocol.replace('_', '-')} ({args.eval_episodes} episodes, "
                    "lerobot-eval)",
                    [
                        str(BIN / "lerobot-eval"),
                        f"--policy.path={ckpt}",
                        "--policy.device=cpu",
                        f"--policy.inference_schedule={schedule}",
                        "--env.type=intercept",
                        f"--env.task={args.task}",
                        "--env.image_size=32",
                        f"--env.protocol={protocol}",
                        "--env.latency_source=declared",
                        # the plugin fills --env.call_pattern in from the schedule
                        "--env.latency_profile=orin",
                        f"--eval.n_episodes={args.eval_episodes}",
                        "--eval.batch_size=1",
                        f"--output_dir={eval_dir}",
                    ],
                    logs / f"eval_{schedule}_{protocol}.log",
                    "eval",
                    args.eval_episodes,
                )
            results.append((label, protocol, json.loads(info.read_text())["overall"]))
    except StageFailed as failure:
        sys.exit(str(failure))

    print(
        f"\nlogs: {logs}   videos: {out}/eval_*/videos   ({(time.perf_counter() - start) / 60:.1f} min this "
        "run)"
    )
    print(f"\nOne checkpoint (TIDAL recipe, privileged cue) on `{args.task}`; non-paused: `orin` latency.")
    print("| schedule | physics | success | episodes |\n|---|---|---|---|")
    for label, protocol, overall in results:
        print(
            f"| {label} | {protocol.replace('_', '-')} | {overall['pc_success']:.0f} % | "
            f"{overall['n_episodes']} |"
        )


if __name__ == "__main__":
    main()
