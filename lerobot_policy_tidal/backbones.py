"""Intent backbones Φ_VLM (paper §III-A, Eq. 1): camera images + task text -> intent tokens E.

TIDAL is backbone-agnostic: the policy only needs `IntentBackbone.forward(images, tasks) -> (B, S, D)`.
The default `ConvTransformerBackbone` trains from scratch on a CPU (nothing is downloaded) and is
deliberately heavier than one action-head evaluation, which is the cost the inference loop skips.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_policy_tidal.backbone_base import IntentBackbone
from lerobot_policy_tidal.configuration_tidal import Backbone
from lerobot_policy_tidal.hf_backbone import TransformersBackbone


def byte_tokenize(tasks: list[str], max_tokens: int, device) -> tuple[Tensor, Tensor]:
    """UTF-8 bytes as token ids (1..256, 0 = padding) and a padding mask, both (B, max_tokens).

    Hand-written on purpose: a byte vocabulary needs no tokenizer files, which cannot be downloaded here.
    """
    ids = torch.zeros(len(tasks), max_tokens, dtype=torch.long)
    for row, text in enumerate(tasks):
        data = list(text.encode("utf-8")[:max_tokens])
        if data:
            ids[row, : len(data)] = torch.tensor(data) + 1
    ids = ids.to(device)
    return ids, ids == 0


class ConvTransformerBackbone(IntentBackbone):
    """Conv stem per camera (shared weights, 8x8 token grid) + byte-level task tokens -> transformer
    encoder."""

    grid = 8

    def __init__(self, *, num_cameras: int, dim: int, layers: int, heads: int, max_task_tokens: int):
        super().__init__()
        self.out_dim = dim
        self.max_task_tokens = max_task_tokens

        def block(cin: int, cout: int, k: int) -> list[nn.Module]:
            return [nn.Conv2d(cin, cout, k, stride=2, padding=k // 2), nn.GroupNorm(8, cout), nn.GELU()]

        self.stem = nn.Sequential(
            *block(3, 32, 5), *block(32, 64, 3), *block(64, dim, 3), nn.AdaptiveAvgPool2d(self.grid)
        )
        self.patch_pos = nn.Parameter(torch.zeros(1, self.grid * self.grid, dim))
        self.camera_embed = nn.Parameter(torch.zeros(num_cameras, 1, dim))
        self.text_embed = nn.Embedding(257, dim, padding_idx=0)
        self.text_pos = nn.Parameter(torch.zeros(1, max_task_tokens, dim))
        layer = nn.TransformerEncoderLayer(
            dim,
            heads,
            dim_feedforward=4 * dim,
            dropout=0.0,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        for p in (self.patch_pos, self.camera_embed, self.text_pos):
            nn.init.normal_(p, std=0.02)

    def forward(self, images: list[Tensor], tasks: list[str]) -> Tensor:
        tokens, masks = [], []
        for cam, img in enumerate(images):
            feat = self.stem(img * 2.0 - 1.0)  # (B, D, 8, 8)
            tokens.append(feat.flatten(2).transpose(1, 2) + self.patch_pos + self.camera_embed[cam])
            masks.append(
                torch.zeros(img.shape[0], self.grid * self.grid, dtype=torch.bool, device=img.device)
            )
        ids, pad = byte_tokenize(tasks, self.max_task_tokens, images[0].device)
        tokens.append(self.text_embed(ids) + self.text_pos)
        masks.append(pad)
        x = self.encoder(torch.cat(tokens, dim=1), src_key_padding_mask=torch.cat(masks, dim=1))
        return self.norm(x)  # (B, cameras*64 + max_task_tokens, D)


def make_backbone(config, num_cameras: int) -> IntentBackbone:
    """The backbone `config.backbone` names. With `config.backbone_checkpoint` set (by
    `TidalPolicy.from_pretrained`) its weights come from that TIDAL checkpoint, which holds them, rather than
    from `backbone_path`."""
    if config.backbone == Backbone.CONV_TRANSFORMER:
        return ConvTransformerBackbone(
            num_cameras=num_cameras,
            dim=config.backbone_dim,
            layers=config.backbone_layers,
            heads=config.backbone_heads,
            max_task_tokens=config.max_task_tokens,
        )
    if config.backbone == Backbone.TRANSFORMERS:
        return TransformersBackbone(config, num_cameras=num_cameras, checkpoint=config.backbone_checkpoint)
    raise ValueError(
        f"TidalConfig.backbone='{config.backbone}' is unknown; use 'conv_transformer' or 'transformers'."
    )
