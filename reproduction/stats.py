"""Statistics for the reproduction report, with training seeds as the unit of replication.

Success rates and paired claims (a vs b) get 95 % intervals from a two-level bootstrap (seeds, then episodes
within each seed), so seed-to-seed variance is part of every interval; a claim's verdict is read off its
interval. With few training seeds the percentile bootstrap covers less than it says (about 86 % at 3 seeds,
checked by simulation in tests/test_stats.py); `t_paired` is a Student t interval on the per-seed mean
differences, whose coverage holds at any seed count the claims read (`verdict(..., interval="t")`), and
`t_rate` the same interval on a cell's per-seed success rates.
"""

from __future__ import annotations

import numpy as np
from scipy import stats as scipy_stats

KINDS = ("greater", "ratio_at_least", "within")


def _successes(record, position: int) -> np.ndarray:
    successes = np.asarray(record["successes"], dtype=np.float64)
    if successes.ndim != 1 or successes.size == 0:
        raise ValueError(f"training seed {record.get('seed', position)!r} has no episodes")
    episode_seeds = record.get("episode_seeds")
    if episode_seeds is not None and len(episode_seeds) != successes.size:
        raise ValueError(
            f"training seed {record.get('seed', position)!r}: {len(episode_seeds)} episode seeds "
            f"but {successes.size} successes"
        )
    return successes


def seed_rates(cell) -> list[float]:
    """Success rate of each training seed, in cell order."""
    return [float(_successes(record, i).mean()) for i, record in enumerate(cell)]


def _mean(rates: list[float]) -> float | None:
    return float(np.mean(rates)) if rates else None


def _two_level(values: list[np.ndarray], resamples: int, seed: int) -> tuple[float, float]:
    """95 % percentile interval of the mean over seeds of per-seed means, under a two-level bootstrap.

    Each resample draws len(values) seeds with replacement, then, for each drawn seed, as many of its episodes
    as it has, with replacement. Episodes drawn with replacement from a seed are counted per distinct value
    (a multinomial over that seed's value frequencies), which is the same distribution as drawing indices.
    """
    if not values:
        raise ValueError("a cell needs at least one training seed")
    if isinstance(resamples, bool) or not isinstance(resamples, (int, np.integer)) or resamples < 1:
        raise ValueError(f"resamples must be a positive integer, got {resamples!r}")
    rng = np.random.default_rng(seed)
    distinct = np.unique(np.concatenate(values))
    counts = np.array([v.size for v in values])
    freqs = np.stack(
        [np.bincount(np.searchsorted(distinct, v), minlength=distinct.size) / v.size for v in values]
    )
    drawn = rng.integers(0, len(values), size=(resamples, len(values)))
    tallies = rng.multinomial(counts[drawn], freqs[drawn])
    stats = ((tallies @ distinct) / counts[drawn]).mean(axis=1)
    lo, hi = np.percentile(stats, [2.5, 97.5])
    return float(lo), float(hi)


def bootstrap_rate(cell, *, resamples: int = 10_000, seed: int = 0) -> dict:
    """Mean over training seeds of their success rates, with a two-level bootstrap 95 % interval."""
    values = [_successes(record, i) for i, record in enumerate(cell)]
    rates = [float(v.mean()) for v in values]
    lo, hi = _two_level(values, resamples, seed)
    return {
        "mean": _mean(rates),
        "ci95": [lo, hi],
        "per_seed": rates,
        "episodes": int(sum(v.size for v in values)),
        "seeds": len(values),
    }


def _index(cell, name: str) -> dict:
    """{training seed: {episode seed: success}} of one cell; duplicate keys are an error."""
    out = {}
    for i, record in enumerate(cell):
        successes = _successes(record, i)
        if "episode_seeds" not in record:
            raise ValueError(f"cell {name}, training seed {record['seed']!r}: no episode_seeds to pair by")
        if record["seed"] in out:
            raise ValueError(f"cell {name}: training seed {record['seed']!r} appears twice")
        episodes = dict(zip(record["episode_seeds"], successes))
        if len(episodes) != successes.size:
            raise ValueError(f"cell {name}, training seed {record['seed']!r}: repeated episode seeds")
        out[record["seed"]] = episodes
    return out


def paired_differences(a, b, scale_b: float) -> list[np.ndarray]:
    """Per training seed (in a's order), a - scale_b * b over episodes matched by episode seed (in a's
    order)."""
    ia, ib = _index(a, "a"), _index(b, "b")
    if ia.keys() != ib.keys():
        raise ValueError(
            f"training seeds differ: only in a {sorted(ia.keys() - ib.keys())}, "
            f"only in b {sorted(ib.keys() - ia.keys())}"
        )
    out = []
    for s, ea in ia.items():
        eb = ib[s]
        if ea.keys() != eb.keys():
            raise ValueError(
                f"training seed {s!r}: episode seeds differ: only in a {sorted(ea.keys() - eb.keys())}, "
                f"only in b {sorted(eb.keys() - ea.keys())}"
            )
        out.append(np.array([ea[e] - scale_b * eb[e] for e in ea]))
    return out


def bootstrap_paired(a, b, *, scale_b: float = 1.0, resamples: int = 10_000, seed: int = 0) -> dict:
    """Paired difference a - scale_b * b, matched by (training seed, episode seed), with a two-level bootstrap
    95 % interval that draws the same seeds and episodes from both cells."""
    diffs = paired_differences(a, b, float(scale_b))
    lo, hi = _two_level(diffs, resamples, seed)
    return {
        "mean": float(np.mean([d.mean() for d in diffs])),
        "ci95": [lo, hi],
        "pairs": int(sum(d.size for d in diffs)),
    }


def t_paired(a, b, *, scale_b: float = 1.0, level: float = 0.95) -> dict:
    """Paired difference a - scale_b * b, matched by (training seed, episode seed): the mean over training
    seeds of the per-seed mean differences, with a Student t interval over seeds (n - 1 degrees of
    freedom)."""
    per_seed = np.array([d.mean() for d in paired_differences(a, b, float(scale_b))])
    if per_seed.size < 2:
        raise ValueError(f"a t interval needs at least 2 training seeds, got {per_seed.size}")
    return {
        "mean": float(per_seed.mean()),
        "ci95": t_interval(per_seed, level),
        "per_seed": per_seed.tolist(),
        "seeds": int(per_seed.size),
        "interval": "t",
    }


def t_interval(values: np.ndarray, level: float) -> list[float]:
    """Student t interval of the mean of `values` (at least 2), n - 1 degrees of freedom."""
    mean, se = float(values.mean()), float(values.std(ddof=1) / np.sqrt(values.size))
    half = float(scipy_stats.t.ppf(0.5 + level / 2, values.size - 1)) * se
    return [mean - half, mean + half]


def t_rate(cell, *, level: float = 0.95) -> dict:
    """Mean over training seeds of their success rates, with a Student t interval over seeds."""
    rates = np.array(seed_rates(cell))
    return {
        "mean": float(rates.mean()),
        "ci95": t_interval(rates, level) if rates.size >= 2 else None,
        "per_seed": rates.tolist(),
        "seeds": int(rates.size),
        "episodes": int(sum(len(r["successes"]) for r in cell)),
    }


CLAIM_EPISODES = 100  # the fewest episodes, over all training seeds, of a cell a claim reads


def _too_few(cell, name: str, min_seeds: int, min_episodes: int) -> list[str]:
    episodes = sum(len(record["successes"]) for record in cell)
    reasons = []
    if len(cell) < min_seeds:
        reasons.append(f"{name} has {len(cell)} training seeds (< {min_seeds})")
    if episodes < min_episodes:
        reasons.append(f"{name} has {episodes} episodes (< {min_episodes})")
    return reasons


def verdict(
    kind: str,
    a,
    b,
    threshold: float,
    *,
    min_seeds: int = 3,
    min_episodes: int = CLAIM_EPISODES,
    resamples: int = 10_000,
    seed: int = 0,
    interval: str = "bootstrap",
) -> dict:
    """Verdict on a paired claim about cells a and b, read off the 95 % interval [lo, hi] of the difference.

    greater:         claim a - b > threshold
    ratio_at_least:  claim a >= threshold * b, tested as a - threshold * b >= 0; "not defined" when b's rate
    is 0 within:          claim |a - b| <= threshold

    "holds" when every point of the interval satisfies the claim, "fails" when none does, else "not shown".
    "missing" when a cell is None; then "too few episodes" when a cell has fewer than min_seeds training seeds
    or min_episodes episodes in total. `interval`: bootstrap (two-level, `bootstrap_paired`) or t
    (`t_paired`).
    """
    if interval not in ("bootstrap", "t"):
        raise ValueError(f"interval must be 'bootstrap' or 't', got {interval!r}")
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}; expected one of {KINDS}")
    result = {"verdict": None, "difference": None, "a": None, "b": None, "kind": kind, "threshold": threshold}
    if a is None or b is None:
        missing = " and ".join(name for name, cell in (("a", a), ("b", b)) if cell is None)
        result.update(verdict="missing", reason=f"no cell {missing}")
        return result
    reasons = _too_few(a, "a", min_seeds, min_episodes) + _too_few(b, "b", min_seeds, min_episodes)
    result.update(a=_mean(seed_rates(a)), b=_mean(seed_rates(b)))
    if reasons:
        result.update(verdict="too few episodes", reason="; ".join(reasons))
        return result
    if kind == "ratio_at_least" and result["b"] == 0:
        paired_differences(a, b, 1.0)  # the cells must still pair
        result.update(verdict="not defined", reason="b's success rate is 0")
        return result
    scale_b = threshold if kind == "ratio_at_least" else 1.0
    difference = (
        t_paired(a, b, scale_b=scale_b)
        if interval == "t"
        else bootstrap_paired(a, b, scale_b=scale_b, resamples=resamples, seed=seed)
    )
    lo, hi = difference["ci95"]
    if kind == "greater":
        holds, fails = lo > threshold, hi <= threshold
    elif kind == "ratio_at_least":
        holds, fails = lo >= 0, hi < 0
    else:
        holds, fails = -threshold <= lo and hi <= threshold, lo > threshold or hi < -threshold
    result.update(verdict="holds" if holds else "fails" if fails else "not shown", difference=difference)
    return result
