"""Where a run came from: package versions, the git commit of a checkout, the command line, the host."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time


def _version(module: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(module)
    except Exception:  # not installed: recorded as null
        return None


def git_commit(path: str) -> str | None:
    """The commit (with "+dirty" for uncommitted changes) of the checkout holding ``path``, if any."""
    try:
        cwd = os.path.dirname(os.path.abspath(path))
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=5)
        if commit.returncode:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return commit.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def provenance() -> dict:
    import tcmrl

    return {"time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "command": sys.argv,
            "versions": {m: _version(m) for m in (tcmrl.__name__, "torch", "gymnasium", "mujoco", "numpy", "h5py")},
            "python": platform.python_version(), "host": platform.node(), "platform": platform.platform(),
            "git_commit": git_commit(tcmrl.__file__)}
