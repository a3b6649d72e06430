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


def cpu_kind() -> dict:
    """The CPU's model name and torch's float32 kernel class ("AVX512", "AVX2", ...). Results of float32
    training, and so the MuJoCo datasets (their behaviour agents train in float32), reproduce bit for bit only
    within one class: an AVX2 machine remakes another dataset than an AVX-512 one (docs/data.md)."""
    import torch

    return {"model": cpuinfo_field("model name", platform.processor()),
            "capability": torch.backends.cpu.get_cpu_capability()}


def cpuinfo_field(name: str, default: str = "unknown") -> str:
    """A field of /proc/cpuinfo ("model name", "vendor_id", ...), or ``default`` where there is none."""
    try:
        with open("/proc/cpuinfo") as fh:
            return next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith(name)), default)
    except OSError:
        return default


def provenance() -> dict:
    import tcmrl

    return {"time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "command": sys.argv,
            "versions": {m: _version(m) for m in (tcmrl.__name__, "torch", "gymnasium", "mujoco", "numpy", "h5py")},
            "python": platform.python_version(), "host": platform.node(), "platform": platform.platform(),
            "cpu": cpu_kind(), "git_commit": git_commit(tcmrl.__file__)}
