"""The shared offline actor-critic backbone (SAC with BRAC, SPEC §3)."""

from tcmrl.rl.brac_sac import ActorCritic

__all__ = ["ActorCritic"]
