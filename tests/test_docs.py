"""The documents agree with the code: README.md and docs/ tables against the dataclasses and presets they
describe, the README's timeline against the inference schedule, and every relative link resolves."""

import ast
import re
from dataclasses import MISSING, fields
from enum import Enum
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = REPO / "docs"

# Link targets that other documents will provide; empty when every link target is committed.
ALLOWED_MISSING: tuple[str, ...] = ()


def documents() -> list[Path]:
    return [README, *sorted(DOCS.rglob("*.md"))]


def without_code_blocks(text: str) -> str:
    return re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)


def field_table(path: Path) -> dict[str, str]:
    """{field: default text} from every `| field | default | meaning |` table of a document."""
    rows: dict[str, str] = {}
    in_table = False
    for line in path.read_text().splitlines():
        if line.strip() == "| field | default | meaning |":
            in_table = True
            continue
        if not in_table or line.startswith("|---"):
            continue
        if not line.startswith("|"):
            in_table = False
            continue
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        assert len(cells) == 3, f"{path.name}: a row needs exactly 3 cells (no '|' inside one): {line}"
        name, default, meaning = cells
        assert re.fullmatch(r"`\w+`", name), f"{path.name}: field cell must be one `name`: {line}"
        assert re.fullmatch(r"`[^`]+`", default), f"{path.name}: default cell must be one `value`: {line}"
        assert meaning, f"{path.name}: {name} has no meaning"
        assert name[1:-1] not in rows, f"{path.name}: {name} is documented twice"
        rows[name[1:-1]] = default[1:-1]
    return rows


def comparable(value):
    """Enum members as their values, tuples as lists, recursively; keeps the type of scalars."""
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, (list, tuple)):
        return [comparable(v) for v in value]
    if isinstance(value, dict):
        return {k: comparable(v) for k, v in value.items()}
    return value


def default_of(f):
    return f.default_factory() if f.default is MISSING else f.default


def assert_documented(doc: Path, defaults: dict) -> None:
    """The field tables of `doc` name exactly the fields in `defaults` ({name: default}), with those
    defaults."""
    documented = field_table(doc)
    assert set(documented) == set(defaults), (
        f"missing from {doc.name}: {sorted(set(defaults) - set(documented))}; "
        f"documented but not fields: {sorted(set(documented) - set(defaults))}"
    )
    for name, text in documented.items():
        value, want = comparable(ast.literal_eval(text)), comparable(defaults[name])
        assert (type(value), value) == (type(want), want), (
            f"{name}: documented {text}, dataclass default {want!r}"
        )


def test_configuration_md_lists_every_own_field_of_tidal_config_with_its_default():
    from lerobot.configs import PreTrainedConfig

    from lerobot_policy_tidal import TidalConfig

    inherited = {f.name for f in fields(PreTrainedConfig)}
    assert_documented(
        DOCS / "configuration.md",
        {f.name: default_of(f) for f in fields(TidalConfig) if f.name not in inherited},
    )


def test_env_md_lists_the_env_config_fields_with_their_defaults():
    from gym_intercept import InterceptEnvConfig
    from lerobot.envs.configs import EnvConfig

    base = {f.name: f for f in fields(EnvConfig)}
    expected = {}
    for f in fields(InterceptEnvConfig):
        if f.name not in base:
            expected[f.name] = default_of(f)
        elif f.default is not MISSING and f.default != base[f.name].default:  # a LeRobot field it overrides
            expected[f.name] = f.default
    assert_documented(DOCS / "env.md", expected)


def test_readme_timeline_is_what_the_inference_schedule_plans():
    from lerobot_policy_tidal import TidalConfig
    from lerobot_policy_tidal.inference_schedule import SCHEDULES, plan_step

    default = TidalConfig(device="cpu")
    text = README.read_text()
    assert (f"H = {default.chunk_size}, N = {default.n_action_steps}, K = {default.latency_stages}") in text
    symbols = {"M": "macro", "m": "micro", "F": "full", ".": "queued"}
    block = next(b for b in re.findall(r"```text\n(.*?)```", text, flags=re.S) if "control step" in b)
    rows = {
        words[0]: words[1:] for words in map(str.split, block.splitlines()) if words and words[0] in SCHEDULES
    }
    assert set(rows) == set(SCHEDULES)
    for schedule, cells in rows.items():
        drawn = [symbols[c] for c in cells if c != "|"]
        cfg = TidalConfig(device="cpu", inference_schedule=schedule)
        planned = [plan_step(schedule, step, **cfg.plan_kwargs).kind.value for step in range(len(drawn))]
        assert drawn == planned, schedule
    assert (
        f"({TidalConfig(device='cpu', inference_schedule='open_loop').resolved_flow_steps} Euler steps)"
        in block
    )


def test_env_md_held_steps_example_follows_the_orin_profile():
    from chunk_timing import LATENCY_PROFILES, held_pattern, parse_call_pattern

    import lerobot_policy_tidal  # noqa: F401  (registers the call patterns)

    def held(pattern):
        return held_pattern(parse_call_pattern(pattern), LATENCY_PROFILES["orin"])

    tidal, replan, open_loop = held("tidal"), held("replan"), held("open_loop")
    text = " ".join((DOCS / "env.md").read_text().split())
    assert f"`tidal` holds {', '.join(map(str, tidal[:9]))}, …" in text
    assert (
        replan[1:] == [0] * (len(replan) - 1)
        and f"`replan` holds {replan[0]} every {len(replan)} calls" in text
    )
    assert open_loop[1:] == [0] * (len(open_loop) - 1)
    assert f"`open_loop` {open_loop[0]} every {len(open_loop)}" in text


def test_reproduction_md_preset_table_matches_the_presets():
    from reproduction.presets import PRESETS

    table = {}
    for line in (DOCS / "reproduction.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| `") and len(cells) == 9:
            table[cells[0].strip("`")] = cells[1:]
    assert set(table) == set(PRESETS)
    for name, preset in PRESETS.items():
        batch = str(preset.batch_size) + (
            f" × {preset.stages_per_window}" if preset.stages_per_window > 1 else ""
        )
        batch += f", aligned {preset.aligned_batch_size}" if preset.aligned_batch_size is not None else ""
        episodes = str(preset.eval_episodes)
        episodes += f", claim cells {preset.claim_episodes}" if preset.claim_episodes is not None else ""
        episodes += f", margin cells {preset.margin_episodes}" if preset.margin_episodes is not None else ""
        want = [
            preset.episodes,
            preset.image_size,
            "video" if preset.video else "PNG",
            preset.steps,
            int(batch) if batch.isdigit() else batch,
            len(preset.seeds),
            int(episodes) if episodes.isdigit() else episodes,
            f"`{preset.learned_motion}`, `{preset.motion_input}`",
        ]
        got = [int(c) if c.isdigit() else c for c in table[name]]
        assert got == want, name


def test_readme_is_a_quickstart():
    assert len(README.read_text().splitlines()) <= 150


@pytest.mark.parametrize("doc", documents(), ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(doc):
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", without_code_blocks(doc.read_text())):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        path, _, anchor = target.partition("#")
        resolved = (doc.parent / path).resolve()
        relative = resolved.relative_to(REPO).as_posix() + ("/" if path.endswith("/") else "")
        if not resolved.exists():
            if not relative.startswith(ALLOWED_MISSING):
                broken.append(target)
            continue
        if anchor and resolved.suffix == ".md" and anchor not in heading_anchors(resolved):
            broken.append(target)
    assert not broken, f"{doc.relative_to(REPO)}: links to nothing: {broken}"


def heading_anchors(path: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces as hyphens."""
    anchors = set()
    for line in without_code_blocks(path.read_text()).splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            anchors.add(re.sub(r"\s", "-", re.sub(r"[^\w\s-]", "", title)))
    return anchors


@pytest.mark.parametrize("doc", documents(), ids=lambda p: str(p.relative_to(REPO)))
def test_documents_cite_only_the_repository(doc):
    text = doc.read_text()
    for gone in ("examples/reproduce.py", "examples/pilot_easy.sh", "findings.md", "--env.schedule"):
        assert gone not in text, f"{doc.relative_to(REPO)} mentions {gone}"
    assert not re.search(r"\bissue #\d+", text, flags=re.I), f"{doc.relative_to(REPO)} cites an issue number"
