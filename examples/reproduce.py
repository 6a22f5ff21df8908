"""Reproduce the paper's evidence on our benchmark: Tables I-III and Fig. 3, through LeRobot's own CLIs.

    python examples/reproduce.py --preset quick --out results/quick

Stages (each skipped when its output exists, so an interrupted run resumes where it stopped):
  collect  oracle demonstrations per training tier   (python -m gym_intercept.collect, resumable itself)
  motion   pretrain φ_motion (only for motion_source=predicted)   (python -m lerobot_policy_tidal.motion)
  train    every recipe x seed                        (lerobot-train subprocesses)
  eval     every cell x seed                          (lerobot-eval's entry point in `eval_workers` processes;
                                                       one JSON each; progress in logs/eval<w>.log)
  latency  the latency table of this machine          (examples/bench_latency.py)
  report   results.json, tables.md, lifespan.png, latency.png
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import torch

from tqdm import tqdm

BIN = Path(sys.executable).parent
EXAMPLES = Path(__file__).resolve().parent
EPISODE_SEED = 1000  # lerobot-eval --seed of training seed 0; seed s evaluates from EPISODE_SEED + 1000 s
STAGES = ("collect", "motion", "train", "eval", "latency", "report")

# The paper's declared Jetson-Orin profile (Table I) and a heavier backbone, as in gym_intercept.protocol.
DECLARED_PROFILES = {"orin": {"full": 93, "macro": 63, "micro": 19}, "heavy": {"full": 200, "macro": 170, "micro": 19}}

# Training recipes: the paper's TIDAL and its baseline, plus the two ablation models of Table III.
TIDAL_RECIPE = ["--policy.schedule=tidal"]  # misaligned, Beta(5, 1) flow time, w = 2 on the prefix: the defaults
BASELINE_RECIPE = [
    "--policy.schedule=open_loop",
    "--policy.training_alignment=aligned",
    "--policy.flow_time_sampling=uniform",
    "--policy.horizon_prefix_weight=1.0",
]
RECIPES = {
    "tidal": (TIDAL_RECIPE, True),
    "tidal_nomotion": (TIDAL_RECIPE, False),
    "baseline": (BASELINE_RECIPE, False),
    "baseline_motion": (BASELINE_RECIPE, True),
}


# The quick preset's model: 0.4 M parameters, and a higher learning rate for its short schedule (1,500
# steps of 32 samples: lr 1e-3 reached loss 0.032 where 3e-4 reached 0.141; easy paused success 14/20 vs 4/20).
QUICK_MODEL = ("--policy.backbone_dim=64", "--policy.backbone_layers=2", "--policy.dim_model=64",
               "--policy.n_head_layers=2", "--policy.dim_feedforward=192", "--policy.optimizer_lr=1e-3",
               "--policy.scheduler_warmup_steps=100")


@dataclass(frozen=True)
class Preset:
    tiers: tuple[str, ...]  # tiers evaluated
    train_tiers: tuple[str, ...]  # tiers collected; one model per (recipe, seed, train tier)
    episodes: int  # oracle episodes per tier
    steps: int  # training steps per model
    batch_size: int
    seeds: tuple[int, ...]
    eval_episodes: int  # per cell and seed
    eval_batch: int
    motion_source: str  # privileged | predicted
    motion_steps: int  # φ_motion pretraining steps (predicted only)
    lifespan: tuple[int, ...]  # intent_refresh_steps of the Fig. 3 sweep
    image_size: int = 64
    episode_length: int | None = None  # eval budget in simulated steps; None = the tier's (300/400/400)
    model: tuple[str, ...] = ()  # extra --policy.* flags (model size); () = TidalConfig's defaults
    num_workers: int = 1  # lerobot-train data-loader workers
    eval_workers: int = 1  # parallel lerobot-eval processes; with eval_batch=1 each steps its env itself


PRESETS = {
    # CI: every stage, table and plot, at a size that says nothing about the method.
    "tiny": Preset(tiers=("static", "easy", "hard"), train_tiers=("easy",), episodes=2, steps=10, batch_size=8,
                   seeds=(0,), eval_episodes=1, eval_batch=1, motion_source="privileged", motion_steps=0,
                   lifespan=(16, 32, 48), image_size=32, episode_length=40, eval_workers=2),
    # CPU, 2 cores: the privileged motion cue (findings.md: image-only policies do not learn here).
    # Sized to 60 min on 2 cores (README "Results" has the measured wall time): 12 trainings (4 recipes x
    # 3 seeds) at lerobot's ~8 ms per misaligned sample of data loading leave ~3 min per model, hence
    # 32 px frames, a 0.4 M parameter model and 1,500 steps of 24 samples.
    "quick": Preset(tiers=("static", "easy", "hard"), train_tiers=("easy",), episodes=100, steps=1500,
                    batch_size=24, seeds=(0, 1, 2), eval_episodes=34, eval_batch=1,
                    motion_source="privileged", motion_steps=0, lifespan=(16, 24, 32, 40, 48), image_size=32,
                    model=QUICK_MODEL, num_workers=2, eval_workers=2),
    # GPU machine: paper-sized data and the predicted motion cue.
    "full": Preset(tiers=("static", "easy", "hard"), train_tiers=("static", "easy", "hard"), episodes=2000,
                   steps=60_000, batch_size=64, seeds=(0, 1, 2), eval_episodes=100, eval_batch=8,
                   motion_source="predicted", motion_steps=20_000,
                   lifespan=(16, 20, 24, 28, 32, 36, 40, 44, 48)),
}


@dataclass(frozen=True)
class Cell:
    """One evaluated configuration: a model recipe run with a schedule on a tier under a protocol."""

    table: str
    row: str
    recipe: str
    schedule: str
    tier: str
    protocol: str = "paused"
    profile: str = "orin"
    source: str = "declared"
    refresh: int = 16
    flow_steps: int | None = None

    @property
    def name(self) -> str:
        parts = [self.recipe, self.schedule, self.tier, self.protocol]
        if self.protocol == "non_paused":
            parts += [self.source, self.profile]
        if self.refresh != 16:
            parts.append(f"refresh{self.refresh}")
        if self.flow_steps is not None:
            parts.append(f"euler{self.flow_steps}")
        return "-".join(parts)


# Table II's rows: (row, recipe, schedule). All three models take the preset's motion cue, so the rows
# differ by schedule and training recipe only; issue #5 runs "the schedules with the privileged motion
# source". The cue-less baseline (the paper's GR00T-style baseline) is Table III's "Baseline" row: from
# 32 px pixels alone it did not learn in the quick budget (7/102 easy paused in the first quick run).
MAIN_ROWS = (("Open-loop baseline", "baseline_motion", "open_loop"),
             ("Compute-heavy replan", "baseline_motion", "replan"),
             ("TIDAL", "tidal", "tidal"))


def cells_for(preset: Preset) -> list[Cell]:
    cells = []
    for row, recipe, schedule in MAIN_ROWS:
        for tier in preset.tiers:
            cells.append(Cell("main", row, recipe, schedule, tier))
        for profile in DECLARED_PROFILES:
            cells.append(Cell("main", row, recipe, schedule, "easy", "non_paused", profile))
        cells.append(Cell("main", row, recipe, schedule, "easy", "non_paused", "orin", "measured"))
    cells.append(Cell("ablation", "Baseline", "baseline", "open_loop", "easy"))
    cells.append(Cell("ablation", "w/o motion", "tidal_nomotion", "tidal", "easy"))
    for refresh in preset.lifespan:
        if refresh != 16:
            cells.append(Cell("lifespan", "TIDAL", "tidal", "tidal", "static", refresh=refresh))
    for tier in preset.tiers:
        cells.append(Cell("onestep", "TIDAL model", "tidal", "tidal", tier, flow_steps=4))
        cells.append(Cell("onestep", "Base + Motion model", "baseline_motion", "open_loop", tier, flow_steps=1))
    return cells


# ---------------------------------------------------------------------------------------------- stages


def run(cmd: list[str], log: Path, threads: int | None = None) -> None:
    proc = start(cmd, log, threads)
    proc.wait()
    check(proc, cmd, log)


def start(cmd: list[str], log: Path, threads: int | None = None) -> subprocess.Popen:
    """Start `cmd` with its output in `log`; `threads` pins torch's intra-op threads (OMP_NUM_THREADS)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    with open(log, "a") as f:  # appended: a resumed run keeps the logs of earlier invocations
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)


def check(proc: subprocess.Popen, cmd: list[str], log: Path) -> None:
    if proc.returncode != 0:
        tail = log.read_text()[-3000:]
        raise RuntimeError(f"{' '.join(cmd[:3])} ... exited {proc.returncode}; log {log}:\n{tail}")


def spare_cores(busy: int) -> int:
    """Intra-op threads for a torch process that shares the cores with `busy` other busy processes.

    On 2 cores, torch's default 2 threads next to 2 data-loader workers made lerobot-train's update 2.6x
    slower (updt_s 0.29 vs 0.11 s for the quick model): oversubscribed threads wait on each other.
    """
    return max(1, (os.cpu_count() or 1) - busy)


def collect(preset: Preset, out: Path) -> None:
    # The tiers the models train on; the other tiers are evaluation-only (quick: trained on easy).
    for tier in tqdm(preset.train_tiers, desc="collect"):
        run([sys.executable, "-m", "gym_intercept.collect", "--task", tier, "--episodes", str(preset.episodes),
             "--root", str(out / "data" / tier), "--image-size", str(preset.image_size)],
            out / "logs" / f"collect_{tier}.log")


def motion_weights(preset: Preset, out: Path, tier: str) -> Path:
    return out / "motion" / f"{tier}.safetensors"


def pretrain_motion(preset: Preset, out: Path) -> None:
    if preset.motion_source != "predicted":
        return
    for tier in tqdm(preset.train_tiers, desc="motion"):
        weights = motion_weights(preset, out, tier)
        if not weights.exists():
            run([sys.executable, "-m", "lerobot_policy_tidal.motion", "--dataset-root", str(out / "data" / tier),
                 "--out", str(weights), "--steps", str(preset.motion_steps),
                 "--image-size", str(preset.image_size)], out / "logs" / f"motion_{tier}.log")


def checkpoint(out: Path, recipe: str, tier: str, seed: int) -> Path:
    return out / "train" / f"{recipe}-{tier}-seed{seed}" / "checkpoints" / "last" / "pretrained_model"


def train(preset: Preset, out: Path, device: str) -> None:
    jobs = [(r, t, s) for r in RECIPES for t in preset.train_tiers for s in preset.seeds]
    for recipe, tier, seed in tqdm(jobs, desc="train"):
        ckpt = checkpoint(out, recipe, tier, seed)
        if ckpt.exists():
            continue
        run_dir = ckpt.parents[2]
        shutil.rmtree(run_dir, ignore_errors=True)  # an interrupted run restarts: lerobot refuses a used dir
        flags, with_motion = RECIPES[recipe]
        motion = []
        if with_motion:
            motion = [f"--policy.motion_source={preset.motion_source}"]
            if preset.motion_source == "predicted":
                motion.append(f"--policy.motion_pretrained_path={motion_weights(preset, out, tier)}")
        run([str(BIN / "lerobot-train"), "--policy.type=tidal", *preset.model, *flags, *motion,
             f"--dataset.repo_id=local/intercept_{tier}", f"--dataset.root={out / 'data' / tier}",
             f"--steps={preset.steps}", f"--batch_size={preset.batch_size}", f"--num_workers={preset.num_workers}",
             f"--save_freq={preset.steps}", f"--log_freq={max(1, preset.steps // 10)}", f"--seed={seed}",
             f"--policy.device={device}", "--policy.push_to_hub=false", "--wandb.enable=false",
             f"--output_dir={run_dir}"], out / "logs" / f"train_{recipe}-{tier}-seed{seed}.log",
            threads=spare_cores(preset.num_workers))


def eval_dir(out: Path, cell: Cell, seed: int) -> Path:
    return out / "eval" / cell.name / f"seed{seed}"


def eval_argv(preset: Preset, out: Path, cell: Cell, seed: int, device: str) -> list[str]:
    tier = cell.tier if cell.tier in preset.train_tiers else preset.train_tiers[0]
    argv = [
        f"--policy.path={checkpoint(out, cell.recipe, tier, seed)}", f"--policy.device={device}",
        f"--policy.schedule={cell.schedule}", f"--policy.intent_refresh_steps={cell.refresh}",
        "--env.type=intercept", f"--env.task={cell.tier}", f"--env.image_size={preset.image_size}",
        f"--env.protocol={cell.protocol}", f"--env.latency_source={cell.source}",
        f"--env.latency_profile={cell.profile}", f"--env.schedule={cell.schedule}",
        f"--env.intent_refresh_steps={cell.refresh}",
        f"--eval.n_episodes={preset.eval_episodes}", f"--eval.batch_size={preset.eval_batch}",
        # Every cell sees the same episodes (paired comparisons); each training seed sees other ones.
        f"--seed={EPISODE_SEED + 1000 * seed}",
        f"--output_dir={eval_dir(out, cell, seed)}",
    ]
    if cell.flow_steps is not None:
        argv += [f"--policy.num_flow_steps={cell.flow_steps}", f"--env.flow_steps={cell.flow_steps}"]
    if preset.episode_length is not None:
        argv.append(f"--env.episode_length={preset.episode_length}")
    return argv


def evaluate(preset: Preset, out: Path, device: str) -> None:
    """All cells through lerobot-eval's own entry point, in `eval_workers` long-lived processes.

    One process runs many cells (no per-cell interpreter start-up); with one env per process the env
    steps in it (SyncVectorEnv), so two processes keep two cores busy without pipes between them.
    """
    todo = [(c, s) for c in cells_for(preset) for s in preset.seeds
            if not (eval_dir(out, c, s) / "eval_info.json").exists()]
    if not todo:
        return
    workers = []
    for w in range(min(preset.eval_workers, len(todo))):
        spec = out / "logs" / f"eval_todo{w}.json"
        spec.parent.mkdir(parents=True, exist_ok=True)
        spec.write_text(json.dumps([eval_argv(preset, out, c, s, device) for c, s in todo[w::preset.eval_workers]]))
        cmd = [sys.executable, str(Path(__file__).resolve()), "_eval_worker", str(spec)]
        log = out / "logs" / f"eval{w}.log"
        workers.append((start(cmd, log, threads=spare_cores(preset.eval_workers - 1)), cmd, log))
    for proc, cmd, log in tqdm(workers, desc="eval workers"):
        proc.wait()
    for proc, cmd, log in workers:
        check(proc, cmd, log)


def _eval_worker(spec: Path) -> None:
    from lerobot.scripts import lerobot_eval

    for argv in tqdm(json.loads(spec.read_text()), desc="eval"):
        target = Path(next(a.split("=", 1)[1] for a in argv if a.startswith("--output_dir=")))
        shutil.rmtree(target, ignore_errors=True)  # a cell interrupted midway is redone whole
        sys.argv = ["lerobot-eval", *argv]
        lerobot_eval.main()


def latency(preset: Preset, out: Path) -> None:
    target = out / "latency.md"
    if not target.exists():
        run([sys.executable, str(EXAMPLES / "bench_latency.py"), "--image-size", str(preset.image_size),
             "--repeats", "50", "--episodes", "5"], out / "logs" / "latency.log")
        text = (out / "logs" / "latency.log").read_text()
        target.write_text(text[text.rindex("TIDAL default model"):])  # this run's table, no import warnings


# ---------------------------------------------------------------------------------------------- report


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def cell_result(preset: Preset, out: Path, cell: Cell) -> dict:
    per_seed = []
    for seed in preset.seeds:
        info = json.loads((eval_dir(out, cell, seed) / "eval_info.json").read_text())
        successes = [ok for task in info["per_task"] for ok in task["metrics"]["successes"]]
        per_seed.append({"seed": seed, "successes": int(sum(successes)), "episodes": len(successes)})
    wins, n = sum(s["successes"] for s in per_seed), sum(s["episodes"] for s in per_seed)
    low, high = wilson(wins, n)
    return {**asdict(cell), "name": cell.name, "successes": wins, "episodes": n, "rate": wins / n,
            "ci95": [low, high], "per_seed": per_seed}


def fmt(result: dict | None) -> str:
    if result is None:
        return "–"
    seeds = "/".join(str(s["successes"]) for s in result["per_seed"])
    return (f"{result['rate']:.2f} [{result['ci95'][0]:.2f}, {result['ci95'][1]:.2f}] "
            f"(n={result['episodes']}; {seeds})")


def claims(get) -> list[tuple[str, dict | None, dict | None, object]]:
    """The paper's ordering as issue #5 states it: (text, TIDAL cell, other cell, test of their rates)."""
    tidal = dict(recipe="tidal", schedule="tidal")
    open_loop = dict(recipe=MAIN_ROWS[0][1], schedule=MAIN_ROWS[0][2])
    replan = dict(recipe=MAIN_ROWS[1][1], schedule=MAIN_ROWS[1][2])
    rows = []
    for profile in DECLARED_PROFILES:
        moving = dict(tier="easy", protocol="non_paused", profile=profile)
        rows += [(f"easy, non-paused ({profile}): TIDAL >= 2x open-loop", get(**tidal, **moving),
                  get(**open_loop, **moving), lambda t, o: t >= 2 * o),
                 (f"easy, non-paused ({profile}): TIDAL > compute-heavy replan", get(**tidal, **moving),
                  get(**replan, **moving), lambda t, o: t > o)]
    rows += [("easy, paused: TIDAL within 0.1 of replan", get(**tidal, tier="easy"), get(**replan, tier="easy"),
              lambda t, o: abs(t - o) <= 0.1),
             ("static, paused: TIDAL within 0.05 of the baseline", get(**tidal, tier="static"),
              get(**open_loop, tier="static"), lambda t, o: abs(t - o) <= 0.05)]
    return rows


def claim_row(text: str, tidal: dict | None, other: dict | None, test) -> str:
    if tidal is None or other is None:
        return f"| {text} | – | – |"
    holds = "yes" if test(tidal["rate"], other["rate"]) else "**no**"
    return f"| {text} | {tidal['rate']:.2f} vs {other['rate']:.2f} | {holds} |"


def report(preset: Preset, out: Path, preset_name: str, wall_s: float | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = [cell_result(preset, out, c) for c in cells_for(preset)]
    by = {r["name"]: r for r in results}

    def get(**kw) -> dict | None:
        name = Cell(**{"table": "", "row": "", **kw}).name
        return by.get(name)

    source = preset.motion_source
    md = [f"# TIDAL reproduction — preset `{preset_name}`", "",
          f"Motion cue: **{source}**. Models trained on {', '.join(preset.train_tiers)} data "
          f"({preset.episodes} oracle episodes per tier, {preset.steps} steps, seeds {list(preset.seeds)}); "
          f"each cell pools {preset.eval_episodes} episodes x {len(preset.seeds)} seeds (same episode seeds in "
          "every cell). Rates with 95 % Wilson intervals, the number of episodes behind them and the successes "
          "of each training seed.", ""]

    md += ["## Table I — latency", "", "Declared profiles (what the non-paused env charges per call, 20 ms steps):", "",
           "| profile | schedule | T_inf (ms) | T_exec (ms) | T_cycle (ms) | update rate |", "|---|---|---|---|---|---|"]
    for profile, ms in DECLARED_PROFILES.items():
        for schedule, t_inf, execute in (("open_loop", ms["full"], 16), ("replan", ms["full"], 4),
                                         ("tidal (avg)", (ms["macro"] + 3 * ms["micro"]) / 4, 4),
                                         ("tidal (micro)", ms["micro"], 4)):
            cycle = t_inf + execute * 20
            md.append(f"| {profile} | {schedule} | {t_inf:.0f} | {execute * 20} | {cycle:.0f} | {1000 / cycle:.1f} Hz |")
    md += ["", "Measured on this machine (`examples/bench_latency.py`):", "", (out / "latency.md").read_text(), ""]

    md += [f"## Table II — success rate ({source} motion cue)", "",
           "| method | static paused | easy paused | easy non-paused (orin) | easy non-paused (heavy) | "
           "easy non-paused (measured) | hard paused |", "|---|---|---|---|---|---|---|"]
    for row, recipe, schedule in MAIN_ROWS:
        cols = [get(recipe=recipe, schedule=schedule, tier="static"), get(recipe=recipe, schedule=schedule, tier="easy"),
                get(recipe=recipe, schedule=schedule, tier="easy", protocol="non_paused"),
                get(recipe=recipe, schedule=schedule, tier="easy", protocol="non_paused", profile="heavy"),
                get(recipe=recipe, schedule=schedule, tier="easy", protocol="non_paused", source="measured"),
                get(recipe=recipe, schedule=schedule, tier="hard")]
        md.append(f"| {row} | " + " | ".join(fmt(c) for c in cols) + " |")

    md += ["", "## The paper's claims on this run", "", "| claim | values | holds |", "|---|---|---|"]
    md += [claim_row(text, tidal, other, test) for text, tidal, other, test in claims(get)]

    md += ["", f"## Table III — ablations (easy, paused; {source} motion cue)", "",
           "| configuration | micro loop | motion | success |", "|---|---|---|---|"]
    for row, micro, motion, r in (
        ("Baseline", "no", "no", get(recipe="baseline", schedule="open_loop", tier="easy")),
        ("w/o motion", "yes", "no", get(recipe="tidal_nomotion", schedule="tidal", tier="easy")),
        ("Base + Motion", "no", "yes", get(recipe="baseline_motion", schedule="open_loop", tier="easy")),
        ("TIDAL (full)", "yes", "yes", get(recipe="tidal", schedule="tidal", tier="easy")),
    ):
        md.append(f"| {row} | {micro} | {motion} | {fmt(r)} |")

    md += ["", f"## One-step generator accuracy (paused; success with 1 vs 4 Euler steps; {source} motion cue)", "",
           "| model | tier | 1 step | 4 steps |", "|---|---|---|---|"]
    for tier in preset.tiers:
        md.append(f"| TIDAL | {tier} | {fmt(get(recipe='tidal', schedule='tidal', tier=tier))} | "
                  f"{fmt(get(recipe='tidal', schedule='tidal', tier=tier, flow_steps=4))} |")
        md.append(f"| Baseline + motion | {tier} | "
                  f"{fmt(get(recipe='baseline_motion', schedule='open_loop', tier=tier, flow_steps=1))} | "
                  f"{fmt(get(recipe='baseline_motion', schedule='open_loop', tier=tier))} |")

    lifespan = [(r, get(recipe="tidal", schedule="tidal", tier="static", refresh=r)) for r in preset.lifespan]
    md += ["", f"## Fig. 3 — intent lifespan (TIDAL, static, paused; {source} motion cue)", "",
           "| refresh steps | success |", "|---|---|"]
    md += [f"| {r} | {fmt(c)} |" for r, c in lifespan]
    md += ["", "![lifespan](lifespan.png) ![latency](latency.png)", ""]
    if wall_s is not None:
        md += [f"Wall time of this invocation: {wall_s / 60:.1f} min (the stages that ran in it; a resumed "
               "run's earlier invocations are not counted)."]

    fig, ax = plt.subplots(figsize=(5, 3.2))
    xs = [r for r, _ in lifespan]
    ys = [c["rate"] for _, c in lifespan]
    ax.errorbar(xs, ys, yerr=[[y - c["ci95"][0] for y, (_, c) in zip(ys, lifespan)],
                              [c["ci95"][1] - y for y, (_, c) in zip(ys, lifespan)]], marker="o", capsize=3)
    ax.axvline(16, color="gray", ls="--", lw=1, label="native chunk H = 16")
    ax.set(xlabel="control steps per intent refresh", ylabel="success rate", ylim=(0, 1),
           title=f"Intent lifespan (static, paused, {source} motion)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "lifespan.png", dpi=120)

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for row, recipe, schedule in MAIN_ROWS:
        pts = [(0, get(recipe=recipe, schedule=schedule, tier="easy"))]
        pts += [(ms["full"], get(recipe=recipe, schedule=schedule, tier="easy", protocol="non_paused", profile=p))
                for p, ms in DECLARED_PROFILES.items()]
        ax.plot([x for x, _ in pts], [c["rate"] for _, c in pts], marker="o", label=row)
    ax.set(xlabel="declared full-inference latency (ms; 0 = paused)", ylabel="success rate", ylim=(0, 1),
           title="Dynamic (easy): success vs latency")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "latency.png", dpi=120)
    plt.close("all")

    (out / "results.json").write_text(json.dumps({"preset": preset_name, "preset_config": asdict(preset),
                                                  "cells": results}, indent=2))
    (out / "tables.md").write_text("\n".join(md) + "\n")


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "_eval_worker":
        return _eval_worker(Path(sys.argv[2]))
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    parser.add_argument("--out", type=Path, default=None, help="default: results/<preset>")
    parser.add_argument("--device", default=None, help="torch device for training and evaluation; "
                        "default: cuda when available, else cpu")
    parser.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {','.join(STAGES)}")
    args = parser.parse_args()
    stages = args.stages.split(",")
    unknown = set(stages) - set(STAGES)
    if unknown:
        parser.error(f"--stages: unknown {sorted(unknown)}; choose from {list(STAGES)}")
    preset = PRESETS[args.preset]
    out = (args.out or Path("results") / args.preset).resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("WANDB_MODE", "disabled")
    os.environ.setdefault("MUJOCO_GL", "egl")

    began = time.time()
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    steps = {"collect": collect, "motion": pretrain_motion, "train": partial(train, device=device),
             "eval": partial(evaluate, device=device), "latency": latency}
    for stage in STAGES[:-1]:
        if stage in stages:
            steps[stage](preset, out)
    if "report" in stages:
        report(preset, out, args.preset, time.time() - began if set(stages) - {"report"} else None)
        print((out / "tables.md").read_text())


if __name__ == "__main__":
    main()
