"""The intent-backbone interface Φ_VLM (paper §III-A, Eq. 1): camera images + task text -> intent tokens E.

Every backbone implements it (`backbones.py`, `hf_backbone.py`); `backbones.make_backbone` picks one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from torch import Tensor, nn

# Subfolder of a TIDAL checkpoint with the files a backbone needs besides its weights (see `save_assets`).
ASSETS_DIR = "backbone"


@dataclass(frozen=True)
class BackboneCheckpoint:
    """The TIDAL checkpoint a policy is loaded from: its model.safetensors holds the backbone weights too."""

    source: str  # local checkpoint dir or Hub repo id, as given to TidalPolicy.from_pretrained
    revision: str | None = None


class IntentBackbone(nn.Module):
    """images: one (B, C, H, W) tensor per camera, values in [0, 1]; tasks: B strings -> (B, S, out_dim)."""

    out_dim: int

    def forward(self, images: list[Tensor], tasks: list[str]) -> Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def save_assets(self, directory: str | os.PathLike) -> None:
        """Write what rebuilding this backbone needs besides its weights (which are in model.safetensors).

        `TidalPolicy._save_pretrained` calls it with `<checkpoint>/backbone/`; a backbone that needs nothing
        beyond its config fields writes nothing.
        """
