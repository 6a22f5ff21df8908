"""lerobot-rollout's `sync` and `remote` inference side by side on `intercept_sim`, as the arm sees them.

    python -m reproduction.deployment (--run results/quick | --stand-ins) [--seconds 30] [--publish DIR]

Commands per second, the gaps between commands and the ticks the physics missed, from the robot's own log.
"""

import argparse
import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from chunk_timing import CONTROL
from gym_intercept.lerobot_config import CAMERA_KEY
from gym_intercept.tiers import TIERS

from lerobot_policy_tidal import TidalConfig
from lerobot_policy_tidal.cli.server_config import SCHEDULE_FLAGS, remote_inference_args, server_config
from lerobot_policy_tidal.inference_schedule import InferenceSchedule
from reproduction import stages
from reproduction.cells import DEPLOYABLE_ROWS
from reproduction.presets import PRESETS
from reproduction.processes import OFFLINE_ENV, free_port, stop, wait_for
from reproduction.report import commit, cpu
from reproduction.seeds import test_seed_base

TIER = "easy"
# The client settings of each path; `remote` is the one whose requests follow the policy's schedule.
REMOTE_FLAGS = {
    "remote": list(SCHEDULE_FLAGS),
    "remote, aligned": [],  # LeRobot's defaults: chunk_merge=aligned, refill_seconds=0.5
}
PATHS = ("sync", *REMOTE_FLAGS)
READY = "Policy server ready"
REPLY = re.compile(r"Policy operation .* type=observation outcome=action")
# The stand-in run: the quick preset's recipes and model size on a few episodes and updates.
STAND_IN_RECIPES = tuple(dict.fromkeys(recipe for _, recipe, _, _ in DEPLOYABLE_ROWS))
STAND_IN = dict(
    episodes=6,
    steps=50,
    motion_steps=50,
    motion_batch=64,
    motion_episodes=0,
    policy_episodes=0,
    num_workers=0,
    side_by_side=1,
)


@dataclass(frozen=True)
class Cell:
    method: str  # a DEPLOYABLE_ROWS row
    recipe: str
    schedule: str
    path: str  # one of PATHS

    @property
    def name(self) -> str:
        return f"{self.recipe}-{self.schedule}-{self.path.replace(', ', '-')}"


def stand_in_run(out: Path) -> Path:
    """A run directory with the first-seed models of DEPLOYABLE_ROWS' recipes, trained briefly: each call
    costs what the quick run's models cost (same size, motion cue and schedule); what they do is untrained."""
    preset = dataclasses.replace(PRESETS["quick"], recipes=STAND_IN_RECIPES, **STAND_IN)
    stages.collect(preset, out)
    stages.pretrain_motion(preset, out)
    stages.train(preset, out, "cpu", jobs=[(recipe, 0) for recipe in STAND_IN_RECIPES])
    return out


def derived_checkpoint(run: Path, method: tuple, out: Path) -> Path:
    """The run's first-seed checkpoint with the row's schedule in its config.json (the server loads it as
    saved)."""
    _, recipe, schedule, _ = method
    source = stages.checkpoint(run, recipe, 0)
    if not source.is_dir():
        raise FileNotFoundError(
            f"--run {run}: no first-seed checkpoint of {recipe} ({source}); train it with "
            f"`python -m reproduction --preset quick --stages train`, or pass --stand-ins."
        )
    target = out / "checkpoints" / f"{recipe}-{schedule}"
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(source, target)
    config = json.loads((target / "config.json").read_text())
    config.update(inference_schedule=schedule, async_intent_refresh=False)
    (target / "config.json").write_text(json.dumps(config, indent=4))
    return target


def rollout_argv(
    cell: Cell, ckpt: Path, cfg: dict | None, run_dir: Path, image_size: int, seconds: float
) -> list[str]:
    robot = [
        "--robot.type=intercept_sim",
        f"--robot.task={TIER}",
        f"--robot.image_size={image_size}",
        "--robot.float_observations=state",
        f"--robot.seed={test_seed_base(0)}",
        f"--robot.episode_log_path={run_dir / 'episodes.jsonl'}",
        "--robot.log_command_times=true",
        f"--robot.calibration_dir={run_dir / 'calibration'}",
    ]
    common = [
        f"--fps={CONTROL.fps:g}",
        f"--duration={seconds:g}",
        "--return_to_initial_position=false",
        f"--task={TIERS[TIER].description}",
    ]
    if cell.path == "sync":
        return [
            str(stages.BIN / "lerobot-rollout"),
            "--strategy.type=base",
            *robot,
            f"--policy.path={ckpt}",
            "--inference.type=sync",
            "--device=cpu",
            *common,
        ]
    return [
        str(stages.BIN / "lerobot-rollout"),
        "--strategy.type=base",
        *robot,
        *remote_inference_args(cfg),
        *REMOTE_FLAGS[cell.path],
        *common,
    ]


def run_rollout(argv: list[str], run_dir: Path, env: dict, seconds: float) -> tuple[list[dict], str]:
    """One lerobot-rollout process: the robot's episode records (the last one cut short by the stop) and how
    it ended, `completed` or the error that ended it early (a fault mid-run is a result, a failed start is
    not)."""
    run_dir.mkdir(parents=True)
    log = run_dir / "process.log"
    print(" ".join(argv[1:]), flush=True)
    with open(log, "w") as f:
        proc = subprocess.run(
            argv, stdout=f, stderr=subprocess.STDOUT, cwd=run_dir, env=env, timeout=seconds + 300
        )
    episodes = run_dir / "episodes.jsonl"
    records = [json.loads(line) for line in episodes.read_text().splitlines()] if episodes.is_file() else []
    if proc.returncode == 0:
        return records, "completed"
    errors = re.findall(r"^[\w.]*(?:Error|Exception): (.+)$", log.read_text(), flags=re.M)
    if not records or not any(r["commands"] for r in records):
        raise RuntimeError(f"{argv[0]} exited {proc.returncode}; log {log}:\n{log.read_text()[-3000:]}")
    return records, f"fault: {errors[-1] if errors else f'exit {proc.returncode}'}"


def summarise(cell: Cell, records: list[dict], ended: str, replies: int | None, executed: int) -> dict:
    """Every figure from the robot's records, but `replies` (the server's chunks; None for sync) and the
    machine's 1-minute load average as the rollout ended (other processes on the machine included)."""
    seconds = sum(r["duration_s"] for r in records)
    commands = sum(r["commands"] for r in records)
    gaps = gaps_ms(records)
    chunks = commands / executed if replies is None else replies  # sync: one new chunk per executed prefix
    return {
        **dataclasses.asdict(cell),
        "name": cell.name,
        "ended": ended,
        "episodes": len(records),
        "seconds": round(seconds, 1),
        "commands": commands,
        "commands_per_s": round(commands / seconds, 1),
        "chunks_per_s": round(chunks / seconds, 2),
        "ticks_without_command": round(1 - commands / sum(r["sim_steps"] for r in records), 3),
        "ticks_missed": sum(r["ticks_missed"] for r in records),
        "gap_ms": {
            "median": round(float(np.median(gaps)), 1),
            "p95": round(float(np.percentile(gaps, 95)), 1),
            "max": round(float(gaps.max()), 1),
        },
        "load_average": round(os.getloadavg()[0], 2),
    }


def gaps_ms(records: list[dict]) -> np.ndarray:
    """The gaps between successive command arrivals within each episode, in ms."""
    return np.concatenate([np.diff(r["command_times_s"]) * 1000 for r in records])


def render(results: dict, dest: Path) -> None:
    """README.md (the table) and tick_gaps.png from results.json alone."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = results["models"]
    md = [
        "# lerobot-rollout's inference paths on intercept_sim (easy, wall clock)",
        "",
        "Written by `python -m reproduction.deployment` "
        f"(`{' '.join(results['argv'])}`): LeRobot {results['lerobot']}, this repository at "
        f"`{results['commit']}`, "
        f"{results['machine']}, every process on the CPU with one torch thread. Models: {models['text']} "
        f"Each row is one `lerobot-rollout --strategy.type=base` process of {results['seconds']:g} s; the "
        "remote "
        "rows talk to one `lerobot-policy-server` on 127.0.0.1 per model (the config from "
        "`python -m lerobot_policy_tidal.cli.server_config`). `results.json` has every process's argv as "
        "run, "
        "the "
        "server configs and every command's arrival.",
        "",
        "- **commands/s**: `send_action` calls per second of robot time; the physics ticks at 50 Hz.",
        "- **chunks/s**: new action chunks; `sync`: commands / actions the schedule executes per chunk; "
        "remote: "
        "the server's replies.",
        "- **tick gap**: time between successive commands at the robot (20 ms when every tick gets one).",
        "- **ticks without a command** and **ticks missed** (slots the physics thread was too late to step).",
        "- **load**: the machine's 1-minute load average as the rollout ended (2 cores; other jobs "
        "included).",
        "- **ended**: `completed` after its duration, or the fault that ended the rollout early (the figures "
        "then "
        "cover the time until then).",
        "- paths: `sync` is `--inference.type=sync`; `remote` is `--inference.type=remote "
        f"{' '.join(REMOTE_FLAGS['remote'])}`; `remote, aligned` is `--inference.type=remote` with LeRobot's "
        "defaults (aligned merge, `refill_seconds=0.5`).",
        "",
        "| method | path | commands/s | chunks/s | ticks without a command | ticks missed | "
        "tick gap median / p95 / max (ms) | load | ended |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in results["cells"]:
        g = c["gap_ms"]
        md.append(
            f"| {c['method']} | {c['path']} | {c['commands_per_s']} | {c['chunks_per_s']} | "
            f"{c['ticks_without_command']:.1%} | {c['ticks_missed']} | {g['median']} / {g['p95']} / "
            f"{g['max']} | "
            f"{c['load_average']} | {c['ended']} |"
        )
    md += [
        "",
        "![tick gaps](tick_gaps.png)",
        "",
        "The tables measured here on LeRobot 0.6.1 (`sync`, `sync` with async intent refresh, and this "
        "package's "
        "former gRPC policy server with LeRobot's `robot_client`; eight episodes a row, with success rates) "
        "are "
        "replaced by these: `git show 1f8aa63:docs/results/deployment/tables.md`. "
        "[policy_reset.md](policy_reset.md) is from LeRobot 0.6.1 too (`examples/policy_reset_check.py`, "
        "which "
        "drives the robot in-process).",
    ]
    (dest / "README.md").write_text("\n".join(md).rstrip() + "\n")

    fig, ax = plt.subplots(figsize=(8, 3.6))
    gaps = [gaps_ms(c["records"]) for c in results["cells"]]
    ax.boxplot(gaps, whis=(5, 95), showfliers=True, flierprops={"markersize": 2})
    short = {"Open-loop baseline": "open-loop", "Compute-heavy replan": "replan"}
    ax.set_xticks(
        range(1, len(gaps) + 1),
        [f"{short.get(c['method'], c['method'])}\n{c['path']}" for c in results["cells"]],
        fontsize=6,
    )
    ax.set_yscale("log")
    ax.axhline(20, color="gray", ls="--", lw=1)
    ax.set(ylabel="gap between commands (ms)", title="Control ticks as the arm sees them (whiskers: p5-p95)")
    fig.tight_layout()
    fig.savefig(dest / "tick_gaps.png", dpi=120, metadata={"Software": None})
    plt.close(fig)


def measure(run: Path, out: Path, seconds: float, env: dict) -> tuple[list[dict], dict]:
    """Every (method, path) cell; returns the cells and the server config of each model."""
    summaries, servers = [], {}
    for method in DEPLOYABLE_ROWS:
        ckpt = derived_checkpoint(run, method, out)
        config = TidalConfig.from_pretrained(ckpt)
        image_size = config.input_features[CAMERA_KEY].shape[-1]
        executed = (
            config.chunk_size
            if config.inference_schedule == InferenceSchedule.OPEN_LOOP
            else config.n_action_steps
        )
        model = f"{method[1]}-{method[2]}"
        cfg = server_config(ckpt, deployment=model.replace("_", "-"), port=free_port(), device="cpu")
        server_yaml = out / f"{model}.yaml"
        server_yaml.write_text(yaml.safe_dump(cfg, sort_keys=False))
        server_argv = [
            str(stages.BIN / "lerobot-policy-server"),
            f"--config_path={server_yaml}",
            "--log_level=DEBUG",
        ]
        servers[model] = {"config": cfg, "argv": server_argv}
        cell = Cell(method[0], method[1], method[2], "sync")
        argv = rollout_argv(cell, ckpt, None, out / cell.name, image_size, seconds)
        records, ended = run_rollout(argv, out / cell.name, env, seconds)
        summaries.append(
            {**summarise(cell, records, ended, None, executed), "argv": argv, "records": records}
        )
        server_log = out / f"{model}-server.log"
        with open(server_log, "w") as f:
            server = subprocess.Popen(server_argv, stdout=f, stderr=subprocess.STDOUT, cwd=out, env=env)
        try:
            wait_for(
                lambda: READY in server_log.read_text(), 300, server, f"{server_argv[0]} (log {server_log})"
            )
            for path in REMOTE_FLAGS:
                cell = Cell(method[0], method[1], method[2], path)
                offset = len(REPLY.findall(server_log.read_text()))
                argv = rollout_argv(cell, ckpt, cfg, out / cell.name, image_size, seconds)
                records, ended = run_rollout(argv, out / cell.name, env, seconds)
                replies = len(REPLY.findall(server_log.read_text())) - offset
                summaries.append(
                    {
                        **summarise(cell, records, ended, replies, executed),
                        "argv": argv,
                        "server_argv": server_argv,
                        "records": records,
                    }
                )
        finally:
            stop(server, signal.SIGINT)
        for s in summaries[-len(PATHS) :]:
            print(
                {
                    k: s[k]
                    for k in ("name", "ended", "commands_per_s", "chunks_per_s", "ticks_missed", "gap_ms")
                },
                flush=True,
            )
    return summaries, servers


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m reproduction.deployment", description=__doc__.split("\n\n")[0]
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        "--run", type=Path, help="a reproduction run directory (its first-seed no-gate models)"
    )
    source.add_argument(
        "--stand-ins",
        action="store_true",
        help="train stand-ins of those models under --out first (the quick preset's size, "
        f"{STAND_IN['steps']} updates on {STAND_IN['episodes']} episodes: the cost of a call, "
        "not its skill)",
    )
    parser.add_argument("--seconds", type=float, default=30.0, help="wall-clock seconds of each rollout")
    parser.add_argument("--out", type=Path, default=Path("outputs/deployment"), help="working directory")
    parser.add_argument("--publish", type=Path, default=Path("docs/results/deployment"))
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="rebuild README.md and the plot from --publish's results.json",
    )
    args = parser.parse_args(argv)
    publish = args.publish.resolve()
    if args.report_only:
        return render(json.loads((publish / "results.json").read_text()), publish)
    if args.run is None and not args.stand_ins:
        parser.error("pass --run RUN or --stand-ins")
    if args.seconds <= 0:
        parser.error("--seconds must be positive")
    out = args.out.resolve()
    env = {**os.environ, **OFFLINE_ENV, "OMP_NUM_THREADS": "1"}
    if args.stand_ins:
        run = stand_in_run(out / "stand-in-run")
        models = {
            "source": "stand-ins",
            **STAND_IN,
            "text": (
                f"stand-ins for the quick run's first-seed models without the contact gate (recipes "
                f"{', '.join(STAND_IN_RECIPES)}): the quick preset's model size, motion "
                f"cue and schedules, trained {STAND_IN['steps']} updates (φ_motion "
                f"{STAND_IN['motion_steps']}) on "
                f"{STAND_IN['episodes']} oracle episodes. A call costs what the run's models' calls cost; "
                "the "
                "arm's "
                "motion is untrained, so no success rate is reported."
            ),
        }
    else:
        run = args.run.resolve()
        models = {
            "source": "run",
            "run": str(args.run),
            "text": (f"the first-seed models without the contact gate of the reproduction run `{args.run}`."),
        }
    for path in PATHS:
        for method in DEPLOYABLE_ROWS:
            shutil.rmtree(out / Cell(method[0], method[1], method[2], path).name, ignore_errors=True)
    from importlib.metadata import version

    summaries, servers = measure(run, out, args.seconds, env)
    results = {
        "argv": ["python", "-m", "reproduction.deployment", *(sys.argv[1:] if argv is None else argv)],
        "lerobot": version("lerobot"),
        "commit": commit(),
        "machine": f"{cpu()}, {os.cpu_count()} cores",
        "seconds": args.seconds,
        "models": models,
        "remote_flags": REMOTE_FLAGS,
        "servers": servers,
        "cells": summaries,
    }
    write_results(results, out, publish, render)


def write_results(results: dict, out: Path, publish: Path, render) -> None:
    """results.json with this machine's paths written as <out> and <bin>, then what `render` builds from it
    alone."""
    publish.mkdir(parents=True, exist_ok=True)
    text = json.dumps(results, indent=1).replace(str(out), "<out>").replace(str(stages.BIN), "<bin>")
    (publish / "results.json").write_text(text)
    render(json.loads(text), publish)
    print((publish / "README.md").read_text())


if __name__ == "__main__":
    main()
