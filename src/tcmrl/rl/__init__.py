"""The shared offline actor-critic backbone (SAC with BRAC, SPEC §3), by name (``TrainConfig.backbone``).

A backbone is a class with ``losses(rl, c_task, generator) -> (loss, logs)`` (before the main optimiser's
step), ``after_step(logs)`` (after it) and ``optimisers()`` (its own, saved in the checkpoint), over the
``ActorCritic`` networks. A second one (GENTLE's TD3+BC, BASELINES.md E9) is a file beside ``brac_sac.py``
and one entry here.
"""

from tcmrl.rl.brac_sac import BRACSAC, ActorCritic

BACKBONES = {"brac_sac": BRACSAC}

__all__ = ["BACKBONES", "BRACSAC", "ActorCritic"]
