import pytest

from lerobot_policy_tidal import TidalConfig


def test_window_derived_from_h_n_k():
    cfg = TidalConfig(device="cpu")
    assert (cfg.chunk_size, cfg.n_action_steps, cfg.latency_stages) == (16, 4, 4)
    assert cfg.window_size == 16 + 3 * 4 == 28
    assert cfg.observation_delta_indices == [0, 4, 8, 12]
    assert cfg.action_delta_indices == list(range(28))
    cfg = TidalConfig(device="cpu", chunk_size=8, n_action_steps=2, latency_stages=3)
    assert cfg.window_size == 12 and cfg.observation_delta_indices == [0, 2, 4]


def test_aligned_mode_uses_one_stage():
    cfg = TidalConfig(device="cpu", training_alignment="aligned")
    assert cfg.sampled_stages == 1 and cfg.window_size == 16 and cfg.observation_offsets == [0]
    assert cfg.observation_delta_indices is None  # a one-frame window is requested as no window
    assert TidalConfig(
        device="cpu", training_alignment="aligned", motion_source="predicted"
    ).observation_delta_indices == [-4, 0]


def test_schedule_dependent_defaults():
    assert TidalConfig(device="cpu").resolved_flow_steps == 1
    assert TidalConfig(device="cpu", inference_schedule="replan").resolved_flow_steps == 4
    assert TidalConfig(device="cpu", inference_schedule="open_loop").resolved_flow_steps == 4
    assert (
        TidalConfig(device="cpu", inference_schedule="open_loop", num_flow_steps=2).resolved_flow_steps == 2
    )
    assert TidalConfig(device="cpu").resolved_refresh_steps == 16
    assert TidalConfig(device="cpu", intent_refresh_steps=48).resolved_refresh_steps == 48


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"n_action_steps": 20}, "TidalConfig.n_action_steps (20) must not exceed chunk_size (16)"),
        ({"n_action_steps": 0}, "TidalConfig.n_action_steps must be >= 1, got 0"),
        ({"latency_stages": 0}, "TidalConfig.latency_stages must be >= 1, got 0"),
        ({"chunk_size": 0}, "TidalConfig.chunk_size must be >= 1"),
        (
            {"stages_per_window": 5},
            "TidalConfig.stages_per_window (5) must be between 1 and the stages a window holds (4",
        ),
        (
            {"stages_per_window": 2, "training_alignment": "aligned"},
            "TidalConfig.stages_per_window (2) must be between 1 and the stages a window holds (1",
        ),
        (
            {"inference_schedule": "fast"},
            "TidalConfig.inference_schedule must be one of ['tidal', 'open_loop', 'replan'], got 'fast'",
        ),
        (
            {"intent_refresh_steps": 18},
            "TidalConfig.intent_refresh_steps (18) must be a positive multiple of n_action_steps (4)",
        ),
        ({"intent_refresh_steps": 0}, "TidalConfig.intent_refresh_steps (0) must be a positive multiple"),
        (
            {"training_alignment": "late"},
            "TidalConfig.training_alignment must be one of ['misaligned', 'aligned']",
        ),
        (
            {"flow_time_sampling": "logit"},
            "TidalConfig.flow_time_sampling must be one of ['beta', 'uniform']",
        ),
        ({"flow_beta_alpha": 0.0}, "TidalConfig.flow_beta_alpha/flow_beta_beta Beta parameters must be > 0"),
        ({"num_flow_steps": 0}, "TidalConfig.num_flow_steps must be >= 1, got 0"),
        (
            {"horizon_prefix_weight": -1.5},
            "TidalConfig.horizon_prefix_weight is a loss weight and must be a finite number >= 0, got -1.5",
        ),
        (
            {"horizon_tail_weight": float("nan")},
            "TidalConfig.horizon_tail_weight is a loss weight and must be a finite number >= 0, got nan",
        ),
        (
            {"deployment_latency": "full=abc"},
            "Bad TidalConfig.deployment_latency='full=abc' (missing ['macro', 'micro', 'queued'])",
        ),
        ({"deployment_latency": "full=abc,macro=1,micro=1,queued=0"}, "(full=abc is not a number of ms)"),
        ({"backbone": "resnet"}, "TidalConfig.backbone must be one of"),
        (
            {"dim_model": 130},
            "TidalConfig.dim_model (130) must be divisible by its number of attention heads (4)",
        ),
        ({"motion_source": "optical_flow"}, "TidalConfig.motion_source must be one of"),
        (
            {"backbone": "transformers"},
            "TidalConfig.backbone_path must name a local directory or Hub repo id",
        ),
        (
            {"rtc_training_max_delay": 16},
            "TidalConfig.rtc_training_max_delay is the longest clean action prefix a "
            "training chunk starts with and must be in [0, chunk_size) = [0, 16), got 16",
        ),
        ({"rtc_training_max_delay": -1}, "[0, 16), got -1 (0: off)"),
    ],
)
def test_validation_names_field_and_fix(kwargs, message):
    with pytest.raises(ValueError) as err:
        TidalConfig(device="cpu", **kwargs)
    assert message in str(err.value)


def test_choice_fields_are_enums_that_write_their_values(tmp_path):
    """A choice given as a string (Python, a command line, an older config.json) is its enum member inside,
    and config.json holds the plain value, so checkpoints written before the enums existed load unchanged."""
    import json
    from pathlib import Path

    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_policy_tidal.configuration_tidal import CHOICE_FIELDS, MotionSource

    cfg = TidalConfig(device="cpu", motion_source="privileged", inference_schedule="replan")
    for name, kind in CHOICE_FIELDS.items():
        assert type(getattr(cfg, name)) is kind, name
    assert cfg.motion_source == MotionSource.PRIVILEGED and f"{cfg.inference_schedule}" == "replan"

    with draccus.config_type("json"), (tmp_path / "config.json").open("w") as f:
        draccus.dump(cfg, f)
    written = json.loads((tmp_path / "config.json").read_text())
    assert (written["motion_source"], written["inference_schedule"]) == ("privileged", "replan")

    older = Path(__file__).parent / "fixtures" / "replay" / "checkpoint"  # saved when the fields were strings
    loaded = PreTrainedConfig.from_pretrained(older)
    assert json.loads((older / "config.json").read_text())["inference_schedule"] == "tidal"
    for name, kind in CHOICE_FIELDS.items():
        assert type(getattr(loaded, name)) is kind, name
