"""Output locations: checked before any work starts, so a bad ``--out`` is one clear error."""

from __future__ import annotations

import os

from tcmrl.errors import ConfigError


def ensure_dir(path: str, what: str = "output directory") -> str:
    """Create ``path`` (and its parents) if needed and check it is a writable directory; else ConfigError."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"{path}: cannot use as {what} (it exists and is not a directory)")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"{path}: cannot use as {what} ({e.strerror or e})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(f"{path}: cannot use as {what} (not writable)")
    return path
