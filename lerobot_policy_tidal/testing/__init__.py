"""Test helpers that need no network: a local Hub stand-in and tiny `transformers` checkpoints.

`MockHub` is a real HTTP server (point HF_ENDPOINT at `hub.url`); `save_tiny_model` writes a random tiny
vision / dual-encoder / vision-language model dir loadable with `--policy.backbone_path` (needs extra `hf`).
"""

from lerobot_policy_tidal.testing.mock_hub import MockHub


def save_tiny_model(*args, **kwargs):
    from lerobot_policy_tidal.testing.tiny_hf import save_tiny_model as save  # imports transformers lazily

    return save(*args, **kwargs)


__all__ = ["MockHub", "save_tiny_model"]
