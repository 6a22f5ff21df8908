"""`make demo`'s console: its own stage lines, one progress bar and time per stage, each stage's output in the
log file it names, the table last; a failing stage shows its log's last lines and the log's path. Run on a
tiny budget (2 episodes, 4 steps, 2 episodes a row): what is checked is the output, not what the model
learns."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

DEMO = Path(__file__).resolve().parents[1] / "examples" / "demo.py"


def demo(out: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(DEMO), "--out", str(out), *args], capture_output=True, text=True, timeout=900
    )


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return out, demo(out, "--episodes", "2", "--steps", "4", "--eval-episodes", "2", "--num-workers", "0")


def test_the_console_shows_the_demos_stages_and_the_table_last(tiny_run):
    out, proc = tiny_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    stages = [line for line in lines if line.startswith("[")]
    assert [line[:5] for line in stages] == [f"[{k}/4]" for k in range(1, 5)]
    assert all(f"(log: {out / 'logs'}/" in line for line in stages)
    assert sum("done in" in line for line in lines) == 4
    assert len(lines) < 25 and not any("INFO" in line or "{'" in line for line in lines)  # no LeRobot dump
    table = lines[-7:-2]
    assert table[:2] == ["| schedule | success | episodes |", "|---|---|---|"]
    assert [line.split(" | ")[0] for line in table[2:]] == [
        "| TIDAL",
        "| open-loop",
        "| **TIDAL − open-loop**",
    ]
    assert table[-1].endswith(" | 2 paired |")
    assert lines[-1].startswith(f"{out / 'tidal_vs_open_loop.gif'}: episode seed 1000, TIDAL ")
    assert any(line.startswith(f"logs: {out / 'logs'}") for line in lines)


def test_each_stage_writes_its_own_log(tiny_run):
    out, _ = tiny_run
    logs = {p.name: p.read_text() for p in (out / "logs").iterdir()}
    assert set(logs) == {
        "collect.log",
        "train.log",
        "eval_tidal_non_paused.log",
        "eval_open_loop_non_paused.log",
    }
    assert "collect easy" in logs["collect.log"]
    assert "Training" in logs["train.log"] and "End of training" in logs["train.log"]
    assert all("End of eval" in text for name, text in logs.items() if name.startswith("eval_"))


def test_a_failing_stage_names_its_log_and_shows_its_end(tmp_path):
    proc = demo(tmp_path, "--episodes", "0")
    assert proc.returncode == 1
    log = tmp_path / "logs" / "collect.log"
    assert proc.stderr.strip().splitlines()[-1] == (
        "[1/4] collect 0 `easy` oracle episodes failed (exit "
        f"{proc.stderr.split('(exit ')[1].split(')')[0]}); "
        f"its whole output is in {log}"
    )
    assert log.read_text().strip().splitlines()[-1] in proc.stderr  # the log's end is on the console


def test_the_picture_plays_both_rows_in_simulated_time(tiny_run):
    """Each call's frame stays up for the control steps the world ran while it computed (the env's held-step
    log): the GIF lasts as long as the longer of the two episodes in simulated time, at real speed."""
    from PIL import Image

    out, _ = tiny_run
    report = json.loads((out / "demo.json").read_text())
    picture = report["picture"]
    steps, held_steps = [], []
    for schedule in ("tidal", "open_loop"):
        log = (out / f"eval_{schedule}_non_paused" / "held.jsonl").read_text().splitlines()
        (held,) = [
            json.loads(line)["held"] for line in log if json.loads(line)["seed"] == picture["episode_seed"]
        ]
        steps.append(1 + sum(h + 1 for h in held))
        held_steps.append(sum(held))
    assert min(held_steps) > 0  # the arm held while calls computed: a frame a call would run fast
    assert picture["control_steps"] == max(steps)
    with Image.open(out / picture["path"]) as gif:
        assert gif.size == (2 * 4 * 32 + 4, 4 * 32 + 14)
        total = 0
        for k in range(gif.n_frames):
            gif.seek(k)
            total += gif.info["duration"]
    assert total == 40 * math.ceil(max(steps) / 2) + 1000  # 20 ms a control step, every second one drawn
