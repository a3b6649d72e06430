"""The method layer: a method is a set of context objectives over the shared backbone.

A method subclasses ``ContextMethod``, owns the extra modules its losses need (estimators, the
bilinear W, ...; they are trained by the same optimiser as the encoder) and implements
``loss(batch) -> (loss, logs)``. Register it with ``@register("name")``; ``tcmrl train --method
name`` then uses it. Baselines to come (CORRO, CSRO, UNICORN, ...) are one small file each.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

METHODS: dict[str, type[ContextMethod]] = {}


def register(name: str):
    def deco(cls):
        cls.name = name
        METHODS[name] = cls
        return cls

    return deco


def get_method(name: str) -> type[ContextMethod]:
    from tcmrl.errors import ConfigError

    if name not in METHODS:
        raise ConfigError(f"unknown method '{name}' (registered: {', '.join(sorted(METHODS))})")
    return METHODS[name]


@dataclass
class ContextBatch:
    """What the encoder produced for one meta-batch, and the data it came from.

    B tasks (distinct), J context sequences per task, T steps per sequence, z = latent size.
    """

    c_t: torch.Tensor  # (B, J, T, z) per-transition contexts c^t (Eq. 1)
    mask: torch.Tensor  # (B, J, T) bool, False on padding past an early termination
    c_seq: torch.Tensor  # (B, J, z) sequence contexts: masked mean of c^t
    ctx: dict[str, torch.Tensor]  # the context sequences' fields (obs, act, ctx_rew, next_obs): (B, J, T, .)
    rl: dict[str, torch.Tensor]  # the RL batch of each task: (B, n, .)
    rng: np.random.Generator
    generator: torch.Generator

    @property
    def labels(self) -> torch.Tensor:
        """Task label (row in the meta-batch) of each flattened sequence context, shape (B*J,)."""
        b, j = self.c_seq.shape[:2]
        return torch.arange(b).repeat_interleave(j)


class ContextMethod(nn.Module):
    name = ""

    def __init__(self, cfg, obs_dim: int, act_dim: int):
        super().__init__()
        self.cfg = cfg

    @staticmethod
    def min_sequence_length(cfg) -> int:
        """The shortest context sequence the method's losses need (TCMRL: its subtrajectory length K).
        The trainer chains whole trajectories until a sequence is at least this long."""
        return 1

    def loss(self, batch: ContextBatch) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError
