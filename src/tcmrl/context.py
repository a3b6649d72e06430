"""Context inference, in one place (paper Eq. 1): c^t = e(h^t) for every transition h^t = (s, a, r, s'),
and the context of a set of transitions = the method's ``aggregate`` of their c^t (default: the mean).

Two forms, used by training, every meta-test protocol, the analysis and the landscape:

* batch: ``infer(encoder, method, fields, mask, dims)`` on windows of offline data (B, J, T, .);
* online: ``RunningContext`` keeps every c^t collected in each task during meta-testing and aggregates
  them at each step (BASELINES.md E2: the test context is exactly the training-time function).

``generator`` draws the encoder's noise where it has some (``enc_noise="learned_var"``, training only);
contexts for acting are inferred without it.
"""

from __future__ import annotations

import torch

FIELDS = ("obs", "act", "ctx_rew", "next_obs")  # the encoder's inputs, as TaskData.sample_windows names them
ROLLOUT_FIELDS = ("observations", "actions", "rewards", "next_observations")  # as rollout.run_episodes names them


def encode(encoder, fields: dict, generator: torch.Generator | None = None) -> torch.Tensor:
    """c^t for every transition of ``fields`` (obs, act, ctx_rew, next_obs; any leading shape)."""
    return encoder(*(fields[k] for k in FIELDS), generator=generator)


def infer(encoder, method, fields: dict, mask: torch.Tensor, dims, generator=None):
    """(c^t, context): the per-transition contexts and their aggregate over ``dims``."""
    c_t = encode(encoder, fields, generator)
    return c_t, method.aggregate(c_t, mask, dims)


def rollout_fields(traj: dict, t=None, device=None) -> dict:
    """The encoder's inputs from a ``run_episodes`` trajectory (all steps, or step ``t``) as tensors."""
    sl = slice(None) if t is None else t
    f = {new: torch.as_tensor(traj[old][:, sl], device=device) for new, old in zip(FIELDS, ROLLOUT_FIELDS)}
    f["ctx_rew"] = f["ctx_rew"][..., None]
    return f


class RunningContext:
    """The contexts of n tasks from every transition collected in them so far (online meta-testing).

    ``add`` appends one step of c^t for all tasks (``valid``: whether each task's step exists);
    ``extend`` appends a block; ``value()`` is the method's aggregate over everything kept; ``commit()``
    / ``rollback()`` mark a point and return to it (an episode's step-wise contexts are replaced by the
    whole episode, encoded once, when it ends).
    """

    def __init__(self, method, n: int, capacity: int, latent: int, device=None):
        self.method = method
        self.c = torch.zeros(n, capacity, latent, device=device)
        self.m = torch.zeros(n, capacity, dtype=torch.bool, device=device)
        self.k = self.mark = 0

    def add(self, c_t: torch.Tensor, valid: torch.Tensor) -> None:
        self.extend(c_t[:, None], valid[:, None])

    def extend(self, c_t: torch.Tensor, valid: torch.Tensor) -> None:
        n = c_t.shape[1]
        if self.k + n > self.c.shape[1]:  # grow (doubling): an online user may observe without bound
            cap = max(2 * self.c.shape[1], self.k + n)
            self.c = torch.cat([self.c, self.c.new_zeros(self.c.shape[0], cap - self.c.shape[1], self.c.shape[2])], 1)
            self.m = torch.cat([self.m, self.m.new_zeros(self.m.shape[0], cap - self.m.shape[1])], 1)
        self.c[:, self.k:self.k + n] = c_t
        self.m[:, self.k:self.k + n] = valid.bool()
        self.k += n

    def count(self) -> torch.Tensor:
        """Transitions kept per task, (n,)."""
        return self.m[:, :self.k].sum(1)

    def value(self) -> torch.Tensor:
        """(n, z): the aggregate of every kept transition (zeros for a task with none)."""
        return self.method.aggregate(self.c[:, :self.k], self.m[:, :self.k], 1)

    def commit(self) -> None:
        self.mark = self.k

    def rollback(self) -> None:
        self.c[:, self.mark:self.k] = 0
        self.m[:, self.mark:self.k] = False
        self.k = self.mark
