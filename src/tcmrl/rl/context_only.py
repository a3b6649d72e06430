"""No RL at all: the method's context objectives alone (``TrainConfig.backbone = "context_only"``).

Why: a method's encoder learns from its own losses only (the SAC losses see c detached, BASELINES.md E7), so
a question about its contexts (do they collapse, do tanh units die; docs/results.md session 26) needs none of
the actor-critic, which is ~80% of a MuJoCo step's FLOPs (Ant-Goal TCMRL: 12.4 of 67.0 G a step are the
context pass). With the default ``dual_batches = "same"`` the actor-critic draws from the torch generator
only, so for a method whose losses draw from ``batch.rng`` alone (TCMRL, FOCAL) a context-only run trains the
encoder and the method's modules bit for bit as the full run with the same seed and data does
(tests/test_train.py). There is no policy: the run cannot be meta-tested (``evaluation.evaluate_run``
refuses it, and training skips ``eval_every``); its contexts are read from its checkpoints
(``scripts/diagnose_context_terms.py``) and its ``metrics.jsonl`` (``ctx_dist_*``, ``ctx_saturated_dims``).
"""

from __future__ import annotations

import torch


class ContextOnly:
    def __init__(self, ac, cfg):
        self.ac, self.cfg = ac, cfg

    def optimisers(self) -> dict:
        return {}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, st: dict) -> None:
        pass

    @torch.no_grad()
    def target_act(self, sc: torch.Tensor) -> torch.Tensor:
        """The (untrained) policy's deterministic action: only a method's periodic work could ask for it,
        and ``config.check`` refuses the methods that do."""
        return self.ac.act(sc, deterministic=True)

    def losses(self, rl: dict, c_task: torch.Tensor, generator: torch.Generator,
               grad_to_q: bool = False, dual_extra=()) -> tuple[torch.Tensor, dict]:
        return torch.zeros((), device=c_task.device), {}

    def after_step(self, logs: dict) -> None:
        pass
