"""Hub side of TIDAL checkpoints: the model card pushed by `lerobot-train --policy.push_to_hub=true`.

LeRobot's `publish_trained_model` renders the card with `lerobot.common.train_utils.generate_model_card`,
which the plugin routes here for a TIDAL config (cli_hooks): the card names the policy, the schedule, H/N/K,
the intent backbone and the dataset. It is validated against the configured Hub (`HF_ENDPOINT`), not a fixed
host.
"""

from __future__ import annotations

from huggingface_hub import ModelCard, ModelCardData, constants
from huggingface_hub.errors import HfHubHTTPError
from huggingface_hub.utils import get_session, hf_raise_for_status

from lerobot_policy_tidal.configuration_tidal import Backbone
from lerobot_policy_tidal.repo_ids import is_hub_repo_id

TIDAL_CARD_TEMPLATE = """\
---
{{ card_data }}
---

# TIDAL policy{% if repo_id %}: `{{ repo_id }}`{% endif %}

**TIDAL** (Temporally Interleaved Diffusion and Action Loop) trained with [LeRobot](https://github.com/huggingface/lerobot)
through the `lerobot_policy_tidal` plugin. A low-frequency macro loop caches the intent tokens of a
vision(-language) backbone; a high-frequency micro loop regenerates the action chunk from the latest state
with {{ flow_steps }} flow-matching Euler step(s) under that cached intent, and executes only its first
N = {{ N }} actions.

## Schedule

| Setting | Value |
| --- | --- |
| Policy type | `tidal` |
| Inference schedule | `{{ schedule }}` |
| H: actions per chunk (`chunk_size`) | {{ H }} |
| N: actions executed per micro step (`n_action_steps`) | {{ N }} |
| K: micro steps under one intent in training (`latency_stages`) | {{ K }} |
| Intent refresh | every {{ refresh }} control steps |
| Euler steps per chunk | {{ flow_steps }} |
| Training alignment | `{{ alignment }}` |
| Motion cue (`motion_source`) | `{{ motion_source }}` |

## Intent backbone

{{ backbone_text }}

## Training dataset

{% if dataset %}- **Repository:** `{{ dataset.repo_id }}`
- **Episodes / frames:** {{ dataset.episodes }} / {{ dataset.frames }} at {{ dataset.fps }} FPS
{% if dataset.tasks %}- **Task(s):** {{ dataset.tasks }}
{% endif %}{% else %}- **Repository:** `{{ dataset_repo_id }}`
{% endif %}
## Inputs and outputs

| Feature | Type | Shape |
| --- | --- | --- |
{% for row in features %}| `{{ row[0] }}` | {{ row[1] }} | `{{ row[2] }}` |
{% endfor %}
{% if training %}## Training

| Setting | Value |
| --- | --- |
| Steps | {{ training.steps }} |
| Batch size (per process) | {{ training.batch_size }} |
| Optimizer / learning rate | {{ training.optimizer }} / {{ training.lr }} |
| Seed | {{ training.seed }} |
| LeRobot version | {{ training.lerobot_version }} |
{% endif %}
## Use

`tidal` is a plugin policy type: install the `lerobot_policy_tidal`
package{% if hf_backbone %} with its `hf` extra (for the `transformers` backbone){% endif %}
so that lerobot finds it, then

```bash
lerobot-eval --policy.path={{ repo_id or "<hf_user>/<repo>" }} --env.type=intercept --env.task=static \\
  --eval.n_episodes=10 --eval.batch_size=1
```

```python
import lerobot_policy_tidal  # registers the `tidal` type
from lerobot_policy_tidal import TidalPolicy

policy = TidalPolicy.from_pretrained("{{ repo_id or "<hf_user>/<repo>" }}")
```

The pre/post-processors (normalization statistics) are in `policy_preprocessor*.json/.safetensors` and
`policy_postprocessor*` beside the weights; `lerobot-eval` loads them from the same repo.
"""


def _backbone_text(config) -> str:
    if config.backbone == Backbone.TRANSFORMERS:
        mode = (
            "fine-tuned with the policy"
            if config.backbone_trainable
            else "frozen (only the projection trains)"
        )
        where = (
            f"[`{config.backbone_path}`](https://huggingface.co/{config.backbone_path})"
            if is_hub_repo_id(config.backbone_path)
            else f"`{config.backbone_path}` (a local directory at training time)"
        )
        return (
            f"Hugging Face `transformers` model {where}, {mode}; intent tokens are its last hidden states, "
            f"projected to `dim_model={config.dim_model}`. Its weights are part of this repo's "
            "`model.safetensors`, "
            "its config, tokenizer and image processor files are in `backbone/`: loading needs nothing else."
        )
    return (
        f"`conv_transformer`, trained from scratch: conv stem + {config.backbone_layers}-layer transformer, "
        f"width {config.backbone_dim}, byte-level task tokens (up to {config.max_task_tokens})."
    )


def _dataset_context(dataset_meta) -> dict | None:
    if dataset_meta is None:
        return None
    tasks = [str(t) for t in dataset_meta.tasks.index] if dataset_meta.tasks is not None else []
    return {
        "repo_id": dataset_meta.repo_id,
        "episodes": dataset_meta.total_episodes,
        "frames": dataset_meta.total_frames,
        "fps": dataset_meta.fps,
        "tasks": ", ".join(f'"{t}"' for t in tasks[:10]) + (" ..." if len(tasks) > 10 else ""),
    }


def _training_context(cfg) -> dict | None:
    if cfg is None:
        return None
    from lerobot.__version__ import __version__

    optimizer = getattr(cfg, "optimizer", None)
    return {
        "steps": cfg.steps,
        "batch_size": cfg.batch_size,
        "seed": cfg.seed,
        "optimizer": getattr(optimizer, "type", None),
        "lr": getattr(optimizer, "lr", None),
        "lerobot_version": __version__,
    }


def make_model_card(
    config,
    dataset_repo_id: str,
    license: str | None = None,
    tags: list[str] | None = None,
    cfg=None,
    dataset_meta=None,
) -> ModelCard:
    """The TIDAL model card (not yet validated; see `validate_model_card`)."""
    hf_backbone = config.backbone == Backbone.TRANSFORMERS
    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []) | {"robotics", "lerobot", "tidal"}),
        model_name="tidal",
        datasets=dataset_repo_id,
        base_model=config.backbone_path if hf_backbone and is_hub_repo_id(config.backbone_path) else None,
    )
    features = [
        (name, feature.type.value, tuple(feature.shape))
        for name, feature in {**config.input_features, **config.output_features}.items()
    ]
    return ModelCard.from_template(
        card_data,
        template_str=TIDAL_CARD_TEMPLATE,
        repo_id=getattr(config, "repo_id", None),
        schedule=config.inference_schedule,
        H=config.chunk_size,
        N=config.n_action_steps,
        K=config.latency_stages,
        refresh=config.resolved_refresh_steps,
        flow_steps=config.resolved_flow_steps,
        alignment=config.training_alignment,
        motion_source=config.motion_source,
        backbone_text=_backbone_text(config),
        hf_backbone=hf_backbone,
        dataset=_dataset_context(dataset_meta),
        dataset_repo_id=dataset_repo_id,
        features=features,
        training=_training_context(cfg),
    )


def validate_model_card(card: ModelCard, repo_type: str = "model") -> None:
    """`ModelCard.validate()`, but against `HF_ENDPOINT`.

    huggingface_hub 1.33 posts to a hard-coded https://huggingface.co/api/validate-yaml even when HF_ENDPOINT
    names another Hub (a mirror, an enterprise Hub, a local stand-in); with the default endpoint the two
    agree.
    """
    url = f"{constants.ENDPOINT}/api/validate-yaml"
    response = get_session().post(
        url, json={"repoType": repo_type, "content": str(card)}, headers={"Accept": "text/plain"}
    )
    try:
        hf_raise_for_status(response)
    except HfHubHTTPError as err:
        if response.status_code == 400:
            raise ValueError(
                f"the Hub at {constants.ENDPOINT} rejected the model card: {response.text}"
            ) from err
        raise


def generate_model_card(model_cfg, cfg=None, dataset_meta=None) -> ModelCard:
    """The validated card of a TIDAL config, with the signature of LeRobot's `generate_model_card`: the
    dataset from the training config, the license and tags from the policy config."""
    dataset_repo_id = cfg.dataset.repo_id if cfg is not None and cfg.dataset is not None else None
    card = make_model_card(
        model_cfg, dataset_repo_id, model_cfg.license, model_cfg.tags, cfg=cfg, dataset_meta=dataset_meta
    )
    validate_model_card(card)
    return card
