"""Where a run's tensors live: ``TrainConfig.device`` / ``--device`` = "auto" | "cpu" | "cuda" | "cuda:N".

"auto" takes the first CUDA device when this torch build sees one, else the CPU. Everything of a step stays
on that device: the packed offline data, the networks, the optimiser states and the random generator
(the task and window indices are drawn on the host by numpy, so a run samples the same transitions on any
device, and are copied to the device once per step). Only logging reads values back to the host, once per
``log_every`` steps (``Trainer.fit``). The environments of meta-testing are CPU programs, so acting copies
each step's observations to the device and its actions back.
"""

from __future__ import annotations

import re

import torch

from tcmrl.errors import ConfigError

DEVICE_NAME = re.compile(r"auto|cpu|cuda(:\d+)?")


def check_device_name(name: str, what: str = "config field 'device'") -> None:
    if not isinstance(name, str) or not DEVICE_NAME.fullmatch(name):
        raise ConfigError(f"{what} must be auto, cpu, cuda or cuda:N, got {name!r}")


def resolve_device(name: str = "auto", what: str = "config field 'device'") -> torch.device:
    """The torch.device that ``name`` means on this machine (a ConfigError if it has no such device)."""
    check_device_name(name, what)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{what} = {name!r}: this machine has no CUDA device for torch "
                              f"{torch.__version__} (torch.cuda.is_available() is False); use cpu or auto")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"{what} = {name!r}: only {torch.cuda.device_count()} CUDA device(s) here")
    return dev


def make_generator(device: torch.device, seed: int) -> torch.Generator:
    """A torch generator on ``device`` (its random streams differ between CPU and CUDA)."""
    return torch.Generator(device=device).manual_seed(seed)
