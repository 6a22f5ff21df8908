"""Test helpers that need no network: a local Hub stand-in and tiny `transformers` checkpoints.

`MockHub` is a real HTTP server (point HF_ENDPOINT at `hub.url`); `save_tiny_model` writes a random tiny
vision / dual-encoder / vision-language model dir loadable with `--policy.backbone_path` (needs extra `hf`).
"""

__all__ = ["MockHub", "save_tiny_model"]


def __getattr__(name):
    # Lazy: `python -m lerobot_policy_tidal.testing.mock_hub` must not find its module already imported, and
    # save_tiny_model imports transformers (the optional `hf` extra) only when it is used.
    if name == "MockHub":
        from lerobot_policy_tidal.testing.mock_hub import MockHub

        return MockHub
    if name == "save_tiny_model":
        from lerobot_policy_tidal.testing.tiny_hf import save_tiny_model

        return save_tiny_model
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
