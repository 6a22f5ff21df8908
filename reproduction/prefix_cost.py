"""Training-time RTC's floor measured on a league run: its model with the clamped prefix against the same
weights run without one (`ttrtc` against `ttrtc_no_prefix`, hard, every delay), paired by training seed and
episode seed, and pooled over the delays at which a prefix is handed over (d > 0).

    python -m reproduction.prefix_cost docs/results/league/results.json   # writes prefix_cost.md beside it

Read after the run, not a claim fixed before it: it measures what the prefix does to these models, it does not
decide a comparison.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from reproduction import stats
from reproduction.league import DELAYS, LeagueCell, on_episodes_of


def paired(a: list[dict], b: list[dict]) -> np.ndarray:
    """Per training seed: the mean of a - b over the episode seeds both cells ran."""
    if [r["seed"] for r in a] != [r["seed"] for r in b]:
        raise ValueError(f"training seeds differ: {[r['seed'] for r in a]} and {[r['seed'] for r in b]}")
    both = stats.paired_differences(on_episodes_of(a, b), on_episodes_of(b, a), 1.0)
    return np.array([d.mean() for d in both])


def prefix_cost(results: dict) -> list[dict]:
    cells = {c["name"]: c["seeds"] for c in results["cells"]}
    rows, pooled = [], []
    for d in DELAYS:
        a = cells[LeagueCell("ttrtc", "hard", "async", delay=d).name]
        b = cells[LeagueCell("ttrtc_no_prefix", "hard", "async", delay=d).name]
        per_seed = paired(a, b)
        rows.append(dict(delay=d, per_seed=per_seed.tolist(), mean=float(per_seed.mean())))
        if d:
            pooled.append(per_seed)
    for row in rows:
        row["ci95"] = stats.t_interval(np.array(row["per_seed"]), 0.95)
    over = np.mean(pooled, axis=0)
    rows.append(
        dict(delay="2-8", per_seed=over.tolist(), mean=float(over.mean()), ci95=stats.t_interval(over, 0.95))
    )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", type=Path, help="a league run's results.json")
    args = parser.parse_args()
    rows = prefix_cost(json.loads(args.results.read_text()))
    lines = [
        "| d | clamped prefix − no prefix (per seed) | mean [95 % t interval over seeds] |",
        "|---|---|---|",
    ]
    lines += [
        f"| {r['delay']} | {', '.join(f'{v:+.2f}' for v in r['per_seed'])} | "
        f"{r['mean']:+.2f} [{r['ci95'][0]:+.2f}, {r['ci95'][1]:+.2f}] |"
        for r in rows
    ]
    text = "\n".join(lines) + "\n"
    (args.results.parent / "prefix_cost.md").write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
