"""`make demo`: oracle data -> `lerobot-train --policy.type=tidal` -> `lerobot-eval` of one checkpoint run
with TIDAL's schedule and open-loop under non-paused physics, their paired difference, one episode side by
side.

Every stage runs LeRobot's own CLIs (or our collector) as a subprocess and is skipped when its output
exists, so an interrupted demo resumes. The recipe is one that learns `easy` on a CPU in minutes: 32 px
PNG frames, the reproduction's small model (`QUICK_MODEL`), 1,500 steps, and the privileged motion cue
(the true target state: docs/motion.md; the reproduction trains the learned cue). The same checkpoint is
then run with TIDAL's schedule and, as the batch-and-execute baseline, open-loop (one chunk of 16 per
inference), under non-paused physics with the `orin` latency profile, on the same episode seeds: the table's
last row is the paired difference with a 95 % Student t interval over the episodes. `tidal_vs_open_loop.gif`
plays one of those episodes (the first TIDAL caught and open-loop missed) by both, frame for frame in
simulated time: a call's frame stays up for every control step the world ran while it computed.

The console shows one line and one progress bar per stage and the time it took; each stage's own output goes
to the log file it names (`<out>/logs/`), whose last lines are shown if the stage fails. The table, the
per-episode outcomes and the argv go to `<out>/demo.json`.

    python examples/demo.py [--out outputs/demo] [--episodes 60] [--steps 1500] [--eval-episodes 30]
                            [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from gym_intercept.tiers import TIERS
from tqdm import tqdm

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
# (label, --policy.inference_schedule): the rows of the demo's table, both under non-paused physics.
ROWS = (("TIDAL", "tidal"), ("open-loop", "open_loop"))
ZOOM = 4  # the picture enlarges lerobot-eval's videos, the policy's own 32 px view
EPISODE_SEED = 1000  # the first episode's env seed (lerobot-eval's default), the same in both rows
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
    parser.add_argument("--eval-episodes", type=int, default=30, help="episodes per row of the table")
    parser.add_argument("--seed", type=int, default=0, help="lerobot-train's seed")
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
                    f"--seed={args.seed}",
                    "--policy.device=cpu",
                    "--policy.push_to_hub=false",
                    "--trackio.enable=false",
                    f"--output_dir={train}",
                ],
                logs / "train.log",
                "train",
                args.steps,
            )

        rows = []
        for number, (label, schedule) in enumerate(ROWS, start=3):
            eval_dir = out / f"eval_{schedule}_non_paused"
            info = eval_dir / "eval_info.json"
            argv = [
                str(BIN / "lerobot-eval"),
                f"--policy.path={ckpt}",
                "--policy.device=cpu",
                f"--policy.inference_schedule={schedule}",
                "--env.type=intercept",
                f"--env.task={args.task}",
                "--env.image_size=32",
                "--env.protocol=non_paused",
                "--env.latency_source=declared",
                # the plugin fills --env.call_pattern in from the schedule
                "--env.latency_profile=orin",
                f"--env.held_log_path={eval_dir / 'held.jsonl'}",
                f"--eval.n_episodes={args.eval_episodes}",
                "--eval.batch_size=1",
                f"--seed={EPISODE_SEED}",
                f"--output_dir={eval_dir}",
            ]
            if info.exists():
                print(f"[{number}/{count}] evaluate {label}: {info} exists, kept", flush=True)
            else:
                (eval_dir / "held.jsonl").unlink(missing_ok=True)  # an interrupted run's episodes
                stage(
                    number,
                    count,
                    f"evaluate {label}, non-paused ({args.eval_episodes} episodes, lerobot-eval)",
                    argv,
                    logs / f"eval_{schedule}_non_paused.log",
                    "eval",
                    args.eval_episodes,
                )
            rows.append(dict(label=label, schedule=schedule, eval_dir=eval_dir, argv=argv[1:]))
    except StageFailed as failure:
        sys.exit(str(failure))

    report = summarize(rows)
    report["picture"] = side_by_side(rows, report["episode_seeds"], out / "tidal_vs_open_loop.gif")
    report |= dict(task=args.task, training_seed=args.seed, steps=args.steps, demonstrations=args.episodes)
    (out / "demo.json").write_text(json.dumps(report, indent=1) + "\n")

    print(
        f"\nlogs: {logs}   videos: {out}/eval_*/videos   ({(time.perf_counter() - start) / 60:.1f} min this "
        "run)"
    )
    print(
        f"\nOne checkpoint (TIDAL recipe, privileged cue, training seed {args.seed}) on `{args.task}`, "
        "non-paused physics with `orin` latency, the same episode seeds in both rows."
    )
    print(render_table(report))
    picture = report["picture"]
    print(
        f"\n{out / 'tidal_vs_open_loop.gif'}: episode seed {picture['episode_seed']}, TIDAL "
        f"{'caught' if picture['tidal'] else 'missed'} it, open-loop "
        f"{'caught' if picture['open_loop'] else 'missed'} it"
    )


def outcomes(eval_dir: Path) -> tuple[list[int], list[bool]]:
    """Episode seeds and successes of one lerobot-eval run, in episode order."""
    (task,) = json.loads((eval_dir / "eval_info.json").read_text())["per_task"]
    episodes = task["metrics"]["per_episode"]
    return [e["seed"] for e in episodes], [bool(e["success"]) for e in episodes]


def summarize(rows: list[dict]) -> dict:
    """Each row's rate, and TIDAL - open-loop paired by episode seed with a 95 % t interval over episodes."""
    from reproduction.stats import t_interval

    (seeds, tidal), (other_seeds, open_loop) = (outcomes(row["eval_dir"]) for row in rows)
    if seeds != other_seeds:
        raise RuntimeError(f"the rows ran different episodes ({seeds[:3]}... and {other_seeds[:3]}...)")
    differences = np.array(tidal, dtype=float) - np.array(open_loop, dtype=float)
    return {
        "rows": [
            dict(label=row["label"], successes=s, rate=float(np.mean(s)), argv=row["argv"])
            for row, s in zip(rows, (tidal, open_loop))
        ],
        "episode_seeds": seeds,
        "difference": dict(
            mean=float(differences.mean()),
            ci95=t_interval(differences, 0.95) if differences.size >= 2 else None,
        ),
    }


def render_table(report: dict) -> str:
    lines = ["| schedule | success | episodes |", "|---|---|---|"]
    lines += [f"| {row['label']} | {row['rate']:.0%} | {len(row['successes'])} |" for row in report["rows"]]
    difference = report["difference"]
    interval = (
        "no interval" if difference["ci95"] is None else "[{:+.2f}, {:+.2f}]".format(*difference["ci95"])
    )
    lines.append(
        f"| **TIDAL − open-loop** | **{difference['mean']:+.2f}** {interval} | "
        f"{len(report['episode_seeds'])} paired |"
    )
    return "\n".join(lines)


def side_by_side(rows: list[dict], seeds: list[int], path: Path) -> dict:
    """A GIF of one episode played by both rows, in simulated time: lerobot-eval renders the state after each
    call, so each call's frame is shown for the control steps it covered (its held steps and its own, from
    the env's held-step log). The episode is the first with a video that TIDAL caught and open-loop missed
    (else the first whose outcomes differ, else the first)."""
    import av
    from PIL import Image, ImageDraw

    results = [outcomes(row["eval_dir"])[1] for row in rows]
    rendered = min(len(list((row["eval_dir"] / "videos").rglob("eval_episode_*.mp4"))) for row in rows)
    candidates = range(min(rendered, len(seeds)))
    episode = next(
        (i for i in candidates if results[0][i] and not results[1][i]),
        next((i for i in candidates if results[0][i] != results[1][i]), 0),
    )
    timelines = []
    for row in rows:
        (video,) = (row["eval_dir"] / "videos").rglob(f"eval_episode_{episode}.mp4")
        with av.open(str(video)) as container:
            frames = [frame.to_image() for frame in container.decode(video=0)]
        frames = [f.resize((ZOOM * f.width, ZOOM * f.height), Image.Resampling.NEAREST) for f in frames]
        logged = map(json.loads, (row["eval_dir"] / "held.jsonl").read_text().splitlines())
        held = next(record["held"] for record in logged if record["seed"] == seeds[episode])
        # frame 0: after reset; frame k: after call k - 1, which covered held[k - 1] + 1 control steps
        steps = [0] + [k + 1 for k, h in enumerate(held) for _ in range(h + 1)]
        timelines.append([frames[min(k, len(frames) - 1)] for k in steps])
    length = max(len(t) for t in timelines)
    size = timelines[0][0].width
    pictures, durations = [], []  # a frame equal to the one before lengthens it instead
    for t in range(0, length, 2):  # 25 frames a second of simulated time, shown at real time
        canvas = Image.new("RGB", (2 * size + 4, size + 14), "white")
        draw = ImageDraw.Draw(canvas)
        for side, (row, timeline) in enumerate(zip(rows, timelines)):
            canvas.paste(timeline[min(t, len(timeline) - 1)], (side * (size + 4), 14))
            draw.text((side * (size + 4) + 2, 1), row["label"], fill="black")
        if pictures and canvas.tobytes() == pictures[-1].tobytes():
            durations[-1] += 40
        else:
            pictures.append(canvas)
            durations.append(40)
    durations[-1] += 1000  # the last frame holds a second before the loop starts again
    pictures[0].save(path, save_all=True, append_images=pictures[1:], duration=durations, loop=0)
    return dict(
        path=path.name,
        episode_seed=seeds[episode],
        tidal=results[0][episode],
        open_loop=results[1][episode],
        control_steps=length,
    )


if __name__ == "__main__":
    main()
