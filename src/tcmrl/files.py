"""Output locations (checked before any work starts, so a bad ``--out`` is one clear error) and atomic writes."""

from __future__ import annotations

import contextlib
import json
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


@contextlib.contextmanager
def atomic_path(path: str):
    """Yield a temporary path beside ``path``; on success it replaces ``path`` in one rename (readers see
    the old file or the new one, never half of one); on error it is removed and ``path`` is untouched."""
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


@contextlib.contextmanager
def atomic_open(path: str, mode: str = "w", **kw):
    """``open`` for writing whose result appears at ``path`` only when the block completes."""
    with atomic_path(path) as tmp, open(tmp, mode, **kw) as fh:
        yield fh


def write_json(path: str, obj, **kw) -> None:
    with atomic_open(path) as fh:
        json.dump(obj, fh, **{"indent": 1, **kw})
