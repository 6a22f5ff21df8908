"""The TIDAL model card, parsed offline by huggingface_hub's own card parser (no Hub, no network).

`generate_model_card` validates against HF_ENDPOINT over HTTP; here that call is replaced by a recorder, and
the card's YAML block is read back with `ModelCard`, `ModelCardData` and `metadata_load` as the Hub's client
reads it.
"""

import pytest
from huggingface_hub import ModelCard, ModelCardData, metadata_load
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

from lerobot_policy_tidal import TidalConfig, hub

FEATURES = {
    "input_features": {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    },
    "output_features": {"action": PolicyFeature(FeatureType.ACTION, (2,))},
}
SMALL = dict(
    dim_model=32,
    n_heads=2,
    n_head_layers=1,
    dim_feedforward=64,
    backbone_dim=32,
    backbone_layers=1,
    backbone_heads=2,
)


def parse(card: ModelCard) -> dict:
    """The metadata as huggingface_hub loads a README.md: YAML block at the top, strict ModelCardData."""
    content = str(card)
    assert content.startswith("---\n")
    parsed = ModelCard(content, ignore_metadata_errors=False)
    assert isinstance(parsed.data, ModelCardData)
    return parsed.data.to_dict()


@pytest.fixture
def recorded_validation(monkeypatch):
    cards = []
    monkeypatch.setattr(hub, "validate_model_card", cards.append)
    return cards


def test_policy_card_metadata_holds_the_fields_lerobot_push_gives(
    recorded_validation, synthetic_dataset, tmp_path
):
    cfg = TidalConfig(
        device="cpu",
        repo_id="alice/tidal-point",
        license="mit",
        tags=["intercept", "lerobot"],
        **FEATURES,
        **SMALL,
    )
    train = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/synthetic"),
        policy=cfg,
        steps=1234,
        batch_size=8,
        seed=7,
        optimizer=cfg.get_optimizer_preset(),
    )
    meta = LeRobotDatasetMetadata("local/synthetic", root=synthetic_dataset)
    # What LeRobot's publish_trained_model renders the card with, routed to TIDAL's card by the plugin.
    from lerobot.common import train_utils

    card = train_utils.generate_model_card(cfg, cfg=train, dataset_meta=meta)
    assert recorded_validation == [card]  # validated once, the card that is returned

    assert parse(card) == {
        "datasets": "local/synthetic",
        "library_name": "lerobot",
        "license": "mit",
        "model_name": "tidal",
        "pipeline_tag": "robotics",
        "tags": ["intercept", "lerobot", "robotics", "tidal"],
    }
    card.save(tmp_path / "README.md")
    assert metadata_load(tmp_path / "README.md") == parse(card)
    assert str(card).count("\n---\n") == 1  # one metadata block, the one at the top
    text = ModelCard.load(tmp_path / "README.md").text
    assert "# TIDAL policy: `alice/tidal-point`" in text
    assert "- **Episodes / frames:** 4 / 160 at 50 FPS" in text and '"follow the point"' in text
    assert (
        "| Steps | 1234 |" in text and "| Batch size (per process) | 8 |" in text and "| Seed | 7 |" in text
    )
    assert "| Optimizer / learning rate | adamw / 0.0003 |" in text
    assert "| `observation.state` | STATE | `(2,)` |" in text and "| `action` | ACTION | `(2,)` |" in text


def test_card_defaults_license_and_tags_and_names_no_base_model_for_the_scratch_backbone():
    cfg = TidalConfig(device="cpu", **FEATURES)
    data = parse(hub.make_model_card(cfg, "alice/intercept_easy"))
    assert data["license"] == "apache-2.0" and data["tags"] == ["lerobot", "robotics", "tidal"]
    assert data["datasets"] == "alice/intercept_easy" and "base_model" not in data


@pytest.mark.parametrize(
    ("backbone_path", "base_model"),
    [
        (
            "HuggingFaceTB/SmolVLM2-256M-Video-Instruct",
            "HuggingFaceTB/SmolVLM2-256M-Video-Instruct",
        ),  # a Hub repo id
        ("/data/models/smolvlm", None),  # a local directory is no base model a reader can follow
        ("./smolvlm", None),
    ],
)
def test_transformers_backbone_from_the_hub_is_the_base_model(backbone_path, base_model):
    cfg = TidalConfig(device="cpu", backbone="transformers", backbone_path=backbone_path, **FEATURES)
    data = parse(hub.make_model_card(cfg, "alice/intercept_easy", tags=["vlm"]))
    assert data.get("base_model") == base_model
    assert data["tags"] == ["lerobot", "robotics", "tidal", "vlm"] and data["library_name"] == "lerobot"


def test_metadata_parser_catches_a_broken_block():
    # The parser used above is strict: a card whose YAML block is no mapping is refused, not read as empty.
    with pytest.raises(ValueError, match="metadata block should be a dict"):
        ModelCard("---\n- robotics\n---\n# card")
