"""Does a policy that runs on across intercept_sim's automatic resets still succeed? Prints a table.

    python examples/policy_reset_check.py --checkpoint DIR [--episodes 3] [--seed 1000]

Drives the robot in this process the way lerobot-rollout's sync engine does (one `select_action` per 20 ms
tick, the policy's own processors), twice over the same episodes: once without touching the policy when
the cell resets itself (what lerobot-rollout's default strategy and LeRobot's async client do), once with
`policy.reset()` at each new episode, and traces the gripper through the first ticks of the second episode.
The checkpoint must deploy on the robot (no contact gate, no
privileged cue; docs/deployment.md).
"""

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from chunk_timing import CONTROL  # noqa: E402
from gym_intercept.sim_robot import ACTION_KEYS, CAMERA_KEY, STATE_KEYS, InterceptSim, InterceptSimConfig  # noqa: E402
from gym_intercept.tiers import TIERS  # noqa: E402
from lerobot.policies.factory import make_pre_post_processors  # noqa: E402

from lerobot_policy_tidal import TidalPolicy  # noqa: E402

DT = CONTROL.dt


def run(
    checkpoint: str, episodes: int, seed: int, reset: bool
) -> tuple[list[dict], list[tuple[float, float]]]:
    """The episode records, and (gripper command, gripper opening in m) at each tick of the second episode."""
    policy = TidalPolicy.from_pretrained(checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, checkpoint)
    camera = policy.config.visual_keys[
        0
    ]  # observation.images.workspace (observation.image before it was named)
    log = Path(tempfile.mkdtemp()) / "episodes.jsonl"
    robot = InterceptSim(
        InterceptSimConfig(
            calibration_dir=log.parent / "calibration",
            task="easy",
            seed=seed,
            image_size=policy.config.image_features[camera].shape[-1],
            episode_log_path=str(log),
        )
    )
    robot.connect()

    def act() -> torch.Tensor:
        obs = robot.get_observation()
        batch = {
            "observation.state": torch.tensor([[obs[k] for k in STATE_KEYS]], dtype=torch.float32),
            camera: torch.from_numpy(obs[CAMERA_KEY]).permute(2, 0, 1)[None].float() / 255,
            "task": [TIERS["easy"].description],
        }
        with torch.no_grad():
            return post(policy.select_action(pre(batch)))[0]

    seen, trace = 0, []
    try:
        for _ in range(2 * policy.config.chunk_size):  # warm up while the first episode waits for a command
            act()
        policy.reset()
        while (done := len(log.read_text().splitlines()) if log.exists() else 0) < episodes:
            if done != seen:  # the cell has reset itself
                seen = done
                if reset:
                    policy.reset()
            tick = time.monotonic()
            action = act()
            robot.send_action(dict(zip(ACTION_KEYS, action.tolist())))
            if done == 1:
                trace.append((float(action[3]), robot.get_observation()["gripper_opening.pos"]))
            time.sleep(max(0.0, DT - (time.monotonic() - tick)))
    finally:
        robot.disconnect()
    return [json.loads(line) for line in log.read_text().splitlines()][:episodes], trace


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        "| policy at each cell reset | "
        + " | ".join(f"seed {args.seed + k}" for k in range(args.episodes))
        + " | successes |"
    )
    print("|---|" + "---|" * (args.episodes + 1))
    traces = {}
    for reset in (False, True):
        records, traces[reset] = run(args.checkpoint, args.episodes, args.seed, reset)
        print(
            f"| {'policy.reset()' if reset else 'left as is'} | "
            + " | ".join(f"{r['end']} ({r['sim_steps']} ticks)" for r in records)
            + f" | {sum(r['success'] for r in records)}/{len(records)} |",
            flush=True,
        )
    ticks = range(0, 40, 4)
    print("\nSecond episode, gripper command (-1 open, +1 closed) / opening (mm) at tick k after the reset\n")
    print("| policy at each cell reset | " + " | ".join(f"k={k}" for k in ticks) + " |")
    print("|---|" + "---|" * len(ticks))
    for reset, trace in traces.items():
        print(
            f"| {'policy.reset()' if reset else 'left as is'} | "
            + " | ".join(f"{c:+.1f} / {o * 1000:.0f}" for c, o in trace[:40:4])
            + " |"
        )


if __name__ == "__main__":
    main()
