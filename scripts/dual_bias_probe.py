"""What does the backbone's dual critic report when the policy's divergence from the behaviour is known?

On every finished MuJoCo run D̂ (the "kl" dual estimate, rl/brac_sac.py) falls to ~0.1 within ~5k steps and
stays there while alpha keeps rising (Walker: alpha 800 -> 1,440 moves D̂ by < 0.01), never reaching its 0.05
target. This probe separates the estimator from the learner: a behaviour beta(a | s, c) and a policy pi with a
known KL(pi || beta) (both tanh-Gaussians of one std, pi's mean shifted by delta: the tanh is a bijection, so the
KL is the pre-tanh Gaussians' d delta^2 / (2 std^2)), the run's dual critic and its training exactly as the
backbone does it (``ActorCritic.update_dual``: ``dual_iters`` Adam steps at ``dual_lr``, a fresh pi sample each,
the output penalty), on batches of ``meta_batch`` tasks x ``rl_batch`` rows. ``--pairs N`` gives beta a finite
data set of N (s, a) pairs drawn once, as an offline dataset is (the critic sees each pair many times); 0 draws
fresh beta actions for every batch. Printed per window: the mean D̂ at the policy's own sample after D's steps
(the value alpha follows, logged as ``divergence_pi``) beside the true KL, and with ``--pairs`` also D̂ on the same
batch's states with fresh beta actions in place of the data set's (actions D never trained on: the estimate
without what D learnt of the data set's own pairs).

    python scripts/dual_bias_probe.py --obs-dim 11 --act-dim 3 --kl 0 --pairs 240000 --steps 3000

Nothing is written; usage errors are one line, exit 2.
"""

import math
import os
import sys
import time
from types import SimpleNamespace

import torch

from tcmrl.cli import _Parser
from tcmrl.optim import Adam
from tcmrl.rl.brac_sac import ActorCritic


def shift_for(kl: float, act_dim: int, std: float) -> float:
    """delta such that KL(N(m + delta, std^2 I) || N(m, std^2 I)) = kl over act_dim dimensions."""
    return std * math.sqrt(2.0 * kl / act_dim)


class Probe:
    """beta and pi over states with task contexts; ``pairs`` > 0 fixes beta's actions once (an offline dataset)."""

    def __init__(self, obs_dim, act_dim, latent, tasks, states_per_task, pairs, kl, std, seed):
        g = torch.Generator().manual_seed(seed)
        self.g, self.act_dim, self.std = g, act_dim, std
        self.obs = torch.randn(tasks, states_per_task, obs_dim, generator=g)
        self.ctx = torch.tanh(torch.randn(tasks, latent, generator=g))
        # beta's mean: a fixed random two-layer net of (s, c), kept inside tanh's responsive range
        self.w1 = torch.randn(obs_dim + latent, 64, generator=g) / math.sqrt(obs_dim + latent)
        self.w2 = torch.randn(64, act_dim, generator=g) / 8.0
        self.delta = shift_for(kl, act_dim, std)
        self.fixed = None
        if pairs:
            per_task = pairs // tasks
            if per_task > states_per_task:
                raise ValueError(f"--pairs {pairs}: more than the probe's {tasks * states_per_task} states")
            self.obs = self.obs[:, :per_task]
            sc = self._sc(torch.arange(tasks)[:, None].expand(-1, per_task), torch.arange(per_task).expand(tasks, -1))
            self.fixed = self._sample(self.beta_mean(sc))

    def _sc(self, t, i):
        return torch.cat([self.obs[t, i], self.ctx[t]], -1)

    def beta_mean(self, sc):
        return torch.relu(sc @ self.w1) @ self.w2

    def _sample(self, mean):
        return torch.tanh(mean + self.std * torch.randn(mean.shape, generator=self.g))

    def batch(self, meta_batch, rows):
        """(sc, a_beta, (pi's pre-tanh mean, log_std), fresh beta actions at the same states) flattened to
        meta_batch * rows."""
        tasks, n = self.obs.shape[:2]
        t = torch.randperm(tasks, generator=self.g)[:meta_batch][:, None].expand(-1, rows)
        i = torch.randint(n, (meta_batch, rows), generator=self.g)
        sc = self._sc(t, i)
        mean = self.beta_mean(sc)
        fresh = self._sample(mean)
        a_beta = self.fixed[t, i] if self.fixed is not None else fresh
        flat = lambda x: x.reshape(meta_batch * rows, -1)  # noqa: E731
        pi_mean = flat(mean + self.delta)
        return flat(sc), flat(a_beta), (pi_mean, torch.full_like(pi_mean, math.log(self.std))), flat(fresh)


def run(a, report=None) -> list[tuple[int, float, float]]:
    """The probe's windows as (last step, mean D̂, mean D̂ with fresh beta actions); ``report(step, d, d_fresh)``
    is called as each one ends."""
    torch.manual_seed(a.seed)
    probe = Probe(a.obs_dim, a.act_dim, a.latent, a.tasks, a.states_per_task, a.pairs, a.kl, a.std, a.seed)
    ac = ActorCritic(a.obs_dim, a.act_dim, a.latent, a.hidden, a.n_hidden)
    cfg = SimpleNamespace(divergence="kl", dual_penalty=a.dual_penalty, dual_gp=0.0, dual_iters=a.dual_iters)
    opt = Adam(ac.dual.parameters(), a.dual_lr)
    out, window = [], []
    for step in range(1, a.steps + 1):
        sc, a_beta, dist, fresh = probe.batch(a.meta_batch, a.rl_batch)
        ac.update_dual(sc, a_beta, cfg, opt, probe.g, dist=dist)
        with torch.no_grad():  # D̂ at the policy's own sample after D's steps (what alpha follows)
            a_pi = ac.pi(sc, generator=probe.g, dist=dist)[0]
            window.append((float(ac.dual_estimate(sc, a_beta, a_pi, "kl")),
                           float(ac.dual_estimate(sc, fresh, a_pi, "kl")) if a.pairs else math.nan))
        if step % a.every == 0:
            out.append((step, *(sum(w) / len(w) for w in zip(*window))))
            window = []
            if report:
                report(*out[-1])
    return out


def main() -> int:
    p = _Parser(prog=os.path.basename(__file__))
    p.add_argument("--obs-dim", type=int, default=11)
    p.add_argument("--act-dim", type=int, default=3)
    p.add_argument("--latent", type=int, default=40)
    p.add_argument("--kl", type=float, default=0.0, help="KL(pi || beta) the probe's policy has")
    p.add_argument("--std", type=float, default=math.exp(-1.0), help="both policies' pre-tanh std")
    p.add_argument("--pairs", type=int, default=0, help="beta's data set size (0: fresh actions each batch)")
    p.add_argument("--tasks", type=int, default=30)
    p.add_argument("--states-per-task", type=int, default=10000)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--every", type=int, default=250)
    p.add_argument("--meta-batch", type=int, default=16)
    p.add_argument("--rl-batch", type=int, default=256)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--n-hidden", type=int, default=3)
    p.add_argument("--dual-lr", type=float, default=1e-4)
    p.add_argument("--dual-iters", type=int, default=3)
    p.add_argument("--dual-penalty", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    if a.kl < 0 or a.std <= 0 or a.steps < 1 or a.every < 1 or a.pairs < 0:
        p.error("--kl and --pairs must be >= 0, --std > 0, --steps and --every >= 1")
    if a.pairs > a.tasks * a.states_per_task:
        p.error(f"--pairs {a.pairs}: more than --tasks x --states-per-task = {a.tasks * a.states_per_task}")
    torch.set_num_threads(a.threads)
    t0 = time.time()
    print(f"# KL(pi || beta) = {a.kl}, pairs = {a.pairs or 'fresh'}, {a.obs_dim}+{a.latent}-D states, "
          f"{a.act_dim}-D actions, {a.meta_batch}x{a.rl_batch} rows\n"
          "step  mean D̂ over the window  (with fresh beta actions)  (s)", flush=True)
    try:
        run(a, lambda step, d, d_fresh: print(f"{step:5d}  {d:.4f}  ({d_fresh:.4f})  ({time.time() - t0:.0f})",
                                              flush=True))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
