"""The one rule for telling a Hub repo id from a local path, for checkpoints and backbones alike."""

from __future__ import annotations

import os


def is_hub_repo_id(text: str) -> bool:
    """True when `text` names no existing local path and is a valid Hub repo id ('name' or 'org/name').

    Strings that start like a path ('/', '.', '~') are local paths, existing or not, so a mistyped
    directory gets a "does not exist" error rather than a failed download.
    """
    from huggingface_hub.errors import HFValidationError
    from huggingface_hub.utils import validate_repo_id

    if text.startswith((".", "~", "/")) or os.path.isabs(text) or os.path.exists(text):
        return False
    try:
        validate_repo_id(text)
    except HFValidationError:
        return False
    return True
