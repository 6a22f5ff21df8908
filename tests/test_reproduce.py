"""The `tiny` preset of examples/reproduce.py end to end, and its resumable layout."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPRODUCE = Path(__file__).resolve().parents[1] / "examples" / "reproduce.py"
sys.path.insert(0, str(REPRODUCE.parent))
from reproduce import PRESETS, cells_for, claim_row, claims  # noqa: E402


def reproduce(out: Path, *extra: str) -> str:
    proc = subprocess.run([sys.executable, str(REPRODUCE), "--preset", "tiny", "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    return proc.stdout


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "tiny"
    reproduce(out, "--stages", "collect,train")  # a run interrupted after training ...
    trained = {p: p.stat().st_mtime_ns for p in (out / "train").rglob("model.safetensors")}
    reproduce(out)  # ... is resumed by the full command
    return out, trained


def test_every_table_and_plot_with_valid_rates_and_claimed_counts(tiny_run):
    out, _ = tiny_run
    preset = PRESETS["tiny"]
    for name in ("tables.md", "results.json", "lifespan.png", "latency.png", "latency.md"):
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    assert len(results["cells"]) == len(cells_for(preset))
    for cell in results["cells"]:
        assert 0.0 <= cell["rate"] <= 1.0 and 0.0 <= cell["ci95"][0] <= cell["rate"] <= cell["ci95"][1] <= 1.0
        assert cell["episodes"] == preset.eval_episodes * len(preset.seeds)
        assert [s["episodes"] for s in cell["per_seed"]] == [preset.eval_episodes] * len(preset.seeds)
    tables = (out / "tables.md").read_text()
    for heading in ("Table I", "Table II", "The paper's claims", "Table III", "One-step generator", "Fig. 3"):
        assert heading in tables
    assert "| orin | open_loop | 93 | 320 | 413 | 2.4 Hz |" in tables  # the paper's Table I baseline row
    assert f"(n={preset.eval_episodes * len(preset.seeds)}; " in tables


def test_rerun_resumes_without_redoing_finished_stages(tiny_run):
    out, trained = tiny_run
    # The resumed run did not retrain the models written before the "interruption".
    assert trained and all(p.stat().st_mtime_ns == t for p, t in trained.items())
    evals = {p: p.stat().st_mtime_ns for p in (out / "eval").rglob("eval_info.json")}
    assert len(evals) == len(cells_for(PRESETS["tiny"]))
    reproduce(out)
    assert all(p.stat().st_mtime_ns == t for p, t in evals.items())
    assert all(p.stat().st_mtime_ns == t for p, t in trained.items())


def test_claims_apply_the_issue_thresholds():
    rates = {("tidal", "tidal", "easy", "non_paused", "orin"): 0.60,
             ("baseline_motion", "open_loop", "easy", "non_paused", "orin"): 0.30,
             ("baseline_motion", "replan", "easy", "non_paused", "orin"): 0.60,
             ("tidal", "tidal", "easy", "paused", "orin"): 0.80,
             ("baseline_motion", "replan", "easy", "paused", "orin"): 0.90,
             ("tidal", "tidal", "static", "paused", "orin"): 0.90,
             ("baseline_motion", "open_loop", "static", "paused", "orin"): 0.96}

    def get(recipe, schedule, tier, protocol="paused", profile="orin"):
        rate = rates.get((recipe, schedule, tier, protocol, profile))
        return None if rate is None else {"rate": rate}

    rows = {text: claim_row(text, t, o, test) for text, t, o, test in claims(get)}
    assert rows["easy, non-paused (orin): TIDAL >= 2x open-loop"].endswith("| 0.60 vs 0.30 | yes |")  # exactly 2x
    assert rows["easy, non-paused (orin): TIDAL > compute-heavy replan"].endswith("| **no** |")  # a tie is not more
    assert rows["easy, paused: TIDAL within 0.1 of replan"].endswith("| yes |")
    assert rows["static, paused: TIDAL within 0.05 of the baseline"].endswith("| 0.90 vs 0.96 | **no** |")
    heavy = "easy, non-paused (heavy): TIDAL >= 2x open-loop"
    assert rows[heavy] == f"| {heavy} | – | – |"  # a cell the run lacks is shown as missing, not judged
