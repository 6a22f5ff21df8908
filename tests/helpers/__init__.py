"""Test helpers that need no network: a local Hub stand-in and tiny `transformers` checkpoints.

`MockHub` is a real HTTP server (point HF_ENDPOINT at `hub.url`); `save_tiny_model` writes a random tiny
vision / dual-encoder / vision-language model dir loadable with `--policy.backbone_path` (needs extra `hf`).
"""

from .mock_hub import MockHub
from .tiny_hf import save_tiny_model

__all__ = ["MockHub", "save_tiny_model"]
