"""Intent backbone on a Hugging Face `transformers` model (`--policy.backbone=transformers`, extra `hf`).

Loads a vision encoder (SigLIP/ViT/DINOv2), a dual encoder (SigLIP/CLIP) or a vision-language model (SmolVLM/
Idefics3, LLaVA, PaliGemma; all tested as tiny random models) from `backbone_path`; intent tokens = last
hidden states, which TidalPolicy's `intent_proj` projects to `dim_model`.
"""

from __future__ import annotations

import inspect
import logging
import os

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot_policy_tidal.backbone_base import ASSETS_DIR, BackboneCheckpoint, IntentBackbone
from lerobot_policy_tidal.repo_ids import is_hub_repo_id

logger = logging.getLogger(__name__)

# Used when the checkpoint ships no image processor config: the SigLIP/Idefics3 convention.
DEFAULT_IMAGE_MEAN = (0.5, 0.5, 0.5)
DEFAULT_IMAGE_STD = (0.5, 0.5, 0.5)


def _checkpoint_assets(checkpoint: BackboneCheckpoint) -> str | None:
    """The `backbone/` folder of the checkpoint being loaded (downloaded for a repo id), or None without
    one."""
    if os.path.isdir(checkpoint.source):
        folder = os.path.join(checkpoint.source, ASSETS_DIR)
        return folder if os.path.isfile(os.path.join(folder, "config.json")) else None
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    try:
        root = snapshot_download(
            checkpoint.source, revision=checkpoint.revision, allow_patterns=[f"{ASSETS_DIR}/*"]
        )
    except (HfHubHTTPError, LocalEntryNotFoundError, OSError, ValueError) as err:
        logger.warning("could not fetch %s/%s/ (%s); using backbone_path", checkpoint.source, ASSETS_DIR, err)
        return None
    folder = os.path.join(root, ASSETS_DIR)
    return folder if os.path.isfile(os.path.join(folder, "config.json")) else None


def _import_transformers():
    try:
        import transformers
    except ImportError as err:  # the extra is optional: the default backbone needs nothing of it
        raise ImportError(
            "TidalConfig.backbone='transformers' needs the `transformers` package: "
            "pip install 'lerobot_policy_tidal[hf]'"
        ) from err
    return transformers


def _has_file(path: str, filename: str) -> bool:
    """Whether `filename` exists in a local dir, or in a Hub repo (cache only when HF_HUB_OFFLINE=1)."""
    if os.path.isdir(path):
        return os.path.isfile(os.path.join(path, filename))
    from transformers.utils import cached_file

    try:
        return (
            cached_file(
                path,
                filename,
                _raise_exceptions_for_missing_entries=False,
                _raise_exceptions_for_connection_errors=False,
            )
            is not None
        )
    except OSError:
        return False


def _image_size(vision_config) -> tuple[int, int] | None:
    size = getattr(vision_config, "image_size", None)
    if size is None:
        return None
    if isinstance(size, int):
        return (size, size)
    return (int(size[0]), int(size[1]))


def _hidden_size(config) -> int | None:
    if getattr(config, "hidden_size", None):
        return int(config.hidden_size)
    sizes = getattr(config, "hidden_sizes", None)  # ConvNeXt/ResNet-style vision configs
    return int(sizes[-1]) if sizes else None


def _as_tokens(hidden: Tensor) -> Tensor:
    """(B, T, D) stays; a conv feature map (B, D, h, w) becomes (B, h*w, D)."""
    if hidden.ndim == 4:
        return hidden.flatten(2).transpose(1, 2)
    if hidden.ndim != 3:
        raise ValueError(f"expected hidden states of rank 3 or 4, got shape {tuple(hidden.shape)}")
    return hidden


class TransformersBackbone(IntentBackbone):
    """Images (+ task text when the model has a text side and a tokenizer is saved) -> last hidden states.

    kind `vision`: encoder(pixels).last_hidden_state; text is ignored.
    kind `dual`:   [vision_model(pixels); text_proj(text_model(tokens))], both per token.
    kind `vlm`:    language_model(inputs_embeds=[get_image_features(pixels) per camera; embed(tokens)]),
                   the image-prefix fusion of SmolVLA; no image placeholder tokens are needed.
    Frozen (`backbone_trainable=False`): no gradients, eval mode kept under `.train()`, forward under no_grad.
    The camera embedding (and `text_proj` for dual encoders) always trains.
    `checkpoint` (a TIDAL checkpoint being loaded, whose model.safetensors holds these weights): the model is
    built from its config alone, with config/tokenizer/processor from `<checkpoint>/backbone/` if present.
    """

    def __init__(self, config, num_cameras: int, checkpoint: BackboneCheckpoint | None = None):
        super().__init__()
        transformers = _import_transformers()
        self.path = str(config.backbone_path)
        self.trainable = bool(config.backbone_trainable)
        self.max_text_tokens = int(config.max_task_tokens)
        assets = _checkpoint_assets(checkpoint) if checkpoint is not None else None
        # Where config/tokenizer/processor files are read: the checkpoint's own copy when it has one.
        self.source = assets or self.path
        if assets is None and not os.path.isdir(self.path) and not is_hub_repo_id(self.path):
            raise ValueError(
                f"TidalConfig.backbone_path={self.path!r} is not an existing directory. Save the model there "
                "with "
                "`save_pretrained` (config.json + weights), or pass a Hub repo id such as 'org/name'."
            )

        try:
            hf_config = transformers.AutoConfig.from_pretrained(self.source)
            if checkpoint is not None:  # the weights are in the checkpoint's model.safetensors
                model = transformers.AutoModel.from_config(hf_config, dtype=torch.float32)
            else:
                # float32 like the rest of the policy (real checkpoints are often stored in bf16).
                model = transformers.AutoModel.from_pretrained(self.path, dtype=torch.float32)
        except (OSError, ValueError, KeyError) as err:
            where = "local directory" if os.path.isdir(self.source) else "Hub repo id (or cached repo)"
            if self.source != self.path:
                where += f"; files read from the checkpoint's {self.source}"
            raise ValueError(
                f"TidalConfig.backbone_path={self.path!r} ({where}) has no loadable transformers "
                f"model: {type(err).__name__}: {str(err).rstrip('.')}. Point it to a directory written by "
                "`save_pretrained` (config.json + weights) or to a Hub repo id reachable from here "
                "(HF_HUB_OFFLINE=1 only sees repos already in the cache)."
            ) from err
        self.model = model
        self.kind = self._detect_kind(model)
        self.model_type = getattr(hf_config, "model_type", type(model).__name__)

        vision_config = getattr(hf_config, "vision_config", None) or hf_config
        self.image_size = _image_size(vision_config)
        mean, std = self._image_normalization()
        self.register_buffer(
            "image_mean", torch.tensor(mean, dtype=torch.float32).view(1, -1, 1, 1), persistent=False
        )
        self.register_buffer(
            "image_std", torch.tensor(std, dtype=torch.float32).view(1, -1, 1, 1), persistent=False
        )

        self.tokenizer = self._load_tokenizer() if self.kind in ("dual", "vlm") else None
        text_config = getattr(hf_config, "text_config", None)
        if self.kind == "vlm":
            dim = _hidden_size(text_config) if text_config is not None else None
        else:
            dim = _hidden_size(vision_config)
        if dim is None:
            raise ValueError(
                f"TidalConfig.backbone_path={self.path!r}: cannot tell the hidden size of model_type "
                f"{self.model_type!r} from its config (no hidden_size/hidden_sizes)."
            )
        self.out_dim = dim
        self.text_proj: nn.Module = nn.Identity()
        if self.kind == "dual":
            text_dim = _hidden_size(text_config)
            if text_dim != dim:  # CLIP: text and vision widths differ; one token width for the policy
                self.text_proj = nn.Linear(text_dim, dim)
        self.camera_embed = nn.Parameter(torch.zeros(num_cameras, 1, dim))

        if not self.trainable:
            self.model.requires_grad_(False)
        self.model.eval()
        self._check_forward(num_cameras)
        self.train(self.training)

    # Model families --------------------------------------------------------------------------------------
    def _detect_kind(self, model) -> str:
        cfg = model.config
        if (
            hasattr(model, "get_image_features")
            and getattr(cfg, "text_config", None) is not None
            and (
                getattr(cfg, "image_token_id", None) is not None
                or getattr(cfg, "image_token_index", None) is not None
            )
        ):
            return "vlm"
        if (
            hasattr(model, "vision_model")
            and hasattr(model, "text_model")
            and hasattr(model, "get_text_features")
        ):
            return "dual"
        if "pixel_values" in inspect.signature(model.forward).parameters:
            return "vision"
        raise ValueError(
            f"TidalConfig.backbone_path={self.path!r}: model_type {getattr(cfg, 'model_type', '?')!r} "
            f"({type(model).__name__}) takes no images (`pixel_values`); use a vision or vision-language "
            "model."
        )

    def _image_normalization(self) -> tuple[tuple, tuple]:
        self.image_processor = None
        for name in ("preprocessor_config.json", "processor_config.json"):
            if _has_file(self.source, name):
                from transformers import AutoImageProcessor

                proc = self.image_processor = AutoImageProcessor.from_pretrained(self.source)
                mean, std = getattr(proc, "image_mean", None), getattr(proc, "image_std", None)
                if mean is not None and std is not None:
                    mean = (mean,) * 3 if isinstance(mean, float) else tuple(mean)
                    std = (std,) * 3 if isinstance(std, float) else tuple(std)
                    return mean, std
        logger.warning(
            "backbone_path=%r has no image processor config; normalizing images with mean=%s std=%s",
            self.path,
            DEFAULT_IMAGE_MEAN,
            DEFAULT_IMAGE_STD,
        )
        return DEFAULT_IMAGE_MEAN, DEFAULT_IMAGE_STD

    def _load_tokenizer(self):
        if not _has_file(self.source, "tokenizer_config.json"):
            logger.warning("backbone_path=%r has no tokenizer: task text is not encoded", self.path)
            return None
        from transformers import AutoTokenizer

        tok = AutoTokenizer.from_pretrained(self.source)
        # Right padding: with a causal LM the hidden states of real tokens then never see a pad token.
        tok.padding_side = "right"
        if tok.pad_token is None:
            if tok.eos_token is None:
                raise ValueError(
                    f"TidalConfig.backbone_path={self.path!r}: its tokenizer has neither a pad nor an eos "
                    "token."
                )
            tok.pad_token = tok.eos_token
        return tok

    def _check_forward(self, num_cameras: int) -> None:
        """One tiny forward at construction: an unsupported model fails here, naming the path.

        Trainable: parameters that get no gradient from the last hidden states (SigLIP's pooling head,
        CLIP/SigLIP logit scales) are frozen, so the optimizer and DDP only see parameters that train.
        """
        size = self.image_size or (32, 32)
        images = [torch.zeros(1, 3, *size) for _ in range(num_cameras)]
        try:
            with torch.set_grad_enabled(self.trainable), torch.random.fork_rng(devices=[]):
                out = self.forward(images, ["check"])
                if self.trainable:
                    out.float().sum().backward()
        except Exception as err:
            raise ValueError(
                f"TidalConfig.backbone_path={self.path!r}: a forward of model_type {self.model_type!r} as a "
                f"{self.kind!r} intent backbone failed: {type(err).__name__}: {err}"
            ) from err
        if out.shape[-1] != self.out_dim:
            raise ValueError(
                f"TidalConfig.backbone_path={self.path!r}: hidden states have width {out.shape[-1]}, "
                f"the config says {self.out_dim}."
            )
        if self.trainable:
            unused = [name for name, p in self.model.named_parameters() if p.requires_grad and p.grad is None]
            for name, p in self.model.named_parameters():
                p.grad = None
                if name in unused:
                    p.requires_grad_(False)
            for p in self.parameters():
                p.grad = None
            if unused:
                logger.info(
                    "backbone %r: %d parameter tensors do not reach the intent tokens and stay frozen: %s",
                    self.path,
                    len(unused),
                    ", ".join(unused[:8]) + (" ..." if len(unused) > 8 else ""),
                )
        self.unused_parameters = unused if self.trainable else []

    def save_assets(self, directory: str | os.PathLike) -> None:
        """Write the files that rebuild this backbone without `backbone_path`: config, tokenizer, image
        processor (no weights). `TidalPolicy._save_pretrained` puts them in `<checkpoint>/backbone/`."""
        self.model.config.save_pretrained(directory)
        if self.tokenizer is not None:
            self.tokenizer.save_pretrained(directory)
        if self.image_processor is not None:
            self.image_processor.save_pretrained(directory)

    # nn.Module -------------------------------------------------------------------------------------------
    def train(self, mode: bool = True):
        super().train(mode)
        if not self.trainable:
            self.model.eval()  # frozen: dropout/batch-norm statistics of the pretrained model stay fixed
        return self

    def forward(self, images: list[Tensor], tasks: list[str]) -> Tensor:
        # Frozen: the HF model runs without autograd (no activations kept); the parts added after it still
        # train.
        with torch.set_grad_enabled(self.trainable and torch.is_grad_enabled()):
            hidden, lengths, dual_text = self._run_model(images, tasks)
        hidden = hidden.float()
        if dual_text is not None:
            hidden = torch.cat([hidden, self.text_proj(dual_text.float())], dim=1)
        # A learned per-camera offset on each camera's tokens; text tokens are left as they are.
        offsets = [self.camera_embed[cam].expand(hidden.shape[0], n, -1) for cam, n in enumerate(lengths)]
        offsets.append(hidden.new_zeros(hidden.shape[0], hidden.shape[1] - sum(lengths), hidden.shape[2]))
        return hidden + torch.cat(offsets, dim=1)  # (B, S, out_dim)

    # Encoding --------------------------------------------------------------------------------------------
    def _pixels(self, img: Tensor) -> Tensor:
        """(B, C, H, W) in [0, 1] -> the model's input size and normalization, with torch ops on-device."""
        img = img.float()
        if self.image_size is not None and tuple(img.shape[-2:]) != self.image_size:
            downsampling = img.shape[-2] > self.image_size[0] or img.shape[-1] > self.image_size[1]
            img = F.interpolate(
                img, size=self.image_size, mode="bilinear", align_corners=False, antialias=downsampling
            )
        return (img - self.image_mean) / self.image_std

    def _text(self, tasks: list[str], device) -> tuple[Tensor, Tensor] | None:
        if self.tokenizer is None:
            return None
        enc = self.tokenizer(
            list(tasks), padding=True, truncation=True, max_length=self.max_text_tokens, return_tensors="pt"
        )
        if enc["input_ids"].shape[1] == 0:  # every task empty and no BOS: no text tokens at all
            return None
        return enc["input_ids"].to(device), enc["attention_mask"].to(device)

    def _image_tokens(self, pixels: Tensor) -> Tensor:
        if self.kind == "vision":
            return _as_tokens(self.model(pixel_values=pixels).last_hidden_state)
        if self.kind == "dual":
            return _as_tokens(self.model.vision_model(pixel_values=pixels).last_hidden_state)
        params = inspect.signature(self.model.get_image_features).parameters
        kwargs = {}
        for name in ("vision_feature_layer", "vision_feature_select_strategy"):  # LLaVA-style defaults
            if name in params and getattr(self.model.config, name, None) is not None:
                kwargs[name] = getattr(self.model.config, name)
        if "pixel_attention_mask" in params:  # Idefics3/SmolVLM take (B, images, C, H, W)
            pixels = pixels.unsqueeze(1)
        out = self.model.get_image_features(pixel_values=pixels, **kwargs)
        feats = getattr(out, "pooler_output", out)  # transformers 5: projected features in pooler_output
        if isinstance(feats, (list, tuple)):
            feats = torch.stack(list(feats))
        return _as_tokens(feats)

    def _run_model(self, images: list[Tensor], tasks: list[str]) -> tuple[Tensor, list[int], Tensor | None]:
        """The HF model's part: (hidden states (B, S, D), tokens per camera, dual-encoder text states or
        None)."""
        device = images[0].device
        per_camera = [self._image_tokens(self._pixels(img)) for img in images]
        lengths = [t.shape[1] for t in per_camera]
        text = self._text(tasks, device)
        if self.kind == "vlm":
            embeds = list(per_camera)
            masks = [torch.ones(t.shape[:2], dtype=torch.long, device=device) for t in per_camera]
            if text is not None:
                embeds.append(self.model.get_input_embeddings()(text[0]))
                masks.append(text[1])
            hidden = self.model.get_decoder()(
                inputs_embeds=torch.cat(embeds, dim=1), attention_mask=torch.cat(masks, dim=1)
            ).last_hidden_state
            return hidden, lengths, None
        dual_text = None
        if text is not None and self.kind == "dual":
            dual_text = self.model.text_model(input_ids=text[0], attention_mask=text[1]).last_hidden_state
        return torch.cat(per_camera, dim=1), lengths, dual_text

    def extra_repr(self) -> str:
        return f"path={self.path!r}, kind={self.kind}, trainable={self.trainable}, out_dim={self.out_dim}"
