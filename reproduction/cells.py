"""The evaluated configurations ("cells"): a trained recipe run with a schedule on a tier under a protocol."""

from dataclasses import dataclass

from reproduction.presets import RECIPES, Preset

# intent_refresh_steps' default, TidalConfig.chunk_size (H): one backbone call per chunk. Written out so that
# the tables import without LeRobot (~10 s here); tests/test_reproduce.py checks it against the config.
NATIVE_REFRESH = 16

# Table II's paper rows: (row, recipe, schedule). Every model takes the preset's learned motion cue, so the
# rows differ by schedule and training recipe only.
MAIN_ROWS = (
    ("Open-loop baseline", "baseline_motion", "open_loop"),
    ("Compute-heavy replan", "baseline_motion", "replan"),
    ("TIDAL", "tidal", "tidal"),
)
CUE_ROWS = (
    ("TIDAL, φ_motion embedding (the paper's cue)", "tidal_embedding"),
    ("TIDAL, privileged cue (upper bound)", "tidal_privileged"),
)
# The models a robot can run through lerobot-rollout (no contact gate), which the deployment measurement uses:
# (row, recipe, schedule, the same recipe with the gate).
DEPLOYABLE_ROWS = (
    ("Open-loop baseline", "baseline_motion_nocontact", "open_loop", "baseline_motion"),
    ("Compute-heavy replan", "baseline_motion_nocontact", "replan", "baseline_motion"),
    ("TIDAL", "tidal_nocontact", "tidal", "tidal"),
)
MOVING_TIERS = ("easy", "hard")
# The paused claims with a margin, "a within `margin` of b": (text, tier, a's (recipe, schedule), b's,
# margin). Telling two rates apart by less than a margin needs a narrower interval than an ordering does, so
# the cells these claims pair run `Preset.margin_episodes` episodes per training seed.
MARGIN_CLAIMS = (
    ("TIDAL within 0.1 of replan", "easy", ("tidal", "tidal"), MAIN_ROWS[1][1:], 0.1),
    ("TIDAL within 0.05 of the open-loop baseline", "static", ("tidal", "tidal"), MAIN_ROWS[0][1:], 0.05),
    (
        "learned cue within 0.1 of the privileged cue (TIDAL)",
        "easy",
        ("tidal", "tidal"),
        (CUE_ROWS[1][1], "tidal"),
        0.1,
    ),
)


@dataclass(frozen=True)
class Cell:
    table: str
    row: str
    recipe: str
    schedule: str
    tier: str
    protocol: str = "paused"
    profile: str = "orin"
    source: str = "declared"  # declared | measured | replay
    refresh: int = NATIVE_REFRESH
    flow_steps: int | None = None
    skip: bool = False  # skip_elapsed_actions at the cell's declared profile
    first_seed_only: bool = False

    @property
    def name(self) -> str:
        parts = [self.recipe, self.schedule, self.tier, self.protocol]
        if self.protocol == "non_paused":
            parts += [self.source, self.profile]
        if self.skip:
            parts.append("skip")
        if self.refresh != NATIVE_REFRESH:
            parts.append(f"refresh{self.refresh}")
        if self.flow_steps is not None:
            parts.append(f"euler{self.flow_steps}")
        return "-".join(parts)

    def episodes(self, preset: Preset) -> int:
        """Episodes per training seed: `preset.margin_episodes` in a cell that a margin claim pairs,
        `preset.claim_episodes` in a non-paused Table II cell (which the paper's ordering claims read)."""
        plain_paused = (
            self.protocol == "paused" and self.refresh == NATIVE_REFRESH and self.flow_steps is None
        )
        paired = any(
            self.tier == tier and (self.recipe, self.schedule) in (a, b) for _, tier, a, b, _ in MARGIN_CLAIMS
        )
        if plain_paused and paired and preset.margin_episodes is not None:
            return preset.margin_episodes
        if self.table == "main" and self.protocol == "non_paused" and preset.claim_episodes is not None:
            return preset.claim_episodes
        return preset.eval_episodes

    def seeds(self, preset: Preset) -> tuple[int, ...]:
        seeds = preset.seeds_of(self.recipe)
        return seeds[:1] if self.first_seed_only else seeds


def cells_for(preset: Preset) -> list[Cell]:
    """Every cell of the report whose recipe the preset trains, the most important first (evaluation runs
    them in this order)."""
    return [cell for cell in _all_cells(preset) if cell.recipe in preset.recipes]


def _all_cells(preset: Preset) -> list[Cell]:
    cells = []
    for row, recipe, schedule in MAIN_ROWS:
        cells += [Cell("main", row, recipe, schedule, tier) for tier in preset.tiers]
        cells += [
            Cell("main", row, recipe, schedule, tier, "non_paused", profile)
            for profile in preset.profiles
            for tier in MOVING_TIERS
        ]
    # A measured cell and the same cell replayed from its held-step log (run in this order, in one worker).
    for source in ("measured", "replay"):
        cells.append(
            Cell(
                "measured",
                "TIDAL",
                "tidal",
                "tidal",
                "easy",
                "non_paused",
                preset.profiles[0],
                source,
                first_seed_only=True,
            )
        )
    for row, recipe, schedule in MAIN_ROWS:
        cells += [
            Cell(
                "compensation",
                f"{row} + skip",
                recipe,
                schedule,
                tier,
                "non_paused",
                profile,
                skip=True,
                first_seed_only=preset.extras_first_seed,
            )
            for profile in preset.profiles
            for tier in MOVING_TIERS
        ]
    for profile in preset.profiles:
        recipe = f"tidal_matched_{profile}"
        if recipe in RECIPES:
            for skip in (False, True):
                row = "TIDAL, latency-matched training" + (" + skip" if skip else "")
                cells += [
                    Cell("compensation", row, recipe, "tidal", tier, "non_paused", profile, skip=skip)
                    for tier in MOVING_TIERS
                ]
    for row, recipe in CUE_ROWS:
        cells += [Cell("cue", row, recipe, "tidal", tier) for tier in MOVING_TIERS]
        cells += [
            Cell("cue", row, recipe, "tidal", tier, "non_paused", preset.profiles[0]) for tier in MOVING_TIERS
        ]
    for row, recipe, schedule, _ in DEPLOYABLE_ROWS:
        cells += [
            Cell("deployable", row, recipe, schedule, "easy"),
            Cell("deployable", row, recipe, schedule, "easy", "non_paused", preset.profiles[0]),
        ]
    cells.append(Cell("ablation", "Baseline", "baseline", "open_loop", "easy"))
    cells.append(Cell("ablation", "w/o motion", "tidal_nomotion", "tidal", "easy"))
    for refresh in preset.lifespan:
        if refresh != NATIVE_REFRESH:
            cells.append(
                Cell(
                    "lifespan",
                    "TIDAL",
                    "tidal",
                    "tidal",
                    "easy",
                    refresh=refresh,
                    first_seed_only=preset.extras_first_seed,
                )
            )
            cells.append(
                Cell(
                    "lifespan",
                    "TIDAL",
                    "tidal",
                    "tidal",
                    "easy",
                    "non_paused",
                    preset.profiles[0],
                    refresh=refresh,
                    first_seed_only=preset.extras_first_seed,
                )
            )
    for tier in preset.tiers:
        cells.append(
            Cell("onestep", "TIDAL model", "tidal", "tidal", tier, flow_steps=4, first_seed_only=True)
        )
        cells.append(
            Cell(
                "onestep",
                "Base + Motion model",
                "baseline_motion",
                "open_loop",
                tier,
                flow_steps=1,
                first_seed_only=True,
            )
        )
    return cells
