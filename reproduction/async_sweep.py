"""LeRobot's async `robot_client` driving `intercept_sim` through `lerobot_policy_tidal.cli.policy_server`, for a
few chunk-aggregation settings of the client; prints the table of docs/async_inference.md.

    python -m reproduction.async_sweep --checkpoint DIR [--seconds 10] [--repeats 2] [--out outputs/async_sweep]

One server serves the settings one after another, `--repeats` rounds (a new client gets a freshly loaded
policy). Each client is
LeRobot's own CLI (`python -m lerobot.async_inference.robot_client`); the only addition is that its
`--debug_visualize_queue_size` writes the queue sizes it recorded (one per executed action, before the pop)
to a JSON file instead of plotting them. Each client runs until the robot has logged `--seconds` of
episodes, then gets Ctrl-C.
"""

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
from pathlib import Path

from gym_intercept.tiers import TIERS

from reproduction.processes import OFFLINE_ENV, free_port, stop, wait_for

TASK = TIERS["easy"].description
RENAME = '{"observation.images.workspace": "observation.image"}'
EPISODE_STEPS = 100  # 2 s episodes at 50 Hz
# (actions_per_chunk, chunk_size_threshold, aggregate_fn_name)
SETTINGS = [(4, 0.5, "weighted_average"), (5, 0.5, "weighted_average"), (16, 0.5, "weighted_average"),
            (5, 1.0, "latest_only")]
# LeRobot's client CLI; the queue sizes go to $QUEUE_SIZES_PATH instead of a matplotlib window.
CLIENT = (
    "import json, os\n"
    "import lerobot.async_inference.robot_client as rc\n"
    "from lerobot.utils.import_utils import register_third_party_plugins\n"
    "def dump(sizes):\n"
    "    with open(os.environ['QUEUE_SIZES_PATH'], 'w') as f:\n"
    "        json.dump(sizes, f)\n"
    "rc.visualize_action_queue_size = dump\n"
    "register_third_party_plugins()\n"
    "rc.async_client()\n"
)


def run_setting(setting, *, checkpoint: Path, port: int, out: Path, seconds: float, env: dict, round_: int) -> Path:
    chunk, threshold, aggregate = setting
    run = out / f"round{round_}_apc{chunk}_thr{threshold}_{aggregate}"
    run.mkdir(parents=True, exist_ok=True)
    episodes = run / "episodes.jsonl"
    episodes.unlink(missing_ok=True)
    cmd = [sys.executable, "-c", CLIENT, "--robot.type=intercept_sim", "--robot.image_size=32",
           f"--robot.episode_steps={EPISODE_STEPS}", f"--robot.episode_log_path={episodes}",
           f"--robot.calibration_dir={run / 'calibration'}", f"--task={TASK}", f"--server_address=127.0.0.1:{port}",
           "--policy_type=tidal", f"--pretrained_name_or_path={checkpoint}", "--policy_device=cpu", "--fps=50",
           f"--actions_per_chunk={chunk}", f"--chunk_size_threshold={threshold}", f"--aggregate_fn_name={aggregate}",
           "--debug_visualize_queue_size=true"]
    print("client:", " ".join(cmd[3:]), flush=True)
    with open(run / "client.log", "w") as log:
        client = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=run,
                                  env={**env, "QUEUE_SIZES_PATH": str(run / "queue_sizes.json")})
        try:
            wanted = max(1, round(seconds * 50 / EPISODE_STEPS))
            wait_for(lambda: episodes.is_file() and len(episodes.read_text().splitlines()) >= wanted,
                     900 + seconds * 3, client, f"{wanted} episodes")
        finally:
            stop(client, signal.SIGINT)
    return run


def summarise(setting, run: Path, server_text: str) -> dict:
    records = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    records = [r for r in records if r["end"] != "interrupted"]
    duration = sum(r["duration_s"] for r in records)
    commands = sum(r["commands"] for r in records)
    requests = re.findall(r"Running inference for observation #(\d+) \(must_go: (True|False)\)", server_text)
    steps = [int(t) for t, _ in requests]
    schedule = re.findall(r"tidal schedule: (\d+) chunks, (\d+) backbone calls", server_text)
    server_ms = [float(ms) for ms in re.findall(r"Action chunk #\d+ generated \| Total time: ([\d.]+)ms", server_text)]
    sizes = json.loads((run / "queue_sizes.json").read_text()) if (run / "queue_sizes.json").is_file() else []
    return {
        "setting": setting,
        "seconds": round(duration, 1),
        "commands_per_s": round(commands / duration, 1),
        "ticks_without_command": round(1 - commands / sum(r["sim_steps"] for r in records), 2),
        "ticks_missed": sum(r["ticks_missed"] for r in records),
        "requests": len(requests),
        "server_ms_median": round(statistics.median(server_ms)) if server_ms else None,
        "must_go": sum(m == "True" for _, m in requests),
        "actions_per_request": statistics.median(b - a for a, b in zip(steps, steps[1:])) if len(steps) > 1 else None,
        "backbone_calls": int(schedule[-1][1]) if schedule else None,
        "queue_at_pop": round(statistics.mean(sizes), 2) if sizes else None,
        "queue_max": max(sizes) if sizes else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--seconds", type=float, default=10, help="robot time per setting")
    parser.add_argument("--repeats", type=int, default=2, help="rounds over the settings")
    parser.add_argument("--out", type=Path, default=Path("outputs/async_sweep"))
    args = parser.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **OFFLINE_ENV}
    port = free_port()
    server_log = out / "server.log"
    server_cmd = [sys.executable, "-m", "lerobot_policy_tidal.cli.policy_server", "--host=127.0.0.1",
                  f"--port={port}", "--fps=50", f"--rename_map={RENAME}"]
    print("server:", " ".join(server_cmd[1:]), flush=True)
    rows = []
    with open(server_log, "w") as log:
        server = subprocess.Popen(server_cmd, stdout=log, stderr=subprocess.STDOUT, cwd=out, env=env)
        try:
            wait_for(lambda: "PolicyServer started" in server_log.read_text(), 900, server, "server start")
            for round_ in range(args.repeats):
                for setting in SETTINGS:
                    offset = len(server_log.read_text())
                    run = run_setting(setting, checkpoint=args.checkpoint.resolve(), port=port, out=out,
                                      seconds=args.seconds, env=env, round_=round_)
                    rows.append({"round": round_, **summarise(setting, run, server_log.read_text()[offset:])})
                    print(json.dumps(rows[-1]), flush=True)
        finally:
            stop(server, signal.SIGTERM)
    (out / "summary.json").write_text(json.dumps(rows, indent=1))
    print("| round | actions_per_chunk | chunk_size_threshold | aggregate_fn_name | robot s | commands/s | ticks "
          "without a new command | ticks missed | requests (must_go) | server ms per request (median) | actions per "
          "request | backbone calls | queue at pop (mean / max) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in sorted(rows, key=lambda r: (SETTINGS.index(tuple(r["setting"])), r["round"])):
        chunk, threshold, aggregate = r["setting"]
        print(f"| {r['round']} | {chunk} | {threshold} | `{aggregate}` | {r['seconds']} | {r['commands_per_s']} | "
              f"{r['ticks_without_command']:.0%} | {r['ticks_missed']} | {r['requests']} ({r['must_go']}) | "
              f"{r['server_ms_median']} | {r['actions_per_request']} | {r['backbone_calls']} | "
              f"{r['queue_at_pop']} / {r['queue_max']} |")


if __name__ == "__main__":
    main()
