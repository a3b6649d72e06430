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


def save_figure(fig, path: str, dpi: int = 110) -> str:
    """Write a matplotlib figure to ``path`` atomically (its format from the extension, png by default) and
    close it, so that a figure being redrawn over an old one never leaves half a file."""
    import matplotlib.pyplot as plt

    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, dpi=dpi, format=os.path.splitext(path)[1].lstrip(".") or "png")
    plt.close(fig)
    return path


def write_json(path: str, obj, **kw) -> None:
    with atomic_open(path) as fh:
        json.dump(obj, fh, **{"indent": 1, **kw})


def load_weights(path: str, what: str = "checkpoint", map_location=None):
    """``torch.load(path, weights_only=True)``, or a one-line ConfigError: torch's own message for a
    refused pickle spans several lines and suggests the unsafe retry, which a user must not be told."""
    import torch

    try:
        return torch.load(path, weights_only=True, map_location=map_location)
    except Exception as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        if "weights_only" in str(e) or "Unpickl" in type(e).__name__ or "pickle" in str(e).lower():
            first = "it holds objects other than tensors and plain types, which are never unpickled"
        raise ConfigError(f"{path}: cannot load the {what} ({type(e).__name__}: {first})") from None


class RunLock:
    """An exclusive lock on a directory (``.lock``, fcntl.flock): a second process writing the same run or
    chunk is refused at once instead of racing it; the OS releases the lock when the holder dies."""

    def __init__(self, directory: str, what: str = "run directory", name: str = ".lock", wait: bool = False):
        """``wait``: block until the holder releases the lock (saying so once on stderr) instead of refusing."""
        self.path, self.what, self.fh, self.wait = os.path.join(directory, name), what, None, wait

    def __enter__(self):
        import fcntl
        import sys

        self.fh = open(self.path, "a+")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            if self.wait:
                print(f"{os.path.dirname(self.path)}: another process is writing this {self.what}; waiting for it",
                      file=sys.stderr, flush=True)
                fcntl.flock(self.fh, fcntl.LOCK_EX)
                return self
            self.fh.close()
            self.fh = None
            raise ConfigError(f"{os.path.dirname(self.path)}: another process is writing this {self.what} "
                              "(stop it first, or use another --out)") from None
        return self

    def __exit__(self, *exc):
        if self.fh is not None:
            self.fh.close()
            self.fh = None

    @staticmethod
    def held(directory: str) -> bool:
        """Whether a live process holds the lock of ``directory`` (read-only: creates nothing)."""
        import fcntl

        try:
            fh = open(os.path.join(directory, ".lock"))
        except OSError:
            return False
        with fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except OSError:
                return True
            fcntl.flock(fh, fcntl.LOCK_UN)
            return False


def die_with_parent() -> None:
    """In a worker process (a pool initializer): get SIGTERM when the parent dies, even by ``kill -9``, so
    no orphan goes on writing a run that a restarted sweep also writes (Linux; elsewhere a no-op)."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
