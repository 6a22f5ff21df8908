"""Oracle demonstrations as a LeRobotDataset v3 (paper §IV-A "Data Collection": successful
paused-physics oracle episodes for fine-tuning), seeded and resumable.

    python -m gym_intercept.collect --task easy --episodes 200 --root DIR [--seed 0] [--image-size 64]
    [--no-video]

`--task static,easy,hard` collects one mixed-tier dataset: attempt `i` runs tier i mod 3.
Attempt `i` runs the env with the seed derived from (--seed, i); only successful attempts are kept,
so a rerun with the same flags writes the same episodes. Resuming: lerobot writes parquet footers
only in `finalize()`, and a killed process leaves the files of its unfinalized episodes unreadable.
So the collector finalizes every `--checkpoint-every` episodes, records the finished files and a
copy of the metadata lerobot rewrites in place (`meta/info.json`, `stats.json`, `tasks.parquet`) in
`DIR/.collect/`, and reopens with `LeRobotDataset.resume` (which starts new data, episode and video
files). A restart rolls back to the last checkpoint and replays the attempts after it, which yields
the same episodes again: nothing is lost or duplicated.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from chunk_timing import CONTROL
from tqdm import tqdm

from gym_intercept.lerobot_config import ACTION_NAMES, AGENT_POS_NAMES, CAMERA, CAMERA_KEY, ENV_STATE_NAMES
from gym_intercept.oracle import InterceptOracle, WanderingOracle, run_episode
from gym_intercept.tiers import get_tier

STATE_DIR = ".collect"  # inside the dataset root; lerobot reads only meta/, data/ and videos/
STATE_FILE = "state.json"
REWRITTEN_IN_PLACE = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")


# The collector only writes (videos are encoded with PyAV whatever this says). Naming the read-back backend
# skips lerobot's torchcodec probe, which logs a ~200-line traceback where FFmpeg's shared libraries are
# missing.
READ_BACKEND = "pyav"


def attempt_seed(base_seed: int, attempt: int) -> int:
    """The env seed of collection attempt `attempt` from base seed `base_seed` (independent streams)."""
    return int(np.random.SeedSequence([base_seed, attempt]).generate_state(1)[0])


def episode_origins(root: str | Path) -> list[tuple[str, int]]:
    """(tier, env seed) of each saved episode of a dataset this collector wrote, in episode order: attempt `a`
    ran tier a mod (number of tiers) from `attempt_seed(seed, a)`. The tier is not readable from the task
    string, which `easy` and `hard` share."""
    state = Checkpoints(Path(root)).load()
    if state is None:
        raise FileNotFoundError(
            f"{root} has no {STATE_DIR}/{STATE_FILE}: it was not written by gym_intercept.collect, "
            "so its episodes' tiers and seeds are unknown"
        )
    tiers = state["settings"]["task"].split(",")
    return [(tiers[a % len(tiers)], attempt_seed(state["settings"]["seed"], a)) for a in state["attempts"]]


def dataset_features(image_size: int, video: bool) -> dict:
    """The LeRobotDataset features the collector records."""
    return {
        CAMERA_KEY: {
            "dtype": "video" if video else "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {
            "dtype": "float32",
            "shape": (len(AGENT_POS_NAMES),),
            "names": list(AGENT_POS_NAMES),
        },
        "observation.contact": {"dtype": "float32", "shape": (1,), "names": ["contact"]},
        "observation.environment_state": {
            "dtype": "float32",
            "shape": (len(ENV_STATE_NAMES),),
            "names": list(ENV_STATE_NAMES),
        },
        "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
    }


class Checkpoints:
    """The collector's record in DIR/.collect/: settings, progress and the last consistent state."""

    def __init__(self, root: Path):
        self.root = root
        self.dir = root / STATE_DIR
        self.path = self.dir / STATE_FILE

    def load(self) -> dict | None:
        return json.loads(self.path.read_text()) if self.path.is_file() else None

    def save(self, state: dict, *, snapshot: bool) -> dict:
        """Record `state`; with `snapshot`, the dataset on disk is finalized and becomes the rollback
        point."""
        state = dict(state)
        if snapshot:
            tag = f"ckpt-{state['episodes']:06d}"
            copy_dir = self.dir / tag
            shutil.rmtree(copy_dir, ignore_errors=True)
            for rel in REWRITTEN_IN_PLACE:
                if (self.root / rel).is_file():
                    (copy_dir / rel).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(self.root / rel, copy_dir / rel)
            state["snapshot"] = tag
            state["files"] = sorted(self._dataset_files())
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(state, indent=1))
        os.replace(tmp, self.path)  # atomic: a kill leaves either the old or the new record
        for old in self.dir.glob("ckpt-*"):
            if old.name != state.get("snapshot"):
                shutil.rmtree(old)
        return state

    def roll_back(self, state: dict) -> None:
        """Delete what was written after the checkpoint and restore the rewritten metadata."""
        keep = set(state["files"])
        for rel in self._dataset_files():
            if rel not in keep:
                (self.root / rel).unlink()
        for rel in REWRITTEN_IN_PLACE:
            saved = self.dir / state["snapshot"] / rel
            if saved.is_file():
                shutil.copy2(saved, self.root / rel)
        for path in sorted(self.root.rglob("*"), reverse=True):  # deepest first
            if (
                path.is_dir()
                and STATE_DIR not in path.relative_to(self.root).parts
                and not any(path.iterdir())
            ):
                path.rmdir()

    def _dataset_files(self) -> set[str]:
        files = set()
        for path in self.root.rglob("*"):
            rel = path.relative_to(self.root)
            if path.is_file() and rel.parts[0] != STATE_DIR:
                files.add(rel.as_posix())
        return files


def _is_empty_dataset(root: Path) -> bool:
    """Only the header LeRobotDataset.create writes: nothing there to lose."""
    files = [p for p in root.rglob("*") if p.is_file()]
    return [p.relative_to(root).as_posix() for p in files] == ["meta/info.json"] and json.loads(
        files[0].read_text()
    ).get("total_episodes") == 0


def collect(
    task: str,
    episodes: int,
    root: str | Path,
    *,
    seed: int = 0,
    image_size: int = 64,
    video: bool = True,
    checkpoint_every: int = 10,
    repo_id: str | None = None,
    max_attempts: int | None = None,
    wander_steps: int = 0,
) -> Path:
    """Collect `episodes` successful oracle episodes of `task` into a LeRobotDataset at `root`, resuming a
    stopped collection there."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    tiers = [get_tier(name) for name in task.split(",")]
    if episodes < 1 or checkpoint_every < 1:
        raise ValueError(f"--episodes ({episodes}) and --checkpoint-every ({checkpoint_every}) must be >= 1.")
    root = Path(root)
    repo_id = repo_id or f"local/intercept_{'_'.join(t.name for t in tiers)}"
    if wander_steps < 0:
        raise ValueError(f"--wander-steps must be >= 0, got {wander_steps}.")
    settings = dict(task=task, seed=seed, image_size=image_size, video=video)
    if wander_steps:
        settings["wander_steps"] = wander_steps
    checkpoints = Checkpoints(root)
    state = checkpoints.load() if root.exists() else None
    if root.exists() and state is None:
        if not _is_empty_dataset(root):
            raise FileExistsError(
                f"--root {root} exists but was not written by this collector; choose a new --root."
            )
        shutil.rmtree(root)  # killed between creating the dataset and recording the first state
    if state is not None and state["settings"] != settings:
        raise ValueError(
            f"--root {root} was collected with {state['settings']}, not {settings}; "
            "pass the same --task/--seed/--image-size/--video to extend it, or choose a new --root."
        )
    if state is not None and state["episodes"] == 0:
        shutil.rmtree(root)  # nothing worth keeping was finalized yet
        state = None

    if state is None:
        dataset = LeRobotDataset.create(
            repo_id,
            fps=int(CONTROL.fps),
            features=dataset_features(image_size, video),
            root=root,
            robot_type="panda",
            use_videos=video,
            video_backend=READ_BACKEND,
        )
        state = checkpoints.save(
            dict(settings=settings, episodes=0, next_attempt=0, attempts=[]), snapshot=True
        )
    else:
        checkpoints.roll_back(state)
        if state["episodes"] >= episodes:
            print(f"{root} already holds {state['episodes']} episodes; nothing to do.")
            return root
        dataset = LeRobotDataset.resume(repo_id, root=root, video_backend=READ_BACKEND)

    envs = [gym.make(tier.gym_id, image_size=image_size) for tier in tiers]
    oracles = [WanderingOracle(env, wander_steps) if wander_steps else InterceptOracle(env) for env in envs]
    max_attempts = max_attempts if max_attempts is not None else 2 * episodes + 20
    saved, attempt, attempts = state["episodes"], state["next_attempt"], list(state["attempts"])
    progress = tqdm(total=episodes, initial=saved, desc=f"collect {task}", unit="ep")
    start, new_episodes = time.perf_counter(), 0
    try:
        while saved < episodes:
            if attempt >= max_attempts:
                raise RuntimeError(
                    f"{attempt} attempts gave only {saved} successful episodes; the oracle is failing on "
                    f"task {task!r} (raise --max-attempts to keep trying)."
                )
            frames: list[dict] = []
            tier, env, oracle = (
                tiers[attempt % len(tiers)],
                envs[attempt % len(tiers)],
                oracles[attempt % len(tiers)],
            )

            def keep(obs, action):
                frames.append(
                    {
                        CAMERA_KEY: obs["pixels"][CAMERA],
                        "observation.state": obs["agent_pos"],
                        "observation.contact": obs["contact"],
                        "observation.environment_state": obs["environment_state"],
                        "action": action,
                        "task": tier.description,
                    }
                )

            result = run_episode(env, oracle, attempt_seed(seed, attempt), on_step=keep)
            attempt += 1
            if result["success"]:
                for frame in frames:
                    dataset.add_frame(frame)
                dataset.save_episode()
                saved += 1
                new_episodes += 1
                attempts.append(attempt - 1)
                progress.update()
            progress.set_postfix(attempts=attempt, kept=f"{saved / max(attempt, 1):.0%}")
            if result["success"] and (saved % checkpoint_every == 0 or saved == episodes):
                dataset.finalize()
                state = checkpoints.save(
                    dict(settings=settings, episodes=saved, next_attempt=attempt, attempts=attempts),
                    snapshot=True,
                )
                if saved < episodes:
                    dataset = LeRobotDataset.resume(repo_id, root=root, video_backend=READ_BACKEND)
    finally:
        progress.close()
        for env in envs:
            env.close()
    minutes = (time.perf_counter() - start) / 60
    print(
        f"{root}: {saved} episodes ({new_episodes} new in {minutes:.2f} min, "
        f"{new_episodes / max(minutes, 1e-9):.1f} episodes/min), {attempt} attempts."
    )
    return root


def main(argv: list[str] | None = None) -> None:
    """The command line of the collector."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--task", required=True, help="static | easy | hard, or a comma list for a mixed-tier dataset"
    )
    parser.add_argument(
        "--episodes", type=int, required=True, help="successful episodes the dataset should hold"
    )
    parser.add_argument(
        "--root", required=True, help="dataset directory (created, or resumed if collected before)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="base seed; attempt i uses a seed derived from (seed, i)"
    )
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument(
        "--video",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="store images as AV1 video (default) or as PNG frames (--no-video)",
    )
    parser.add_argument("--checkpoint-every", type=int, default=10, help="finalize after this many episodes")
    parser.add_argument("--repo-id", default=None, help="dataset label (default local/intercept_<tiers>)")
    parser.add_argument("--max-attempts", type=int, default=None, help="give up after this many attempts")
    parser.add_argument(
        "--wander-steps",
        type=int,
        default=0,
        help="start each episode with up to this many calls of random hand motion before the oracle "
        "(gym_intercept.oracle.WanderingOracle): φ_motion pretraining data, not demonstrations",
    )
    args = parser.parse_args(argv)
    collect(
        args.task,
        args.episodes,
        args.root,
        seed=args.seed,
        image_size=args.image_size,
        video=args.video,
        checkpoint_every=args.checkpoint_every,
        repo_id=args.repo_id,
        max_attempts=args.max_attempts,
        wander_steps=args.wander_steps,
    )


if __name__ == "__main__":
    main()
