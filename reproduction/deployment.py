"""The deployment paths side by side on `intercept_sim` (physics on the wall clock, real compute on this machine).

    python -m reproduction.deployment --run results/quick [--episodes 10] [--publish docs/results/deployment]

The models are the run's first-seed models without the contact gate (lerobot-rollout hands a policy no
contact signal): TIDAL, and the baseline as open-loop and as replan. Each goes through every path a
LeRobot user deploys with:

- `sync`: `lerobot-rollout --inference.type=sync`, one `select_action` per 20 ms tick, inline;
- `sync + async refresh` (TIDAL only): the same with `async_intent_refresh`, the backbone in a background
  thread;
- `async server`: this package's policy server and LeRobot's own `robot_client`, on 127.0.0.1, with
  LeRobot's default `chunk_size_threshold=0.5` and `aggregate_fn_name=weighted_average`, and as many
  actions per request as the schedule executes per chunk, plus the one the client drops (N + 1 = 5 for
  `tidal` and `replan`; `open_loop` H = 16, of which it executes 15).

Every (method, path) runs the same `--episodes` easy episodes: robot seeds `test_seed_base(0) + k`, the
episode seeds of the run's first-seed test cells, each in a fresh process (nothing resets the policy when
the cell resets itself; docs/deployment.md). The robot logs each command's arrival; the gaps between
arrivals are the control loop's ticks as the arm sees them (20 ms when every call fits its tick). Writes
`results.json` (every episode record and command), `tables.md` and `tick_gaps.png` to `--publish`.
"""

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gym_intercept.tiers import TIERS
from lerobot_policy_tidal import TidalConfig
from lerobot_policy_tidal.inference_schedule import plan_step
from reproduction import stats
from reproduction.cells import DEPLOYABLE_ROWS
from reproduction.processes import OFFLINE_ENV, free_port, stop, wait_for
from reproduction.report import commit, cpu, rebuild
from reproduction.seeds import test_seed_base
from reproduction.stages import BIN, checkpoint

TIER = "easy"
RENAME = '{"observation.images.workspace": "observation.image"}'
PATHS = ("sync", "sync + async refresh", "async server")
RESAMPLES = 10_000


@dataclass(frozen=True)
class Cell:
    method: str  # a DEPLOYABLE_ROWS row
    recipe: str
    schedule: str
    path: str

    @property
    def name(self) -> str:
        return f"{self.recipe}-{self.schedule}-{self.path.replace(' + ', '-').replace(' ', '_')}"


def cells() -> list[Cell]:
    return [Cell(row, recipe, schedule, path) for row, recipe, schedule, _ in DEPLOYABLE_ROWS for path in PATHS
            if path != "sync + async refresh" or schedule == "tidal"]


def derived_checkpoint(run: Path, cell: Cell, out: Path) -> Path:
    """The run's checkpoint with the cell's schedule and refresh mode in its config.json: the policy server
    loads a checkpoint as saved, so every path gets its schedule the same way."""
    source = checkpoint(run, cell.recipe, 0)
    if not source.is_dir():
        raise FileNotFoundError(f"{source}: no first-seed checkpoint of {cell.recipe}; train it with "
                                f"`python -m reproduction --preset quick --stages train` (recipe {cell.recipe}).")
    target = out / "checkpoints" / cell.name
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(source, target)
    config = json.loads((target / "config.json").read_text())
    config.update(inference_schedule=cell.schedule, async_intent_refresh=cell.path == "sync + async refresh")
    (target / "config.json").write_text(json.dumps(config, indent=4))
    return target


def robot_args(run_dir: Path, image_size: int, episode_steps: int | None, seed: int) -> list[str]:
    budget = [] if episode_steps is None else [f"--robot.episode_steps={episode_steps}"]
    return ["--robot.type=intercept_sim", f"--robot.task={TIER}", f"--robot.image_size={image_size}", *budget,
            f"--robot.seed={seed}", f"--robot.episode_log_path={run_dir / 'episodes.jsonl'}",
            "--robot.log_command_times=true", f"--robot.calibration_dir={run_dir / 'calibration'}",
            f"--task={TIERS[TIER].description}"]


def executed_per_chunk(config: TidalConfig) -> int:
    """Actions of a new chunk that the policy's own schedule executes (N, or H for open_loop)."""
    return plan_step(config.inference_schedule, 0, **config.plan_kwargs).execute


def actions_per_request(config: TidalConfig) -> int:
    """The client drops a chunk's first action (its timestep has been executed), so a request of k actions
    executes k - 1: N + 1 for the schedules that execute N per chunk; H for open_loop (H - 1 executed)."""
    return min(executed_per_chunk(config) + 1, config.chunk_size)


def run_cell(cell: Cell, ckpt: Path, config: TidalConfig, cell_dir: Path, args: argparse.Namespace, env: dict,
             port: int) -> list[str]:
    """One deployment process per episode (seed test_seed_base(0) + k), stopped once the robot has logged
    that episode: neither lerobot-rollout's default strategy nor the async client resets the policy when the
    cell resets itself, and a policy that runs on into the next episode fails it. Returns the first argv."""
    argvs = [run_episode(cell, ckpt, config, cell_dir / f"episode{k}", args, env, port, test_seed_base(0) + k)
             for k in range(args.episodes)]
    return argvs[0]


def run_episode(cell: Cell, ckpt: Path, config: TidalConfig, run_dir: Path, args: argparse.Namespace, env: dict,
                port: int, seed: int) -> list[str]:
    run_dir.mkdir(parents=True)
    image_size = config.image_features["observation.image"].shape[-1]
    robot = robot_args(run_dir, image_size, args.episode_steps, seed)
    if cell.path == "async server":
        argv = [sys.executable, "-m", "lerobot.async_inference.robot_client", *robot,
                f"--server_address=127.0.0.1:{port}", "--policy_type=tidal",
                f"--pretrained_name_or_path={ckpt}", "--policy_device=cpu", "--fps=50",
                f"--actions_per_chunk={actions_per_request(config)}", "--chunk_size_threshold=0.5",
                "--aggregate_fn_name=weighted_average"]
    else:
        argv = [str(BIN / "lerobot-rollout"), *robot, f"--policy.path={ckpt}", "--inference.type=sync", "--fps=50",
                "--duration=0", f"--rename_map={RENAME}", "--return_to_initial_position=false"]
    log = run_dir / "process.log"
    episodes_path = run_dir / "episodes.jsonl"
    print(f"{cell.method}, {cell.path}, seed {seed}: {' '.join(argv[1:])}", flush=True)
    with open(log, "w") as f:
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, cwd=run_dir, env=env)
        try:
            wait_for(lambda: len(complete(episodes_path)) >= 1, 300, proc, f"episode {seed} of {cell.name} (log {log})")
        finally:
            stop(proc, signal.SIGINT, timeout=10)  # LeRobot's robot_client may ignore it; it is then killed
    return [Path(argv[0]).name if argv[0] != sys.executable else "python", *argv[1:]]


def complete(path: Path) -> list[dict]:
    """The episodes that ended by success or by the time budget (not cut short by the stop)."""
    if not path.is_file():
        return []
    return [r for r in map(json.loads, path.read_text().splitlines()) if r["end"] != "interrupted"]


def tick_gaps_ms(records: list[dict]) -> np.ndarray:
    """The gaps between successive command arrivals within each episode, in ms."""
    return np.concatenate([np.diff(r["command_times_s"]) * 1000 for r in records])


def summarise(cell: Cell, records: list[dict], logged: list[dict], server_text: str | None,
              executed: int) -> dict:
    """`records`: the cell's first episodes, which every figure but the server's request rate comes from;
    `logged`: every episode the robot logged while the client ran (its requests are not per episode)."""
    seconds = sum(r["duration_s"] for r in records)
    commands = sum(r["commands"] for r in records)
    gaps_ms = tick_gaps_ms(records)
    if server_text is None:  # one select_action per command; a new chunk every `executed` of them
        chunks_per_s = commands / executed / seconds
    else:
        requests = len(re.findall(r"Running inference for observation #\d+", server_text))
        chunks_per_s = requests / sum(r["duration_s"] for r in logged)
    rate = stats.bootstrap_rate([{"successes": [int(r["success"]) for r in records]}], resamples=RESAMPLES)
    return {
        **asdict(cell), "name": cell.name, "episodes": len(records), "successes": sum(r["success"] for r in records),
        "success": rate, "seconds": round(seconds, 1), "commands_per_s": round(commands / seconds, 1),
        "chunks_per_s": round(chunks_per_s, 2),
        "ticks_without_command": round(1 - commands / sum(r["sim_steps"] for r in records), 3),
        "ticks_missed": sum(r["ticks_missed"] for r in records),
        "gap_ms": {"median": round(float(np.median(gaps_ms)), 1), "p99": round(float(np.percentile(gaps_ms, 99)), 1),
                   "max": round(float(gaps_ms.max()), 1)},
    }


def render(results: dict, dest: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    md = ["# Deployment paths on intercept_sim (easy, wall clock)", "",
          f"Commit `{results['commit']}`; {results['machine']}. Models: the first-seed models without the contact "
          f"gate of a reproduction run (recipes {', '.join(sorted({c['recipe'] for c in results['cells']}))}). "
          f"{results['episodes']} episodes per row, robot seeds {test_seed_base(0)} + k (the same episodes in every "
          "row). "
          "Success: rate and 95 % bootstrap interval over episodes (one training seed: the interval says nothing "
          "about training variance). Commands/s: `send_action` calls per second of robot time. Chunks/s: new "
          "action chunks (sync: commands / actions executed per chunk; async server: requests in its log). Tick "
          "gap: time between successive commands at the robot.", "",
          "| method | path | success | commands/s | chunks/s | ticks without a new command | ticks missed | "
          "tick gap median / p99 / max (ms) |", "|---|---|---|---|---|---|---|---|"]
    for c in results["cells"]:
        s, g = c["success"], c["gap_ms"]
        md.append(f"| {c['method']} | {c['path']} | {s['mean']:.2f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}] "
                  f"({c['successes']}/{c['episodes']}) | {c['commands_per_s']} | {c['chunks_per_s']} | "
                  f"{c['ticks_without_command']:.1%} | {c['ticks_missed']} | {g['median']} / {g['p99']} / {g['max']} |")
    md += ["", "![tick gaps](tick_gaps.png)", ""]
    (dest / "tables.md").write_text("\n".join(md) + "\n")

    fig, ax = plt.subplots(figsize=(8, 3.6))
    gaps = [tick_gaps_ms(c["records"]) for c in results["cells"]]
    ax.boxplot(gaps, whis=(1, 99), showfliers=True, flierprops={"markersize": 2})
    ax.set_xticks(range(1, len(gaps) + 1),
                  [f"{c['method']}\n{c['path']}" for c in results["cells"]], fontsize=6)
    ax.set_yscale("log")
    ax.axhline(20, color="gray", ls="--", lw=1)
    ax.set(ylabel="gap between commands (ms)", title="Control ticks as the arm sees them (whiskers: p1-p99)")
    fig.tight_layout()
    fig.savefig(dest / "tick_gaps.png", dpi=120, metadata={"Software": None})
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m reproduction.deployment", description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, default=Path("results/quick"), help="a reproduction run directory")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per (method, path)")
    parser.add_argument("--episode-steps", type=int, default=None,
                        help="time budget in 20 ms ticks (default: the tier's); shorter only to try the script out")
    parser.add_argument("--out", type=Path, default=Path("outputs/deployment"), help="working directory")
    parser.add_argument("--publish", type=Path, default=Path("docs/results/deployment"))
    parser.add_argument("--report-only", action="store_true", help="rebuild tables.md and the plot from "
                        "--publish's results.json")
    args = parser.parse_args(argv)
    publish = args.publish.resolve()
    if args.report_only:
        return rebuild(publish, render)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    run, out = args.run.resolve(), args.out.resolve()
    env = {**os.environ, **OFFLINE_ENV}
    server_port = free_port()
    server_log = out / "server.log"
    out.mkdir(parents=True, exist_ok=True)
    server_cmd = [sys.executable, "-m", "lerobot_policy_tidal.cli.policy_server", "--host=127.0.0.1",
                  f"--port={server_port}", "--fps=50", f"--rename_map={RENAME}"]
    summaries = []
    with open(server_log, "w") as log:
        server = subprocess.Popen(server_cmd, stdout=log, stderr=subprocess.STDOUT, cwd=out, env=env)
        try:
            wait_for(lambda: "PolicyServer started" in server_log.read_text(), 300, server, "policy server start")
            for cell in cells():
                cell_dir = out / cell.name
                shutil.rmtree(cell_dir, ignore_errors=True)
                cell_dir.mkdir(parents=True)
                ckpt = derived_checkpoint(run, cell, out)
                config = TidalConfig.from_pretrained(ckpt)
                offset = len(server_log.read_text())
                command = run_cell(cell, ckpt, config, cell_dir, args, env, server_port)
                logs = [cell_dir / f"episode{k}" / "episodes.jsonl" for k in range(args.episodes)]
                logged = [json.loads(line) for log in logs for line in log.read_text().splitlines()]
                records = [complete(log)[0] for log in logs]
                server_text = server_log.read_text()[offset:] if cell.path == "async server" else None
                summary = summarise(cell, records, logged, server_text, executed_per_chunk(config))
                summaries.append({**summary, "command": command, "records": records})
                print({k: summary[k] for k in ("name", "successes", "commands_per_s", "chunks_per_s", "gap_ms")},
                      flush=True)
        finally:
            stop(server, signal.SIGTERM)
    results = {"commit": commit(), "machine": f"{cpu()}, {os.cpu_count()} cores", "run": str(args.run),
               "episodes": args.episodes, "episode_steps": args.episode_steps,
               "server_command": ["python", *server_cmd[1:]],
               "cells": summaries}
    publish.mkdir(parents=True, exist_ok=True)
    # The paths of this machine written as <out> and <run>.
    text = json.dumps(results, indent=1).replace(str(out), "<out>").replace(str(run), "<run>")
    (publish / "results.json").write_text(text)
    render(results, publish)
    print((publish / "tables.md").read_text())


if __name__ == "__main__":
    main()
