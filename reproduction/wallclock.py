"""The latency league on the wall clock: `lerobot-rollout` drives `intercept_sim` (physics at 50 Hz of real
time, never waiting for the policy) with a league run's first-seed models through LeRobot's `sync`, `rtc` and
`remote` inference, every backbone call costing `--backbone-ms` of real compute on this CPU.

    python -m reproduction.wallclock [--run results/league] [--backbone-ms 100] [--seconds 90] [--publish DIR]

The league's models are small (a backbone forward takes a few ms here), so each row's checkpoint runs its
backbone `backbone_compute_repeats` times per call (TidalConfig; the last result is used): a call then costs
the real compute of a backbone that many times as heavy, on the cores the physics and the control loop share,
while the action head keeps its own cost. The repeat count is the backbone's median time measured here,
divided into `--backbone-ms`. lerobot-rollout's local inference cannot hand a policy the gripper contact, so
the models are the run's no-contact recipes (trained here at the run's budget if missing). One training seed
and a few episodes a row: reported beside the league's declared protocols, not pooled with them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from chunk_timing import CONTROL
from gym_intercept.tiers import TIERS

from reproduction import stages
from reproduction.deployment import READY, gaps_ms, run_rollout, write_results
from reproduction.league import ASYNC_HORIZON, LEAGUE_TEST_BASE
from reproduction.presets import PRESETS
from reproduction.processes import OFFLINE_ENV, free_port, stop, wait_for
from reproduction.report import commit, cpu

TIER = "hard"
SEED = 0  # the training seed whose models run, on that seed's first league test episodes
# LeRobot's `rtc` engine: the next chunk is requested when s = 8 actions are left (the league's execution
# horizon), computed in a background thread, and takes over when it arrives; with RTC it is guided towards the
# previous one.
RTC_ENGINE = (
    "--inference.type=rtc",
    f"--inference.queue_threshold={ASYNC_HORIZON}",
    f"--inference.rtc.execution_horizon={ASYNC_HORIZON}",
    "--inference.rtc.max_guidance_weight=1",
)


@dataclass(frozen=True)
class Row:
    name: str
    method: str
    recipe: str
    path: str  # sync | rtc | remote
    settings: tuple[tuple[str, object], ...]  # config.json fields of the row's checkpoint
    flags: tuple[str, ...] = ()  # lerobot-rollout's --inference.* flags


BASELINE, TIDAL = "baseline_motion_nocontact", "tidal_nocontact"
SYNC = ("--inference.type=sync",)
# A chunk request of the baseline plays s actions (its n_action_steps, which LeRobot reads as the execution
# steps).
ASYNC_BASELINE = (("inference_schedule", "replan"), ("n_action_steps", ASYNC_HORIZON))
ROWS = (
    Row("open_loop", "Open-loop", BASELINE, "sync", (("inference_schedule", "open_loop"),), SYNC),
    Row("replan", "Replan", BASELINE, "sync", (("inference_schedule", "replan"),), SYNC),
    Row(
        "async_chunking",
        "Async chunking (s = 8)",
        BASELINE,
        "rtc",
        ASYNC_BASELINE,
        (*RTC_ENGINE, "--inference.rtc.enabled=false"),
    ),
    Row("rtc", "RTC (s = 8)", BASELINE, "rtc", ASYNC_BASELINE, (*RTC_ENGINE, "--inference.rtc.enabled=true")),
    Row("tidal", "TIDAL", TIDAL, "sync", (("inference_schedule", "tidal"),), SYNC),
    Row(
        "tidal_async_refresh",
        "TIDAL + async intent refresh",
        TIDAL,
        "sync",
        (("inference_schedule", "tidal"), ("async_intent_refresh", True)),
        SYNC,
    ),
    Row(
        "tidal_rtc",
        "TIDAL + RTC (s = 8)",
        TIDAL,
        "rtc",
        (("inference_schedule", "tidal"),),
        (*RTC_ENGINE, "--inference.rtc.enabled=true"),
    ),
    Row("tidal_remote", "TIDAL, remote", TIDAL, "remote", (("inference_schedule", "tidal"),)),
)


def ensure_models(run: Path, preset_name: str) -> None:
    """The run's first-seed no-contact models, trained at the run's preset's budget where missing."""
    jobs = [(recipe, SEED) for recipe in dict.fromkeys(row.recipe for row in ROWS)]
    stages.train(PRESETS[preset_name], run, "cpu", jobs=jobs)


def row_checkpoint(run: Path, row: Row, repeats: int, out: Path) -> Path:
    """The first-seed checkpoint with the row's settings and the backbone's repeat count in its
    config.json."""
    target = out / "checkpoints" / row.name
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(stages.checkpoint(run, row.recipe, SEED), target)
    config = json.loads((target / "config.json").read_text())
    config.update(dict(row.settings), backbone_compute_repeats=repeats)
    (target / "config.json").write_text(json.dumps(config, indent=4))
    return target


def call_times(checkpoint: Path, repeats: int, calls: int = 30) -> dict[str, float]:
    """Median ms, one torch thread (as in the rollouts), of a backbone forward and of the calls a row makes:
    TIDAL's macro (backbone + one Euler step) and micro call, the baseline's full call (backbone + its Euler
    steps)."""
    import torch

    from lerobot_policy_tidal import TidalPolicy

    torch.set_num_threads(1)
    policy = TidalPolicy.from_pretrained(checkpoint).eval()
    size = policy.config.input_features[policy.image_keys[0]].shape[-1]
    obs = {key: torch.rand(1, 3, size, size) for key in policy.image_keys}
    obs["observation.state"] = torch.zeros(1, policy.config.robot_state_feature.shape[0])

    def median_ms(fn) -> float:
        for _ in range(3):
            fn()
        times = []
        for _ in range(calls):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return round(1000 * float(np.median(times)), 2)

    with torch.no_grad():
        images, tasks = [obs[key] for key in policy.image_keys], [""]
        intent = policy.encode_intent(obs)
        flow_steps = policy.config.resolved_flow_steps
        policy.config.backbone_compute_repeats = repeats
        return {
            "backbone_ms": median_ms(lambda: policy.backbone(images, tasks)),
            "call_ms": median_ms(lambda: policy.generate_chunk(policy.encode_intent(obs), obs, flow_steps)),
            "head_ms": median_ms(lambda: policy.generate_chunk(intent, obs, flow_steps)),
            "flow_steps": flow_steps,
        }


def rollout_argv(
    row: Row,
    ckpt: Path,
    server: dict | None,
    run_dir: Path,
    image_size: int,
    seconds: float,
    episode_steps: int | None = None,
) -> list[str]:
    from lerobot_policy_tidal.cli.server_config import SCHEDULE_FLAGS, remote_inference_args

    robot = [
        "--robot.type=intercept_sim",
        f"--robot.task={TIER}",
        f"--robot.image_size={image_size}",
        *([f"--robot.episode_steps={episode_steps}"] if episode_steps else []),
        "--robot.float_observations=state",
        f"--robot.seed={LEAGUE_TEST_BASE}",
        f"--robot.episode_log_path={run_dir / 'episodes.jsonl'}",
        "--robot.log_command_times=true",
        f"--robot.calibration_dir={run_dir / 'calibration'}",
    ]
    inference = (
        [*remote_inference_args(server), *SCHEDULE_FLAGS]
        if row.path == "remote"
        else [f"--policy.path={ckpt}", *row.flags, "--device=cpu"]
    )
    return [
        str(stages.BIN / "lerobot-rollout"),
        "--strategy.type=base",
        *robot,
        *inference,
        f"--fps={CONTROL.fps:g}",
        f"--duration={seconds:g}",
        "--return_to_initial_position=false",
        f"--task={TIERS[TIER].description}",
    ]


def summarise(row: Row, records: list[dict], ended: str) -> dict:
    """Success over the episodes that ended (the one the stop cut short is left out) and the arm's command
    stream."""
    done = [r for r in records if r["end"] != "interrupted"]
    gaps = gaps_ms(records)
    seconds = sum(r["duration_s"] for r in records)
    return {
        **dataclasses.asdict(row),
        "name": row.name,
        "ended": ended,
        "episodes": len(done),
        "successes": sum(r["success"] for r in done),
        "commands_per_s": round(sum(r["commands"] for r in records) / seconds, 1),
        "ticks_missed": sum(r["ticks_missed"] for r in records),
        "gap_ms": {
            "median": round(float(np.median(gaps)), 1),
            "p95": round(float(np.percentile(gaps, 95)), 1),
            "max": round(float(gaps.max()), 1),
        },
        "load_average": round(os.getloadavg()[0], 2),
        "records": records,
    }


def measure(
    run: Path, out: Path, repeats: int, seconds: float, env: dict, rows=ROWS, episode_steps: int | None = None
) -> list[dict]:
    """One lerobot-rollout process a row (`episode_steps`: a shorter time budget than the tier's, for
    tests)."""
    import yaml
    from gym_intercept.lerobot_config import CAMERA_KEY

    from lerobot_policy_tidal import TidalConfig
    from lerobot_policy_tidal.cli.server_config import server_config

    cells = []
    for row in rows:
        ckpt = row_checkpoint(run, row, repeats, out)
        image_size = TidalConfig.from_pretrained(ckpt).input_features[CAMERA_KEY].shape[-1]
        run_dir = out / row.name
        shutil.rmtree(run_dir, ignore_errors=True)
        server = server_argv = process = None
        if row.path == "remote":
            server = server_config(
                ckpt, deployment=row.name.replace("_", "-"), port=free_port(), device="cpu"
            )
            config_path = out / f"{row.name}.yaml"
            config_path.write_text(yaml.safe_dump(server, sort_keys=False))
            server_argv = [str(stages.BIN / "lerobot-policy-server"), f"--config_path={config_path}"]
            log = out / f"{row.name}-server.log"
            with open(log, "w") as f:
                process = subprocess.Popen(server_argv, stdout=f, stderr=subprocess.STDOUT, cwd=out, env=env)
            wait_for(lambda: READY in log.read_text(), 300, process, f"{server_argv[0]} (log {log})")
        try:
            argv = rollout_argv(row, ckpt, server, run_dir, image_size, seconds, episode_steps)
            records, ended = run_rollout(argv, run_dir, env, seconds)
        finally:
            if process is not None:
                stop(process, signal.SIGINT)
        cell = {**summarise(row, records, ended), "argv": argv, "server_argv": server_argv}
        print(
            {k: cell[k] for k in ("name", "ended", "episodes", "successes", "commands_per_s", "gap_ms")},
            flush=True,
        )
        cells.append(cell)
    return cells


def render(results: dict, dest: Path) -> None:
    t = results["call_times"]
    md = [
        f"# The latency league on the wall clock (`{TIER}`, lerobot-rollout on intercept_sim)",
        "",
        "Written by `python -m reproduction.wallclock` "
        f"(`{' '.join(results['argv'])}`): LeRobot {results['lerobot']}, this repository at "
        f"`{results['commit']}`, "
        f"{results['machine']}, each process with one torch thread. Models: the first training seed's "
        f"no-contact TIDAL and baseline models of `{results['run']}` ({results['preset']} preset's budget). "
        f"Every backbone call runs the backbone {results['repeats']} times (a forward took "
        f"{t['tidal']['backbone_ms']} ms here, `--backbone-ms {results['backbone_ms']:g}`): measured in one "
        f"process, a TIDAL macro call took {t['tidal']['call_ms']} ms and a micro call "
        f"{t['tidal']['head_ms']} ms, a "
        f"baseline call ({t['baseline']['flow_steps']} Euler steps) {t['baseline']['call_ms']} ms. Each row "
        "is one "
        f"`lerobot-rollout` process of {results['seconds']:g} s with the physics at 50 Hz of real time; "
        "episodes "
        f"start from seed {LEAGUE_TEST_BASE} (the league's first test episodes of seed {SEED}), the one the "
        "stop "
        "cut short left out. One seed and a few episodes a row: these rates are beside the league's declared "
        "protocols, not pooled with them, and a difference of a few episodes here is noise.",
        "",
        "| method | path | successes / episodes | commands/s | tick gap median / p95 / max (ms) | ticks "
        "missed | "
        "load | ended |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in results["cells"]:
        g = c["gap_ms"]
        md.append(
            f"| {c['method']} | {c['path']} | {c['successes']} / {c['episodes']} | {c['commands_per_s']} | "
            f"{g['median']} / {g['p95']} / {g['max']} | {c['ticks_missed']} | {c['load_average']} | "
            f"{c['ended']} |"
        )
    md += [
        "",
        "Paths: `sync` runs `select_action` on the control tick (TIDAL's schedule, or replan's and "
        "open-loop's; "
        "with async intent refresh the backbone runs in a background thread); `rtc` is LeRobot's background "
        f"chunking engine, requesting the next chunk when {ASYNC_HORIZON} actions are left, plain "
        "(`--inference.rtc.enabled=false`: asynchronous chunking) or guided (RTC, weight 1); `remote` is "
        "lerobot-policy-server on 127.0.0.1 with one request per served slice. `results.json` has each "
        "process's argv and every episode record.",
    ]
    (dest / "README.md").write_text("\n".join(md) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m reproduction.wallclock", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--run", type=Path, default=Path("results/league"), help="a league run directory")
    parser.add_argument("--preset", default="league", choices=sorted(PRESETS), help="the run's preset")
    parser.add_argument("--backbone-ms", type=float, default=100.0, help="real compute of one backbone call")
    parser.add_argument("--seconds", type=float, default=90.0, help="wall-clock seconds of each rollout")
    parser.add_argument("--out", type=Path, default=Path("outputs/wallclock"), help="working directory")
    parser.add_argument("--publish", type=Path, default=Path("docs/results/league_wallclock"))
    parser.add_argument(
        "--report-only", action="store_true", help="rebuild README.md from --publish's results.json"
    )
    args = parser.parse_args(argv)
    publish = args.publish.resolve()
    if args.report_only:
        return render(json.loads((publish / "results.json").read_text()), publish)
    if args.seconds <= 0 or args.backbone_ms <= 0:
        parser.error("--seconds and --backbone-ms must be positive")
    from importlib.metadata import version

    run, out = args.run.resolve(), args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    ensure_models(run, args.preset)
    env = {**os.environ, **OFFLINE_ENV, "OMP_NUM_THREADS": "1"}
    backbone = call_times(stages.checkpoint(run, TIDAL, SEED), 1)["backbone_ms"]
    repeats = max(1, round(args.backbone_ms / backbone))
    times = {
        "tidal": call_times(stages.checkpoint(run, TIDAL, SEED), repeats),
        "baseline": call_times(row_checkpoint(run, ROWS[1], repeats, out), repeats),
    }
    cells = measure(run, out, repeats, args.seconds, env)
    results = {
        "argv": ["python", "-m", "reproduction.wallclock", *(sys.argv[1:] if argv is None else argv)],
        "lerobot": version("lerobot"),
        "commit": commit(),
        "machine": f"{cpu()}, {os.cpu_count()} cores",
        "run": str(args.run),
        "preset": args.preset,
        "backbone_ms": args.backbone_ms,
        "repeats": repeats,
        "call_times": times,
        "seconds": args.seconds,
        "cells": cells,
    }
    write_results(results, out, publish, render)


if __name__ == "__main__":
    main()
