"""The shared offline actor-critic backbone (SAC with BRAC, SPEC §3), by name (``TrainConfig.backbone``).

A backbone is a class with ``losses(rl, c_task, generator, grad_to_q) -> (loss, logs)`` (before the main
optimiser's step), ``after_step(logs)`` (after it), ``optimisers()`` (its own) and ``state_dict()`` /
``load_state_dict()`` (its other state, e.g. target networks), all saved in the checkpoint, over the
``ActorCritic`` networks. The second one, GENTLE's TD3+BC (BASELINES.md E9), is ``td3bc.py``; the third,
``context_only.py``, trains no actor-critic at all (a cheap probe of a method's contexts).
"""

from tcmrl.rl.brac_sac import BRACSAC, ActorCritic
from tcmrl.rl.context_only import ContextOnly
from tcmrl.rl.td3bc import TD3BC

BACKBONES = {"brac_sac": BRACSAC, "td3bc": TD3BC, "context_only": ContextOnly}

__all__ = ["BACKBONES", "BRACSAC", "TD3BC", "ActorCritic", "ContextOnly"]
