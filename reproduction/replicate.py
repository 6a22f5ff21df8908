"""A margin claim of the report replicated on fresh training seeds: the two models it pairs trained again on
the run's data and φ_motion with seeds the run did not use, each evaluated on its cell, and the claim's
verdict read off the fresh seeds alone.

    python -m reproduction.replicate --run results/quick --seeds 3,4,5,6,7,8 --episodes 300
        [--claim tidal_privileged-tidal-easy-paused] [--recipe tidal_embedding] [--publish
        docs/results/cue_seeds]

Fix the seeds and episodes before running and report what they give: choosing them after seeing a verdict
is optional stopping. The run's collect, rollout and motion stages must have run. The new models train into
the run's train/ and are evaluated into its eval/, beside the run's own, through the same argument builders
(`stages.train_argv`, `stages.eval_argv`): an interrupted replication resumes, and the run's report, which
reads its preset's seeds, is unchanged. The run's own seeds (where evaluated) and all seeds together are
shown beside the fresh ones for reference. `--recipe` puts another recipe in the claim's first place (e.g. the
paper's motion cue against the privileged one), evaluated on the same cell. Writes results.json (every
episode) and tables.md to --publish.
"""

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

from reproduction import stages, stats
from reproduction.cells import MARGIN_CLAIMS, Cell
from reproduction.presets import PRESETS, RECIPES, Preset
from reproduction.processes import OFFLINE_ENV
from reproduction.report import RESAMPLES, commit, cpu, fmt, rebuild, relative_to_run, seed_record
from reproduction.seeds import MAX_EPISODES, TRAINING_SEEDS


def _cell(tier: str, recipe: str, schedule: str) -> Cell:
    return Cell("", "", recipe, schedule, tier)


# Each margin claim by the name of the cell it compares TIDAL against.
CLAIMS = {_cell(tier, *b).name: (text, tier, a, b, margin) for text, tier, a, b, margin in MARGIN_CLAIMS}
CUE_CLAIM = next(name for name, claim in CLAIMS.items() if claim[3][0] == "tidal_privileged")


def parse_seeds(text: str, preset: Preset) -> tuple[int, ...]:
    """`--seeds`: distinct training seeds in TRAINING_SEEDS that are not the preset's own."""
    try:
        seeds = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise ValueError(f"--seeds: expected comma-separated integers, got {text!r}") from None
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds: {text!r} repeats a seed")
    if bad := [s for s in seeds if s not in TRAINING_SEEDS]:
        raise ValueError(
            f"--seeds: {bad} outside {TRAINING_SEEDS.start}..{TRAINING_SEEDS.stop - 1}, the training "
            "seeds whose test and validation episodes stay disjoint (reproduction/seeds.py)"
        )
    if own := sorted(set(seeds) & set(preset.seeds)):
        raise ValueError(
            f"--seeds: {own} are the run's own training seeds {list(preset.seeds)}; a replication "
            "takes fresh ones"
        )
    return seeds


def check_run(run: Path, preset: Preset, recipes: tuple[str, ...], preset_name: str) -> None:
    """The run's data and the φ_motion each recipe reads exist, or say which stages make them."""
    needed = [stages.dataset_root(run) / "meta" / "info.json"]
    needed += [
        stages.motion_weights(run, m[1]) for m in map(preset.deployed_motion_of, recipes) if m is not None
    ]
    if missing := [str(p) for p in needed if not p.exists()]:
        raise FileNotFoundError(
            f"--run {run}: missing {missing}; make them with `python -m reproduction --preset "
            f"{preset_name} --out {run} --recipes {','.join(recipes)} "
            "--stages collect,rollout,motion`."
        )


def records(preset: Preset, run: Path, cell: Cell, seeds: tuple[int, ...], device: str) -> list[dict]:
    """The recorded episodes of `cell` for each of `seeds` that has them, run as `preset` asks."""
    return [r for r in (seed_record(preset, run, cell, seed, device) for seed in seeds) if r is not None]


def published_records(results_json: Path, name: str) -> list[dict]:
    """A cell's per-seed records in a published report's results.json; none where the report has no such cell
    (a recipe outside its preset's)."""
    cells = {c["name"]: c for c in json.loads(results_json.read_text())["cells"]}
    return cells[name]["seeds"] if name in cells else []


def claim_with(claim: str, recipe: str | None) -> tuple:
    """The claim (text, tier, a, b, margin), with `recipe` in the place of its first recipe where given."""
    text, tier, a, b, margin = CLAIMS[claim]
    if recipe is None:
        return text, tier, a, b, margin
    if recipe not in RECIPES or recipe == b[0]:
        raise ValueError(
            f"recipe {recipe!r}: expected one of {sorted(set(RECIPES) - {b[0]})} (not the recipe "
            "the claim compares against)"
        )
    return f"{text}, with `{recipe}` in place of `{a[0]}`", tier, (recipe, a[1]), b, margin


def replicate(
    run: Path,
    preset_name: str,
    claim: str,
    seeds: tuple[int, ...],
    episodes: int,
    device: str,
    reference: Path | None = None,
    recipe: str | None = None,
) -> dict:
    """Trains the claim's two recipes on `seeds`, evaluates each on `episodes` test episodes per seed, and
    returns every episode of both cells: the fresh seeds' and the run's own seeds', read from the run
    directory where evaluated there, or from the published report `reference` (its results.json).
    `recipe` takes the place of the claim's first recipe."""
    if not 1 <= episodes <= MAX_EPISODES:
        raise ValueError(f"--episodes: {episodes} outside 1..{MAX_EPISODES} (reproduction/seeds.py)")
    text, tier, a, b, margin = claim_with(claim, recipe)
    base = PRESETS[preset_name]
    # The fresh seeds, and both cells at `episodes` a seed: Cell.episodes reads margin_episodes for the cells
    # of a claim, eval_episodes for any other (a --recipe's).
    preset = dataclasses.replace(base, seeds=seeds, margin_episodes=episodes, eval_episodes=episodes)
    cells = [_cell(tier, *a), _cell(tier, *b)]
    recipes = tuple(dict.fromkeys(c.recipe for c in cells))
    check_run(run, preset, recipes, preset_name)
    code, began = (
        commit(),
        time.time(),
    )  # the code that trains and evaluates, not what is checked out at the end
    stages.train(preset, run, device, jobs=[(r, s) for s in seeds for r in recipes])
    trained = time.time()
    # Each worker takes every `workers`-th seed, both cells of a seed one after the other: the cell with fewer
    # successes runs longer episodes (a failure runs to the time limit), and an interrupted replication leaves
    # whole pairs.
    workers = preset.eval_workers
    todo = [
        [
            stages.eval_argv(preset, run, c, s, device)
            for s in seeds[w::workers]
            for c in cells
            if len(stages.recorded_successes(stages.eval_dir(run, c, s)) or ()) != episodes
        ]
        for w in range(workers)
    ]
    if todo := [argvs for argvs in todo if argvs]:
        stages.run_eval_workers(todo, run / "logs", "replicate_todo")
    return relative_to_run(
        {
            "commit": code,
            "machine": f"{cpu()}, {os.cpu_count()} cores",
            "preset": preset_name,
            "claim": {
                "name": claim,
                "text": text,
                "tier": tier,
                "margin": margin,
                "a": cells[0].name,
                "b": cells[1].name,
            },
            "fresh_seeds": list(seeds),
            "run_seeds": list(base.seeds),
            "episodes": episodes,
            "minutes": {
                "train": round((trained - began) / 60, 1),
                "eval": round((time.time() - trained) / 60, 1),
            },
            "motion_pretraining": {
                m[1]: stages.pretraining_report(stages.motion_weights(run, m[1]))
                for m in map(preset.deployed_motion_of, recipes)
                if m is not None
            },
            "train_argv": {
                f"{r}-seed{s}": stages.train_argv(preset, run, r, s, device)
                for r, s in dict.fromkeys(stages.trained((r, s)) for s in seeds for r in recipes)
            },
            "reference": None if reference is None else str(reference),
            "cells": {
                c.name: (
                    records(base, run, c, base.seeds, device)
                    if reference is None
                    else published_records(reference, c.name)
                )
                + records(preset, run, c, seeds, device)
                for c in cells
            },
        },
        run,
    )


def _only(cell: list[dict], seeds: list[int]) -> dict:
    return {"seeds": [record for record in cell if record["seed"] in seeds]}


def _same_episodes(a: list[dict], b: list[dict]) -> bool:
    """Both cells hold the same training seeds, each on the same episode seeds: what a paired difference
    needs."""
    return [(r["seed"], r["episode_seeds"]) for r in a] == [(r["seed"], r["episode_seeds"]) for r in b]


def render(results: dict, dest: Path) -> None:
    claim, cells = results["claim"], results["cells"]
    fresh, own = results["fresh_seeds"], results["run_seeds"]
    groups = [
        (f"fresh: {', '.join(map(str, fresh))} (the replication)", fresh),
        (f"the run's: {', '.join(map(str, own))} (reference)", own),
        ("all of them (reference)", own + fresh),
    ]
    own_source = f"of `{results['reference']}`" if results.get("reference") else "the run directory holds"
    lines = [
        f"# A margin claim on fresh training seeds — preset `{results['preset']}`",
        "",
        f"Commit `{results['commit']}`; {results['machine']}. Claim: {claim['tier']}, paused: "
        f"**{claim['text']}** "
        f"(`{claim['a']}` against `{claim['b']}`). Fresh training seeds {fresh}, {results['episodes']} test "
        f"episodes each, on the run's data and φ_motion; the run's own seeds: the episodes {own_source}. "
        f"Training {results['minutes']['train']} min, evaluation {results['minutes']['eval']} min.",
        "",
        f"| training seeds | a | b | paired difference a − b [95 %] | within ±{claim['margin']} |",
        "|---|---|---|---|---|",
    ]
    for label, seeds in groups:
        a, b = _only(cells[claim["a"]], seeds), _only(cells[claim["b"]], seeds)
        if not a["seeds"] or not b["seeds"]:
            lines.append(f"| {label} | – | – | – | not evaluated |")
            continue
        # e.g. a --recipe the run evaluated on fewer seeds or episodes
        if not _same_episodes(a["seeds"], b["seeds"]):
            lines.append(f"| {label} | {fmt(a)} | {fmt(b)} | – | not on the same episodes |")
            continue
        v = stats.verdict("within", a["seeds"], b["seeds"], claim["margin"], resamples=RESAMPLES)
        if v["difference"] is None:
            lines.append(f"| {label} | {fmt(a)} | {fmt(b)} | – | {v['verdict']} ({v['reason']}) |")
            continue
        lo, hi = v["difference"]["ci95"]
        lines.append(
            f"| {label} | {fmt(a)} | {fmt(b)} | {v['difference']['mean']:+.2f} [{lo:+.2f}, {hi:+.2f}] | "
            f"**{v['verdict']}** |"
        )
    b_of = {record["seed"]: record for record in cells[claim["b"]]}
    per_seed = []
    for ra in (record for record in cells[claim["a"]] if record["seed"] in b_of):
        rb = b_of[ra["seed"]]
        if _same_episodes([ra], [rb]):
            rate_a, rate_b = stats.seed_rates([ra, rb])
            per_seed.append(f"{ra['seed']}: {rate_a - rate_b:+.2f}")
        else:
            per_seed.append(f"{ra['seed']}: other episodes than b's")
    lines += [
        "",
        "Cells: mean over training seeds of the per-seed success rate, its 95 % two-level bootstrap interval "
        "(training seeds, then episodes within a seed), the episodes behind it and each seed's successes. "
        "The verdict is read off the interval as in the report: *holds* when all of it lies within the "
        "margin.",
        "",
        f"a − b per training seed: {'; '.join(per_seed)}.",
        "",
    ]
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "tables.md").write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m reproduction.replicate", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--run", type=Path, default=Path("results/quick"), help="a reproduction run directory"
    )
    parser.add_argument(
        "--preset", choices=sorted(PRESETS), default="quick", help="the preset the run was made with"
    )
    parser.add_argument(
        "--claim",
        choices=sorted(CLAIMS),
        default=CUE_CLAIM,
        help="the margin claim, by the cell TIDAL is compared against (default: the learned cue's)",
    )
    parser.add_argument("--seeds", help="fresh training seeds, comma-separated (none of the preset's)")
    parser.add_argument(
        "--recipe",
        choices=sorted(RECIPES),
        default=None,
        help="a recipe in place of the claim's first one (e.g. tidal_embedding: the paper's cue)",
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="test episodes per cell and seed (default: the preset's margin_episodes)",
    )
    parser.add_argument(
        "--reference",
        type=Path,
        default=None,
        help="a published report's results.json to take the run's own seeds' episodes from "
        "(default: the run directory's evaluations)",
    )
    parser.add_argument("--device", default="cpu", help="torch device of training and evaluation")
    parser.add_argument(
        "--publish",
        type=Path,
        default=None,
        help="default: docs/results/cue_seeds for the learned cue's claim, else docs/results/seeds_<claim>; "
        "with --recipe, _<recipe> appended",
    )
    parser.add_argument(
        "--report-only", action="store_true", help="rebuild tables.md from --publish's results.json"
    )
    args = parser.parse_args(argv)
    try:
        claim_with(args.claim, args.recipe)
    except ValueError as error:
        parser.error(f"--recipe: {error}")
    default = "cue_seeds" if args.claim == CUE_CLAIM else f"seeds_{args.claim}"
    default += f"_{args.recipe}" if args.recipe else ""
    publish = (args.publish or Path("docs") / "results" / default).resolve()
    if args.report_only:
        return rebuild(publish, render)
    preset = PRESETS[args.preset]
    if args.seeds is None:
        parser.error("--seeds is required (fresh training seeds, e.g. --seeds 3,4,5)")
    try:
        seeds = parse_seeds(args.seeds, preset)
    except ValueError as error:
        parser.error(str(error))
    for key, value in OFFLINE_ENV.items():
        os.environ.setdefault(key, value)
    episodes = args.episodes if args.episodes is not None else preset.margin_episodes or preset.eval_episodes
    results = replicate(
        args.run.resolve(), args.preset, args.claim, seeds, episodes, args.device, args.reference, args.recipe
    )
    publish.mkdir(parents=True, exist_ok=True)
    (publish / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    rebuild(publish, render)


if __name__ == "__main__":
    main()
