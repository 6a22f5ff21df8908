"""The same recipe on two checkouts of this project (e.g. the last commit on LeRobot 0.6.1 and main on 0.7.1),
each in its own venv: does a LeRobot port change what a recipe learns or how it is evaluated?

For each training seed, both checkouts collect a recipe's data, train it and evaluate TIDAL paused and
non-paused on the same episodes. Two recipes (`--recipe`): the demo's (privileged cue, `easy`, 1,500 updates)
and the learned-cue one (`hard`, φ_motion's decoded estimate from frame differences and the frame, pretrained
on the current target state over oracle and wandering-start episodes, 1,500 updates). For the demo's recipe
the new checkout's models are also evaluated with the prompt its env gave before
`InterceptEnvConfig.instruction` existed (the tier's name; the `prompt` cells), and the old checkout's models
through the new checkout's evaluation (`cross`: the same weights, both evaluation paths), with either prompt.
The same dataset indices also go through both checkouts' training windows and preprocessors
(`compare_batches`). Every stage is a subprocess of the checkout's own venv and is skipped when its output
exists, so a stopped run resumes; `summary.json` pairs the cells by (training seed, episode seed).

    python -m reproduction.port_check --old ../old --new . --seeds 0 1 2 3 4 --out outputs/port_check
    python -m reproduction.port_check --old ../old --recipe learned_cue --seeds 11 12 13 --eval-episodes 30 \
        --out outputs/port_check_learned_cue

Each checkout needs its venv (`scripts/setup.sh` in it); the two checkouts' stages run side by side, one core
each.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from reproduction.presets import QUICK_MODEL
from reproduction.stages import recorded_successes
from reproduction.stats import t_paired, t_rate

EVAL_SEED = 1000  # lerobot-eval's default: the same episodes in every cell
# A checkpoint trained on the old checkout's data reads its camera as observation.image.
OLD_CAMERA_RENAME = '{"observation.images.workspace": "observation.image"}'


@dataclass(frozen=True)
class EvalCell:
    name: str  # the cell's directory under eval/
    weights: str  # "old" | "new": whose trained model
    evaluator: str  # "old" | "new": whose lerobot-eval and env
    protocol: str  # paused | non_paused
    prompt_is_tier_name: bool = (
        False  # --env.instruction=<tier name>: the prompt before `instruction` existed
    )


DEMO_CELLS = (
    EvalCell("old_paused", "old", "old", "paused"),
    EvalCell("new_paused", "new", "new", "paused"),
    EvalCell("new_paused_prompt", "new", "new", "paused", prompt_is_tier_name=True),
    EvalCell("old_weights_new_eval_paused", "old", "new", "paused"),
    EvalCell("old_weights_new_eval_paused_prompt", "old", "new", "paused", prompt_is_tier_name=True),
    EvalCell("old_non_paused", "old", "old", "non_paused"),
    EvalCell("new_non_paused", "new", "new", "non_paused"),
    EvalCell("new_non_paused_prompt", "new", "new", "non_paused", prompt_is_tier_name=True),
)
# (a, b, what a - b reads): paired over training seeds and episodes.
DEMO_COMPARISONS = (
    ("new_paused", "old_paused", "the port, fixed: new checkout against old, TIDAL paused"),
    ("new_non_paused", "old_non_paused", "the port, fixed: new checkout against old, TIDAL non-paused"),
    ("new_paused_prompt", "old_paused", "the port as it was: the tier's name as prompt, paused"),
    ("new_non_paused_prompt", "old_non_paused", "the port as it was: the tier's name as prompt, non-paused"),
    (
        "new_paused_prompt",
        "new_paused",
        "the prompt alone: the same weights, tier name against instruction, paused",
    ),
    ("new_non_paused_prompt", "new_non_paused", "the prompt alone, non-paused"),
    (
        "old_weights_new_eval_paused",
        "old_paused",
        "evaluation alone: old weights, new evaluation against old",
    ),
    (
        "old_weights_new_eval_paused_prompt",
        "old_weights_new_eval_paused",
        "the prompt alone on the old weights: tier name against instruction, new evaluation",
    ),
)


@dataclass(frozen=True)
class PortRecipe:
    """What both checkouts collect, pretrain and train, and the cells they evaluate."""

    task: str
    episodes: int  # oracle episodes
    image_size: int
    train_flags: tuple[str, ...]  # beyond the shared lerobot-train arguments
    cells: tuple[EvalCell, ...]
    comparisons: tuple[tuple[str, str, str], ...]
    wander_episodes: int = 0  # wandering-start episodes for φ_motion's pretraining; 0: no φ_motion
    motion_steps: int = 0
    steps: int = 1500
    batch_size: int = 24

    @property
    def learned_cue(self) -> bool:
        return self.wander_episodes > 0


MOTION_FILE = "motion.safetensors"  # φ_motion's weights under each checkout's side of the output
RECIPES = {
    # The demo's: 60 `easy` oracle episodes, the privileged cue.
    "demo": PortRecipe("easy", 60, 32, ("--policy.motion_source=privileged",), DEMO_CELLS, DEMO_COMPARISONS),
    # README's learned cue on `hard`: φ_motion's decoded estimate of the current target state from the frame
    # difference and the frame, pretrained frozen over the oracle and wandering-start episodes.
    "learned_cue": PortRecipe(
        "hard",
        100,
        64,
        (
            "--policy.motion_source=predicted",
            "--policy.motion_representation=decoded",
            "--policy.motion_input=difference_and_frame",
        ),
        (
            EvalCell("old_paused", "old", "old", "paused"),
            EvalCell("new_paused", "new", "new", "paused"),
            EvalCell("old_non_paused", "old", "old", "non_paused"),
            EvalCell("new_non_paused", "new", "new", "non_paused"),
        ),
        (
            ("new_paused", "old_paused", "the port, fixed: new checkout against old, TIDAL paused"),
            (
                "new_non_paused",
                "old_non_paused",
                "the port, fixed: new checkout against old, TIDAL non-paused",
            ),
        ),
        wander_episodes=100,
        motion_steps=4000,
    ),
}
WANDER_SEED = 1  # env seeds other than the oracle episodes' (seed 0)
WANDER_STEPS = 120


class Checkout:
    def __init__(self, root: Path):
        self.root = root.resolve()
        self.bin = self.root / ".venv" / "bin"
        if not (self.bin / "python").exists():
            raise FileNotFoundError(f"{self.root} has no .venv: run scripts/setup.sh there first")
        self.commit = subprocess.run(
            ["git", "-C", str(self.root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        self.lerobot = subprocess.run(
            [str(self.bin / "python"), "-c", "import lerobot; print(lerobot.__version__)"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()

    def run(self, argv: list[str], log: Path) -> None:
        log.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
        with log.open("w") as out:
            done = subprocess.run(argv, cwd=self.root, stdout=out, stderr=subprocess.STDOUT, env=env)
        if done.returncode != 0:
            tail = "\n".join(log.read_text(errors="replace").splitlines()[-20:])
            raise RuntimeError(f"{argv[0]} failed (exit {done.returncode}), log {log}:\n{tail}")


def collect(side: str, checkout: Checkout, out: Path, recipe: PortRecipe) -> Path:
    """The oracle episodes and, for a learned cue, the wandering ones and φ_motion pretrained on both."""
    data = out / side / "data"
    python = str(checkout.bin / "python")
    common = ["--task", recipe.task, "--image-size", str(recipe.image_size), "--no-video"]
    if not (data / "meta" / "episodes").is_dir():
        checkout.run(
            [
                python,
                "-m",
                "gym_intercept.collect",
                *common,
                "--episodes",
                str(recipe.episodes),
                "--root",
                str(data),
            ],
            out / "logs" / f"{side}_collect.log",
        )
    if recipe.learned_cue:
        wander = out / side / "wander"
        if not (wander / "meta" / "episodes").is_dir():
            checkout.run(
                [
                    python,
                    "-m",
                    "gym_intercept.collect",
                    *common,
                    "--episodes",
                    str(recipe.wander_episodes),
                    "--root",
                    str(wander),
                    "--seed",
                    str(WANDER_SEED),
                    "--wander-steps",
                    str(WANDER_STEPS),
                ],
                out / "logs" / f"{side}_collect_wander.log",
            )
        if not (out / side / MOTION_FILE).exists():
            checkout.run(
                [
                    python,
                    "-m",
                    "lerobot_policy_tidal.cli.pretrain_motion",
                    "--dataset-root",
                    str(data),
                    "--extra-root",
                    str(wander),
                    "--out",
                    str(out / side / MOTION_FILE),
                    "--horizon",
                    "0",
                    "--input",
                    "difference_and_frame",
                    "--image-size",
                    str(recipe.image_size),
                    "--steps",
                    str(recipe.motion_steps),
                    "--batch-size",
                    "128",
                ],
                out / "logs" / f"{side}_pretrain_motion.log",
            )
    return data


def checkpoint(out: Path, side: str, seed: int) -> Path:
    return out / side / f"train_seed{seed}" / "checkpoints" / "last" / "pretrained_model"


def train(side: str, checkout: Checkout, out: Path, data: Path, seed: int, recipe: PortRecipe) -> None:
    if checkpoint(out, side, seed).exists():
        return
    tracker = "--trackio.enable=false" if checkout.lerobot >= "0.7" else "--wandb.enable=false"
    motion = [f"--policy.motion_pretrained_path={out / side / MOTION_FILE}"] if recipe.learned_cue else []
    checkout.run(
        [
            str(checkout.bin / "lerobot-train"),
            "--policy.type=tidal",
            *recipe.train_flags,
            *motion,
            *QUICK_MODEL,
            f"--dataset.repo_id=local/intercept_{recipe.task}",
            f"--dataset.root={data}",
            f"--steps={recipe.steps}",
            f"--batch_size={recipe.batch_size}",
            "--num_workers=0",
            f"--save_freq={recipe.steps}",
            "--log_freq=150",
            f"--seed={seed}",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            tracker,
            f"--output_dir={out / side / f'train_seed{seed}'}",
        ],
        out / "logs" / f"{side}_train_seed{seed}.log",
    )


def evaluate(
    cell: EvalCell, checkouts: dict[str, Checkout], out: Path, seed: int, episodes: int, recipe: PortRecipe
) -> None:
    target = out / "eval" / cell.name / f"seed{seed}"
    if (target / "eval_info.json").exists():
        return
    checkout = checkouts[cell.evaluator]
    argv = [
        str(checkout.bin / "lerobot-eval"),
        f"--policy.path={checkpoint(out, cell.weights, seed)}",
        "--policy.device=cpu",
        "--policy.inference_schedule=tidal",
        "--env.type=intercept",
        f"--env.task={recipe.task}",
        f"--env.image_size={recipe.image_size}",
        f"--env.protocol={cell.protocol}",
        "--env.latency_source=declared",
        "--env.latency_profile=orin",
        "--env.call_pattern=tidal",
        f"--eval.n_episodes={episodes}",
        "--eval.batch_size=1",
        f"--seed={EVAL_SEED}",
        f"--output_dir={target}",
    ]
    if cell.weights == "old" and cell.evaluator == "new":
        argv.append(f"--rename_map={OLD_CAMERA_RENAME}")
    if cell.prompt_is_tier_name:
        argv.append(f"--env.instruction={recipe.task}")
    checkout.run(argv, out / "logs" / f"eval_{cell.name}_seed{seed}.log")


def seed_pipeline(
    side: str,
    checkouts: dict[str, Checkout],
    out: Path,
    data: Path,
    seed: int,
    episodes: int,
    recipe: PortRecipe,
) -> None:
    train(side, checkouts[side], out, data, seed, recipe)
    for cell in recipe.cells:
        if cell.weights == cell.evaluator == side:
            evaluate(cell, checkouts, out, seed, episodes, recipe)


def compare_batches(out: Path, checkouts: dict[str, Checkout], data: dict[str, Path]) -> dict:
    """The same dataset indices through each checkout's training windows, collation and preprocessor
    (reproduction/port_batches.py, run by each checkout's venv): are the tensors TIDAL trains on equal?"""
    from safetensors import safe_open

    script = Path(__file__).with_name("port_batches.py")
    batches = {}
    for side, checkout in checkouts.items():
        target = out / "batches" / f"{side}.safetensors"
        if not target.exists():
            checkout.run(
                [
                    str(checkout.bin / "python"),
                    str(script),
                    "--dataset-root",
                    str(data[side]),
                    "--out",
                    str(target),
                ],
                out / "logs" / f"{side}_batches.log",
            )
        with safe_open(str(target), "pt") as f:
            batches[side] = ({k: f.get_tensor(k) for k in f.keys()}, f.metadata())
    (old, old_meta), (new, new_meta) = batches["old"], batches["new"]
    shared = sorted(set(old) & set(new))
    return {
        "same_prompts": old_meta["task"] == new_meta["task"],
        "same_windows": old_meta["delta_timestamps"] == new_meta["delta_timestamps"],
        "training_step": {"old": json.loads(old_meta["step"]), "new": json.loads(new_meta["step"])},
        "only_in": {"old": sorted(set(old) - set(new)), "new": sorted(set(new) - set(old))},
        "max_abs_difference": {
            k: float((old[k].double() - new[k].double()).abs().max())
            if old[k].shape == new[k].shape
            else f"shapes {list(old[k].shape)} {list(new[k].shape)}"
            for k in shared
        },
    }


def summarize(
    out: Path, seeds: list[int], checkouts: dict[str, Checkout], name: str, include: tuple[Path, ...] = ()
) -> dict:
    """The cells under `out` for `seeds`, with the seeds of each `include`d summary.json of an earlier run
    of the same recipe on the same two commits (refused otherwise); the rates and paired differences over
    all of them."""
    recipe = RECIPES[name]
    cells = {}
    for cell in recipe.cells:
        records = []
        for seed in seeds:
            successes = recorded_successes(out / "eval" / cell.name / f"seed{seed}")
            if successes is not None:
                records.append(
                    {
                        "seed": seed,
                        "successes": successes,
                        "episode_seeds": list(range(EVAL_SEED, EVAL_SEED + len(successes))),
                    }
                )
        cells[cell.name] = records
    checked_out = {side: {"commit": c.commit, "lerobot": c.lerobot} for side, c in checkouts.items()}
    summary = {
        "checkouts": checked_out,
        "recipe": {
            "name": name,
            "task": recipe.task,
            "episodes": recipe.episodes,
            "wander_episodes": recipe.wander_episodes,
            "motion_steps": recipe.motion_steps,
            "image_size": recipe.image_size,
            "steps": recipe.steps,
            "batch_size": recipe.batch_size,
            "flags": list(recipe.train_flags),
            "model": list(QUICK_MODEL),
        },
    }
    for path in include:
        earlier = json.loads(path.read_text())
        for what in ("checkouts", "recipe"):
            if earlier[what] != summary[what]:
                raise SystemExit(
                    f"--include {path}: its {what} {earlier[what]} differ from this run's {summary[what]}; "
                    "only a run of the same recipe on the same two commits can join it."
                )
        for cell, records in earlier["cells"].items():
            have = {r["seed"] for r in cells[cell]}
            cells[cell] += [r for r in records if r["seed"] not in have]
            cells[cell].sort(key=lambda r: r["seed"])
    summary["included"] = [str(path) for path in include]
    summary["rates"] = {name: t_rate(records) for name, records in cells.items() if records}
    summary["comparisons"] = []
    for a, b, reads in recipe.comparisons:
        shared = sorted({r["seed"] for r in cells[a]} & {r["seed"] for r in cells[b]})
        if len(shared) >= 2:
            pick = lambda name: [r for r in cells[name] if r["seed"] in shared]  # noqa: E731
            summary["comparisons"].append({"a": a, "b": b, "reads": reads, **t_paired(pick(a), pick(b))})
    summary["cells"] = cells
    return summary


def side_queue(
    side: str, checkouts: dict[str, Checkout], out: Path, seeds: list[int], episodes: int, recipe: PortRecipe
) -> None:
    """One checkout's data, then its seeds one after another; the new checkout then evaluates each old model
    once it exists."""
    data = collect(side, checkouts[side], out, recipe)
    for seed in seeds:
        seed_pipeline(side, checkouts, out, data, seed, episodes, recipe)
    crossed = [cell for cell in recipe.cells if cell.weights == "old" and cell.evaluator == "new"]
    if side != "new" or not crossed:
        return
    for seed in seeds:
        while not checkpoint(out, "old", seed).exists():
            time.sleep(30)
        for cell in crossed:
            evaluate(cell, checkouts, out, seed, episodes, recipe)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--old", type=Path, required=True, help="the old checkout (with its .venv)")
    parser.add_argument("--new", type=Path, default=Path(__file__).resolve().parents[1])
    parser.add_argument("--recipe", choices=sorted(RECIPES), default="demo")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("outputs/port_check"))
    parser.add_argument(
        "--summarize", action="store_true", help="only write summary.json from the cells run so far"
    )
    parser.add_argument(
        "--include",
        type=Path,
        action="append",
        default=[],
        help="an earlier run's summary.json (same recipe, same commits) whose seeds join the summary",
    )
    args = parser.parse_args()
    out = args.out.resolve()
    checkouts = {"old": Checkout(args.old), "new": Checkout(args.new)}
    if not args.summarize:
        # One queue a checkout, side by side (one core each).
        with ThreadPoolExecutor(len(checkouts)) as pool:
            queues = [
                pool.submit(
                    side_queue, side, checkouts, out, args.seeds, args.eval_episodes, RECIPES[args.recipe]
                )
                for side in checkouts
            ]
            for queue in queues:
                queue.result()
    summary = summarize(out, args.seeds, checkouts, args.recipe, tuple(args.include))
    if args.recipe == "demo":  # the batch bisect runs on the demo recipe's data
        summary["batches"] = compare_batches(
            out, checkouts, {side: out / side / "data" for side in checkouts}
        )
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    text = tables(summary)
    (out / "tables.md").write_text(text)
    print(text)


def tables(summary: dict) -> str:
    """summary.json as two markdown tables: each cell's success per seed, and the paired differences."""
    seeds = sorted({r["seed"] for records in summary["cells"].values() for r in records})
    lines = [
        "| cell | " + " | ".join(f"seed {s}" for s in seeds) + " | mean [95 % t interval] |",
        "|---|" + "---|" * (len(seeds) + 1),
    ]
    for name, rate in summary["rates"].items():
        per_seed = {r["seed"]: sum(r["successes"]) / len(r["successes"]) for r in summary["cells"][name]}
        interval = "" if rate["ci95"] is None else f" [{rate['ci95'][0]:.2f}, {rate['ci95'][1]:.2f}]"
        lines.append(
            f"| `{name}` | "
            + " | ".join(f"{per_seed[s]:.2f}" if s in per_seed else "" for s in seeds)
            + f" | {rate['mean']:.2f}{interval} |"
        )
    lines += ["", "| a − b | what it reads | seeds | mean [95 % t interval] |", "|---|---|---|---|"]
    for c in summary["comparisons"]:
        lines.append(
            f"| `{c['a']}` − `{c['b']}` | {c['reads']} | {c['seeds']} | {c['mean']:+.2f} "
            f"[{c['ci95'][0]:+.2f}, {c['ci95'][1]:+.2f}] |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
