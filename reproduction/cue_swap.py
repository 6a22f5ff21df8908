"""Where the learned-cue model loses to the privileged-cue one: in the cue it is given, or in what it learned
from its cue? Each model is evaluated with its own cue and with the other's.

    python -m reproduction.cue_swap --run results/quick [--episodes 100] [--split validation] [--seeds 3,4]
        [--publish docs/results/cue_swap]

On episodes of `easy`, paused (the column of the cue claim; `--split` picks the range of
`reproduction/seeds.py`: validation for a diagnosis, test for a result), for every training seed of the
run's `tidal` (learned cue) and `tidal_privileged` models (`--seeds`: other seeds of them, such as those of
`python -m reproduction.replicate`):

- `tidal`, its own cue: φ_motion's decoded estimate of the target's position and velocity;
- `tidal`, given the privileged cue (the true position and velocity);
- `tidal_privileged`, its own cue;
- `tidal_privileged`, given the decoded estimate of the run's pretrained φ_motion (the one `tidal` uses).

A model given the other cue is a derived checkpoint (`stages.cue_checkpoint`). φ_motion estimates the target
`horizon` steps ahead (its pretraining report names it) and the privileged cue is the current state, so a swap
also moves the cue by that horizon. Then φ_motion's error is traced over the first seed's learned-cue episodes
(`trace_cue`). Writes `results.json` (every episode) and `tables.md` to `--publish`.
"""

import argparse
import json
import os
from dataclasses import dataclass
from pathlib import Path

from reproduction import stats
from reproduction.cells import MARGIN_CLAIMS
from reproduction.presets import PRESETS, Preset
from reproduction.processes import OFFLINE_ENV
from reproduction.report import commit, cpu, rebuild
from reproduction.seeds import SPLITS, episode_seeds, seed_base
from reproduction.stages import (
    checkpoint,
    cue_checkpoint,
    dataset_root,
    motion_weights,
    pretraining_report,
    recorded_successes,
    run_eval_workers,
)

TIER, PROTOCOL = "easy", "paused"
LEARNED, PRIVILEGED = "tidal", "tidal_privileged"
RESAMPLES = 10_000


@dataclass(frozen=True)
class Condition:
    recipe: str
    cue: str  # own | privileged | decoded

    @property
    def name(self) -> str:
        return f"{self.recipe}-{self.cue}"

    @property
    def label(self) -> str:
        model = "learned-cue model" if self.recipe == LEARNED else "privileged-cue model"
        cue = {"own": "its own cue", "privileged": "the privileged cue", "decoded": "φ_motion's decoded cue"}
        return f"{model}, {cue[self.cue]}"


CUE_CLAIM = next(claim for claim in MARGIN_CLAIMS if claim[3][0] == PRIVILEGED)
CONDITIONS = (
    Condition(LEARNED, "own"),
    Condition(LEARNED, "privileged"),
    Condition(PRIVILEGED, "own"),
    Condition(PRIVILEGED, "decoded"),
)
# (what the difference measures, a, b): a - b paired by (training seed, episode seed).
CONTRASTS = (
    ("the learned cue's error, for the learned-cue model", CONDITIONS[1], CONDITIONS[0]),
    ("the learned cue's error, for the privileged-cue model", CONDITIONS[2], CONDITIONS[3]),
    ("training on the learned cue, each model with its own cue", CONDITIONS[0], CONDITIONS[2]),
    ("training on the learned cue, both models given the decoded cue", CONDITIONS[0], CONDITIONS[3]),
)


def model_of(run: Path, condition: Condition, seed: int, preset_name: str, out: Path) -> Path:
    source = checkpoint(run, condition.recipe, seed)
    if not source.is_dir():
        raise FileNotFoundError(
            f"{source}: no checkpoint of {condition.recipe}, seed {seed}; train it with "
            f"`python -m reproduction --preset {preset_name} --stages train`."
        )
    if condition.cue == "own":
        return source
    motion = motion_weights(run, PRESETS[preset_name].motion_input)
    return cue_checkpoint(source, condition.cue, motion, out / "checkpoints" / f"{condition.name}-seed{seed}")


def eval_argv(
    preset: Preset, model: Path, seed: int, episodes: int, output_dir: Path, split: str
) -> list[str]:
    argv = [
        f"--policy.path={model}",
        "--policy.device=cpu",
        "--policy.inference_schedule=tidal",
        "--env.type=intercept",
        f"--env.task={TIER}",
        f"--env.image_size={preset.image_size}",
        f"--env.protocol={PROTOCOL}",
        f"--eval.n_episodes={episodes}",
        "--eval.batch_size=1",
        f"--seed={seed_base(split, seed)}",
        f"--output_dir={output_dir}",
    ]
    if preset.episode_length is not None:
        argv.append(f"--env.episode_length={preset.episode_length}")
    return argv


FRAME_KINDS = (
    "first call (ΔI = 0)",
    "before the first contact, in an episode that makes one",
    "in an episode that never makes contact",
    "after a contact ends",
)


def trace_cue(run: Path, preset: Preset, seed: int, episodes: int, split: str = "validation") -> dict:
    """φ_motion's error on the frames the learned-cue model meets in closed loop (`easy`, paused, episodes of
    `split`): the mean squared error of its decoded estimate against the target's state `horizon` steps
    later, in the units of its held-out error, by kind of frame (frames in contact are gated and left out),
    over all label entries and for each (named as in the dataset: position, then velocity).

    The episodes (the split's episode seeds) run through LeRobot's own `rollout` with the observations
    returned; φ_motion is applied to the recorded frames after.
    """
    import torch
    from gym_intercept.lerobot_config import CAMERA_KEY, InterceptEnvConfig
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout
    from lerobot.utils.random_utils import set_seed

    from lerobot_policy_tidal import TidalPolicy

    ckpt = checkpoint(run, LEARNED, seed)
    policy = TidalPolicy.from_pretrained(ckpt).eval()
    pretrained = pretraining_report(motion_weights(run, preset.motion_input))["args"]
    lag, horizon = pretrained["lag"], pretrained["horizon"]
    stats = json.loads((dataset_root(run) / "meta" / "stats.json").read_text())[
        "observation.environment_state"
    ]
    labels = pretrained["label_indices"]
    info = json.loads((dataset_root(run) / "meta" / "info.json").read_text())["features"]
    names = [info["observation.environment_state"]["names"][i] for i in labels]
    mean, std = (torch.tensor(stats[k], dtype=torch.float32)[labels] for k in ("mean", "std"))
    env_cfg = InterceptEnvConfig(
        task=TIER,
        image_size=preset.image_size,
        protocol=PROTOCOL,
        **({} if preset.episode_length is None else {"episode_length": preset.episode_length}),
    )
    env = next(iter(next(iter(make_env(env_cfg, n_envs=1).values())).values()))
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    squared = {kind: [] for kind in FRAME_KINDS}
    outcomes = []
    set_seed(seed_base(split, seed))
    try:
        with torch.no_grad():
            for episode in range(episodes):
                data = rollout(
                    env,
                    policy,
                    env_pre,
                    env_post,
                    pre,
                    post,
                    seeds=[seed_base(split, seed) + episode],
                    return_observations=True,
                )
                steps = int(data["done"][0].long().argmax()) + 1  # the observations the policy acted on
                outcomes.append(int(data["success"][0, :steps].any()))
                frames = data["observation"][CAMERA_KEY][0, :steps]
                target = (
                    data["observation"]["observation.environment_state"][0, :steps, labels] - mean
                ) / std
                contact = data["observation"]["observation.contact"][0, :steps].reshape(-1) > 0.5
                t = torch.arange(steps)
                estimate = policy.motion.pretrain_head(policy.motion(frames[(t - lag).clamp(min=0)], frames))
                error = (estimate - target[(t + horizon).clamp(max=steps - 1)]) ** 2  # (steps, entries)
                touched = bool(contact.any())
                first = int(contact.long().argmax()) if touched else steps
                for i in range(steps):
                    if contact[i]:
                        continue
                    kind = (
                        FRAME_KINDS[0]
                        if i == 0
                        else FRAME_KINDS[1]
                        if touched and i < first
                        else FRAME_KINDS[2]
                        if not touched
                        else FRAME_KINDS[3]
                    )
                    squared[kind].append(error[i])
    finally:
        env.close()

    def summary(errors: list) -> dict:
        if not errors:
            return {"count": 0, "mse": None, "mse_by_entry": None}
        by_entry = torch.stack(errors).mean(dim=0)
        return {
            "count": len(errors),
            "mse": float(by_entry.mean()),
            "mse_by_entry": dict(zip(names, map(float, by_entry))),
        }

    return {
        "seed": seed,
        "episodes": episodes,
        "successes": outcomes,
        "frames": {kind: summary(errors) for kind, errors in squared.items()},
    }


def render(results: dict, dest: Path) -> None:
    cells = {c["name"]: c["seeds"] for c in results["conditions"]}
    lines = [
        f"# The cue swap — preset `{results['preset']}`",
        "",
        f"Commit `{results['commit']}`; {results['machine']}; the models of a run whose training ran at "
        f"{', '.join(f'`{c[:7]}`' for c in results['models_trained_at']) or 'an unrecorded commit'}. "
        f"{results['episodes']} {results.get('split', 'validation')} episodes of "
        f"`{TIER}`, {PROTOCOL}, per training seed ({', '.join(map(str, results['seeds']))}); "
        "the same episode seeds in every row. Each cell: mean over training seeds of the per-seed success "
        "rate, its 95 % two-level bootstrap interval, the episodes behind it and each seed's successes.",
        "",
        "| model | cue at evaluation | success |",
        "|---|---|---|",
    ]
    for condition in CONDITIONS:
        seeds = cells[condition.name]
        rate = stats.bootstrap_rate(seeds, resamples=RESAMPLES)
        model, cue = condition.label.split(", ")
        lines.append(
            f"| {model} | {cue} | {rate['mean']:.2f} [{rate['ci95'][0]:.2f}, {rate['ci95'][1]:.2f}] "
            f"(n={rate['episodes']}; {'/'.join(str(sum(s['successes'])) for s in seeds)}) |"
        )
    lines += [
        "",
        "Paired differences (a − b over the same training seed and episode seed), 95 % two-level "
        "bootstrap interval:",
        "",
        "| what it measures | a | b | a − b [95 %] |",
        "|---|---|---|---|",
    ]
    for text, a, b in CONTRASTS:
        diff = stats.bootstrap_paired(cells[a.name], cells[b.name], resamples=RESAMPLES)
        lines.append(
            f"| {text} | {a.label} | {b.label} | {diff['mean']:+.2f} "
            f"[{diff['ci95'][0]:+.2f}, {diff['ci95'][1]:+.2f}] |"
        )
    text, _, _, _, margin = CUE_CLAIM
    claim = stats.verdict(
        "within", cells[CONDITIONS[0].name], cells[CONDITIONS[2].name], margin, resamples=RESAMPLES
    )
    if claim["difference"] is None:  # too few seeds or episodes: no interval to read a verdict off
        lines += ["", f"The report's claim, {text}: {claim['verdict']} ({claim.get('reason', '')})."]
    else:
        lo, hi = claim["difference"]["ci95"]
        lines += [
            "",
            f"The report's claim on these episodes, each model with its own cue: {text} — "
            f"**{claim['verdict']}** (difference {claim['difference']['mean']:+.2f} [{lo:+.2f}, {hi:+.2f}]; "
            f"*holds* needs the whole interval within ±{margin}).",
        ]
    trace = results.get("trace")
    if trace:
        motion = results["motion_pretraining"]
        lines += [
            "",
            f"φ_motion's error in closed loop: the learned-cue model (training seed {trace['seed']}) on the "
            f"first {trace['episodes']} of these episodes ({sum(trace['successes'])} successes), decoded "
            "estimate "
            f"against the target's state {motion['args']['horizon']} steps later, frames in contact left out "
            "(the gate zeroes the cue there):",
            "",
        ]
        # Traces that name their label entries get a column per entry (earlier traces hold the mean only).
        entries = next(
            (list(f["mse_by_entry"]) for f in trace["frames"].values() if f.get("mse_by_entry")), []
        )
        blank = " |" * len(entries)
        lines += [
            "| frames | count | MSE (normalised labels) |" + "".join(f" {e} |" for e in entries),
            "|---|---|---|" + "---|" * len(entries),
        ]
        for kind, frames in trace["frames"].items():
            mse = "–" if frames["mse"] is None else f"{frames['mse']:.3f}"
            by_entry = frames.get("mse_by_entry") or {}
            lines.append(
                f"| {kind} | {frames['count']} | {mse} |"
                + ("".join(f" {by_entry[e]:.3f} |" for e in entries) if by_entry else " – |" * len(entries))
            )
        lines += [
            f"| held-out frames of the oracle episodes (pretraining report) | {motion['val_frames']} | "
            f"{motion['motion_predictor']:.3f} |" + blank,
            f"| zero motion on those frames (the label mean) | {motion['val_frames']} | "
            f"{motion['zero_motion']:.3f} |" + blank,
        ]
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "tables.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m reproduction.cue_swap", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--run", type=Path, default=Path("results/quick"), help="a reproduction run directory"
    )
    parser.add_argument(
        "--preset", choices=sorted(PRESETS), default="quick", help="the preset the run was made with"
    )
    parser.add_argument("--episodes", type=int, default=100, help="episodes per condition and seed")
    parser.add_argument(
        "--split",
        choices=sorted(SPLITS),
        default="validation",
        help="episode seeds (reproduction/seeds.py): validation for a diagnosis, test for a result",
    )
    parser.add_argument(
        "--seeds",
        default=None,
        help="training seeds of the run's models, comma-separated "
        "(default: the preset's; e.g. the fresh seeds of `python -m reproduction.replicate`)",
    )
    parser.add_argument(
        "--trace-episodes",
        type=int,
        default=50,
        help="episodes of the first seed's learned-cue model over which φ_motion's closed-loop error "
        "is traced (0: none)",
    )
    parser.add_argument("--out", type=Path, default=Path("outputs/cue_swap"), help="working directory")
    parser.add_argument("--publish", type=Path, default=Path("docs/results/cue_swap"))
    parser.add_argument(
        "--report-only", action="store_true", help="rebuild tables.md from --publish's results.json"
    )
    args = parser.parse_args(argv)
    publish = args.publish.resolve()
    if args.report_only:
        return rebuild(publish, render)
    if args.episodes < 1 or not 0 <= args.trace_episodes <= args.episodes:
        parser.error("--episodes must be >= 1 and --trace-episodes between 0 and --episodes")
    for key, value in OFFLINE_ENV.items():
        os.environ.setdefault(key, value)
    preset, run, out = PRESETS[args.preset], args.run.resolve(), args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    seeds = (
        preset.seeds_of(PRIVILEGED) if args.seeds is None else tuple(int(s) for s in args.seeds.split(","))
    )
    planned = {
        (c, s): (model_of(run, c, s, args.preset, out), out / f"eval-{args.split}" / c.name / f"seed{s}")
        for c in CONDITIONS
        for s in seeds
    }
    # A condition evaluated on as many episodes as asked is kept: an interrupted run resumes.
    jobs = [
        eval_argv(preset, model, s, args.episodes, output_dir, args.split)
        for (c, s), (model, output_dir) in planned.items()
        if len(recorded_successes(output_dir) or []) != args.episodes
    ]
    if jobs:
        workers = min(preset.eval_workers, len(jobs))
        run_eval_workers([jobs[w::workers] for w in range(workers)], out, "todo")
    conditions = [
        {
            "name": c.name,
            "recipe": c.recipe,
            "cue": c.cue,
            "seeds": [
                {
                    "seed": s,
                    "episode_seeds": episode_seeds(seed_base(args.split, s), args.episodes),
                    "successes": recorded_successes(planned[c, s][1]),
                    "argv": [
                        "lerobot-eval",
                        *eval_argv(preset, planned[c, s][0], s, args.episodes, planned[c, s][1], args.split),
                    ],
                }
                for s in seeds
            ],
        }
        for c in CONDITIONS
    ]
    trace = trace_cue(run, preset, seeds[0], args.trace_episodes, args.split) if args.trace_episodes else None
    times = run / "stage_times.json"
    stage_runs = json.loads(times.read_text()) if times.exists() else []
    trained_at = sorted({t["commit"] for t in stage_runs if t["stage"] == "train"})
    results = {
        "commit": commit(),
        "machine": f"{cpu()}, {os.cpu_count()} cores",
        "run": str(args.run),
        "models_trained_at": trained_at,
        "preset": args.preset,
        "split": args.split,
        "episodes": args.episodes,
        "seeds": list(seeds),
        "conditions": conditions,
        "motion_pretraining": pretraining_report(motion_weights(run, preset.motion_input)),
        "trace": trace,
    }
    publish.mkdir(parents=True, exist_ok=True)
    # The paths of this machine written as <out> and <run>.
    text = json.dumps(results, indent=1).replace(str(out), "<out>").replace(str(run), "<run>")
    (publish / "results.json").write_text(text)
    render(json.loads(text), publish)
    print((publish / "tables.md").read_text())


if __name__ == "__main__":
    main()
