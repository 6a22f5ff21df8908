"""reproduction/stats.py: seed-level bootstrap intervals and the verdicts of paired claims, on synthetic
cells."""

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from reproduction.stats import bootstrap_paired, bootstrap_rate, seed_rates, t_paired, verdict  # noqa: E402


def cell(*rates, episodes=100, pattern=0):
    """One record per rate: exactly round(rate * episodes) successes, placed by a seeded shuffle."""
    records = []
    for s, rate in enumerate(rates):
        hits = round(rate * episodes)
        successes = np.array([1] * hits + [0] * (episodes - hits))
        np.random.default_rng(1000 * pattern + s).shuffle(successes)
        records.append(
            {
                "seed": s,
                "episode_seeds": list(range(1000 + 1000 * s, 1000 + 1000 * s + episodes)),
                "successes": successes.tolist(),
            }
        )
    return records


def width(result):
    return result["ci95"][1] - result["ci95"][0]


def test_seed_rates_in_cell_order():
    assert seed_rates(cell(0.2, 0.7, 0.5, episodes=10)) == [0.2, 0.7, 0.5]


def test_bootstrap_rate_fields():
    result = bootstrap_rate(cell(0.2, 0.5, 0.8, episodes=40))
    assert result["per_seed"] == [0.2, 0.5, 0.8]
    assert result["mean"] == pytest.approx(0.5)
    assert (result["episodes"], result["seeds"]) == (120, 3)
    lo, hi = result["ci95"]
    assert 0.0 <= lo < result["mean"] < hi <= 1.0
    json.dumps(result)  # plain Python numbers only


def test_bootstrap_is_deterministic():
    a, b = cell(0.3, 0.6, 0.5, episodes=34), cell(0.2, 0.4, 0.5, episodes=34, pattern=1)
    assert json.dumps(bootstrap_rate(a)) == json.dumps(bootstrap_rate(a))
    assert json.dumps(bootstrap_paired(a, b)) == json.dumps(bootstrap_paired(a, b))
    assert json.dumps(verdict("greater", a, b, 0.0, min_episodes=0)) == json.dumps(
        verdict("greater", a, b, 0.0, min_episodes=0)
    )
    # The interval's ends lie on a grid of 1/102, so a different seed may hit the same ends; over several it
    # will not.
    assert len({tuple(bootstrap_rate(a, seed=s)["ci95"]) for s in range(5)}) > 1


def test_interval_includes_seed_to_seed_variance():
    agree, disagree = cell(0.5, 0.5, 0.5), cell(0.1, 0.5, 0.9)
    assert bootstrap_rate(agree)["mean"] == pytest.approx(bootstrap_rate(disagree)["mean"])
    # Pooled over episodes both are 150/300; only resampling seeds separates them.
    assert width(bootstrap_rate(disagree)) > 2 * width(bootstrap_rate(agree))


def test_episodes_are_resampled_within_seeds():
    assert width(bootstrap_rate(cell(0.5, 0.5, 0.5))) > 0.05


def test_fast_enough():
    a, b = cell(0.3, 0.6, 0.5, episodes=34), cell(0.2, 0.4, 0.5, episodes=34, pattern=1)
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        bootstrap_paired(a, b, resamples=10_000)
        best = min(best, time.perf_counter() - start)
    assert best < 0.5


def test_paired_uses_the_same_draws_in_both_cells():
    a = cell(0.3, 0.6, 0.5)
    result = bootstrap_paired(a, a)
    assert result == {"mean": 0.0, "ci95": [0.0, 0.0], "pairs": 300}


def shuffled(c):
    """The same cell with its seeds reversed and each seed's episodes permuted."""
    out = [dict(r) for r in reversed(c)]
    for r in out:
        order = np.random.default_rng(r["seed"]).permutation(len(r["successes"]))
        r["episode_seeds"] = [r["episode_seeds"][i] for i in order]
        r["successes"] = [r["successes"][i] for i in order]
    return out


def test_paired_matches_by_seed_and_episode_seed_not_order():
    a, b = cell(0.3, 0.6, 0.5), cell(0.2, 0.4, 0.5, pattern=1)
    assert bootstrap_paired(a, shuffled(b)) == bootstrap_paired(a, b)
    assert bootstrap_paired(a, shuffled(a))["ci95"] == [0.0, 0.0]


def test_paired_mean_is_over_seeds_and_scales_b():
    a, b = cell(0.6, 0.8, 0.4), cell(0.2, 0.2, 0.2, pattern=1)
    assert bootstrap_paired(a, b)["mean"] == pytest.approx(0.4)
    assert bootstrap_paired(a, b, scale_b=2.0)["mean"] == pytest.approx(0.2)


def test_pairing_mismatch_names_training_seeds():
    a, b = cell(0.5, 0.5, 0.5), cell(0.5, 0.5, 0.5)
    b[2] = dict(b[2], seed=7)
    with pytest.raises(ValueError, match=r"training seeds differ: only in a \[2\], only in b \[7\]"):
        bootstrap_paired(a, b)


def test_pairing_mismatch_names_episode_seeds():
    a, b = cell(0.5, 0.5, 0.5), cell(0.5, 0.5, 0.5)
    b[1] = dict(b[1], episode_seeds=[9999] + b[1]["episode_seeds"][1:])
    with pytest.raises(
        ValueError, match=r"training seed 1: episode seeds differ: only in a \[2000\], only in b \[9999\]"
    ):
        bootstrap_paired(a, b)
    with pytest.raises(ValueError, match="episode seeds differ"):
        verdict("greater", a, b, 0.0)


# (kind, threshold, a's per-seed rates, b's per-seed rates, expected verdict)
CASES = [
    ("greater", 0.1, (0.9, 0.8, 0.85), (0.3, 0.35, 0.3), "holds"),
    ("greater", 0.1, (0.6, 0.5, 0.55), (0.5, 0.4, 0.45), "not shown"),  # mean difference = threshold
    ("greater", 0.1, (0.3, 0.35, 0.3), (0.9, 0.8, 0.85), "fails"),
    ("ratio_at_least", 2.0, (0.8, 0.7, 0.75), (0.2, 0.2, 0.25), "holds"),
    ("ratio_at_least", 2.0, (0.4, 0.5, 0.6), (0.2, 0.25, 0.3), "not shown"),  # exactly twice
    ("ratio_at_least", 2.0, (0.3, 0.3, 0.35), (0.5, 0.45, 0.5), "fails"),
    ("ratio_at_least", 2.0, (0.3, 0.3, 0.35), (0.0, 0.0, 0.0), "not defined"),
    ("ratio_at_least", 0.5, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "not defined"),
    ("within", 0.2, (0.5, 0.55, 0.6), (0.5, 0.55, 0.6), "holds"),
    ("within", 0.2, (0.7, 0.75, 0.8), (0.5, 0.55, 0.6), "not shown"),  # mean difference = threshold
    ("within", 0.2, (0.9, 0.95, 0.9), (0.3, 0.35, 0.3), "fails"),  # entirely above +threshold
    ("within", 0.2, (0.3, 0.35, 0.3), (0.9, 0.95, 0.9), "fails"),  # entirely below -threshold
]


@pytest.mark.parametrize("kind, threshold, rates_a, rates_b, expected", CASES)
def test_verdict(kind, threshold, rates_a, rates_b, expected):
    a, b = cell(*rates_a), cell(*rates_b, pattern=1)
    result = verdict(kind, a, b, threshold)
    assert result["verdict"] == expected, result
    assert (result["kind"], result["threshold"]) == (kind, threshold)
    assert result["a"] == pytest.approx(np.mean(rates_a)) and result["b"] == pytest.approx(np.mean(rates_b))
    if expected == "not defined":
        assert result["difference"] is None
    else:
        assert result["difference"] == bootstrap_paired(
            a, b, scale_b=threshold if kind == "ratio_at_least" else 1.0
        )
    json.dumps(result)


@pytest.mark.parametrize("kind", ["greater", "ratio_at_least", "within"])
def test_verdict_too_few_seeds(kind):
    result = verdict(kind, cell(0.9, 0.9, episodes=100), cell(0.1, 0.1, episodes=100, pattern=1), 0.1)
    assert result["verdict"] == "too few episodes" and result["difference"] is None
    assert (
        "a has 2 training seeds (< 3)" in result["reason"]
        and "b has 2 training seeds (< 3)" in result["reason"]
    )


@pytest.mark.parametrize("kind", ["greater", "ratio_at_least", "within"])
def test_verdict_too_few_episodes(kind):
    result = verdict(kind, cell(0.9, 0.9, 0.9, episodes=34), cell(0.1, 0.1, 0.1, episodes=30, pattern=1), 0.1)
    assert result["verdict"] == "too few episodes"
    assert result["reason"] == "b has 90 episodes (< 100)"
    assert (
        verdict(kind, *(cell(0.5, 0.5, episodes=10),) * 2, 0.1, min_seeds=2, min_episodes=20)["verdict"]
        != "too few episodes"
    )


def test_too_few_is_checked_before_not_defined():
    assert verdict("ratio_at_least", cell(0.5, 0.5), cell(0.0, 0.0), 2.0)["verdict"] == "too few episodes"


@pytest.mark.parametrize("kind", ["greater", "ratio_at_least", "within"])
def test_verdict_missing(kind):
    present = cell(0.5, 0.5, 0.5)
    for a, b, name in ((None, present, "a"), (present, None, "b"), (None, None, "a and b")):
        result = verdict(kind, a, b, 0.1)
        assert result["verdict"] == "missing" and result["difference"] is None
        assert result["reason"] == f"no cell {name}"
    assert verdict(kind, None, cell(0.5), 0.1)["verdict"] == "missing"  # before too few


def test_unknown_kind():
    with pytest.raises(ValueError, match="unknown kind"):
        verdict("less", cell(0.5), cell(0.5), 0.0)


SEED_SPREAD = 0.10  # between-seed spread of a method's success rate on this benchmark


def simulated_pair(rng, seeds: int, episodes: int, difference: float) -> tuple[list, list]:
    """Two paired cells: per training seed, rates p_a ~ N(0.5, SPREAD) and p_b = p_a - d_s, d_s ~
    N(difference, SPREAD); each episode a Bernoulli draw of its seed's rate (paired episodes share a uniform
    draw)."""
    a, b = [], []
    for s in range(seeds):
        p_a = np.clip(rng.normal(0.5, SEED_SPREAD), 0.05, 0.95)
        p_b = np.clip(p_a - rng.normal(difference, SEED_SPREAD), 0.05, 0.95)
        u = rng.random(episodes)
        ids = list(range(episodes))
        a.append({"seed": s, "episode_seeds": ids, "successes": (u < p_a).astype(int).tolist()})
        b.append({"seed": s, "episode_seeds": ids, "successes": (u < p_b).astype(int).tolist()})
    return a, b


def coverage(interval, seeds: int, simulations: int, episodes: int = 100, difference: float = 0.1) -> float:
    rng = np.random.default_rng(seeds)
    hits = 0
    for _ in range(simulations):
        a, b = simulated_pair(rng, seeds, episodes, difference)
        lo, hi = interval(a, b)["ci95"]
        hits += lo <= difference <= hi
    return hits / simulations


@pytest.mark.parametrize("seeds", [3, 5])
def test_the_t_interval_over_seeds_covers_the_true_difference_95_percent_of_the_time(seeds):
    # 2000 simulations: a coverage of 0.95 lands in [0.93, 0.97] with probability 0.998.
    assert 0.93 <= coverage(t_paired, seeds, 2000) <= 0.97


def test_the_two_level_bootstrap_undercovers_at_three_seeds():
    """Why claims read the t interval: at 3 seeds the percentile bootstrap's '95 %' covers far less."""
    covered = coverage(lambda a, b: bootstrap_paired(a, b, resamples=2000), 3, 300)
    assert covered < 0.90, covered


def test_t_paired_is_the_mean_of_per_seed_differences_with_students_quantile():
    a, b = cell(0.6, 0.7, 0.5), cell(0.5, 0.5, 0.5, pattern=1)
    result = t_paired(a, b)
    diffs = np.array([0.1, 0.2, 0.0])
    half = 4.302652729911275 * diffs.std(ddof=1) / np.sqrt(3)  # t_{0.975, 2}
    assert result["mean"] == pytest.approx(0.1) and result["ci95"] == pytest.approx([0.1 - half, 0.1 + half])
    with pytest.raises(ValueError, match="at least 2 training seeds"):
        t_paired(cell(0.5), cell(0.4))
