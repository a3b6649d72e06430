"""Context-conditioned offline SAC with BRAC behaviour regularisation (FOCAL/CSRO backbone, SPEC §3, §7).

Networks (all take the context c, detached: the encoder learns only from its own losses):
    policy  pi(a | s, c)   tanh-Gaussian
    Q1, Q2  Q(s, a, c)     one 2-member ensemble (a single batched matmul)
    V, V̄    V(s, c)        with a Polyak target (tau)
    D       D(s, a, c)     dual critic: a variational estimate D̂ of KL(pi || beta) (BRAC)

Losses on a batch of transitions (s, a ~ beta, r, s', terminated) with contexts c, ã ~ pi(. | s, c):
    Q target  y = reward_scale * r + gamma * (1 - terminated) * V̄(s', c)     (truncation is not terminal)
    L_Q       = (Q1(s, a) - y)^2 + (Q2(s, a) - y)^2
    V target  = min_k Qk(s, ã) - log pi(ã | s)
    L_pi      = log pi(ã) - min_k Qk(s, ã) + clip(alpha, 0, alpha_max) * D̂(s, ã) + policy_reg (mu^2 + log_std^2)

Divergence (``divergence``):
    "kl"     D̂ = E_beta[-softplus D(s, a)] + E_pi[log(softplus D(s, ã) + 1e-8)] + 1   (BRAC's "kl" dual as
             CSRO computes it: a lower bound of KL(pi || beta), tight at softplus D = pi / beta)
             L_D = -D̂ + dual_penalty * E[max(|D(s, a_mix)| - 1, 0)^2],  a_mix = u a + (1 - u) ã, u ~ U(0, 1)
    "kl-exp" D̂ = E_pi[D(s, ã)] - E_beta[exp(D(s, a) - 1)],  L_D = -D̂  (the Fenchel dual; sessions 1-3)
    D takes ``dual_iters`` Adam steps per gradient step, each on a fresh ã (``dual_fresh_samples``); the samples
    of D and of the actor loss share one policy forward (pi is the same network throughout D's steps). With
    ``dual_batches = "fresh"`` steps 2..dual_iters train on RL batches of their own (same tasks and contexts),
    as CSRO's _optimize_c does, each with a policy sample at its own states.
Alpha (``alpha_optim``):
    "sgd"   alpha_raw <- alpha_raw + alpha_lr * (D̂ - target_divergence), alpha_lr = 1 (CSRO): a plain
            gradient step on alpha_raw * (target - D̂); clipped to [0, alpha_max] only where it is used.
    "adam"  Adam on alpha * (target - D̂), the stored value clipped (sessions 1-3: it moves ~alpha_lr a
            step whatever the divergence, so BRAC was in effect off).
The Q/V/pi losses use disjoint parameters (Q and D are frozen inside L_pi), so one backward of their
sum gives every network exactly its own gradient.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from tcmrl.nets import ensemble_mlp, mlp, polyak_, tanh_gaussian


class ActorCritic(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, latent: int, hidden: int, n_hidden: int,
                 alpha_init: float = 50.0):
        super().__init__()
        self.act_dim = act_dim
        self.policy = mlp(obs_dim + latent, 2 * act_dim, hidden, n_hidden, out_scale=1e-3)
        self.qf = ensemble_mlp(2, obs_dim + act_dim + latent, 1, hidden, n_hidden)
        self.vf = mlp(obs_dim + latent, 1, hidden, n_hidden)
        self.vf_target = copy.deepcopy(self.vf).requires_grad_(False)
        self.dual = mlp(obs_dim + act_dim + latent, 1, hidden, n_hidden)
        self.alpha = nn.Parameter(torch.tensor(float(alpha_init)))

    def rl_parameters(self):
        """Parameters trained by the main optimiser (policy, Q, V)."""
        return [*self.policy.parameters(), *self.qf.parameters(), *self.vf.parameters()]

    def pi_dist(self, sc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The policy's pre-tanh Gaussian (mean, log_std) at ``[s, c]``: its one network forward."""
        mean, log_std = self.policy(sc).chunk(2, dim=-1)
        return mean, log_std

    def pi(self, sc: torch.Tensor, deterministic: bool = False, generator=None, dist=None):
        """A sample of pi(. | s, c), its log-probability, mean and log_std; ``dist``: ``pi_dist(sc)`` if already
        computed (samples of one unchanged policy need one forward)."""
        mean, log_std = self.pi_dist(sc) if dist is None else dist
        a, logp = tanh_gaussian(mean, log_std, deterministic, generator)
        return a, logp, mean, log_std

    def q(self, sc: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = torch.cat([sc, a], -1)
        return self.qf(x.unsqueeze(0).expand(2, *x.shape)).squeeze(-1)  # (2, N)

    @torch.no_grad()
    def act(self, sc: torch.Tensor, deterministic: bool = False, generator=None) -> torch.Tensor:
        return self.pi(sc, deterministic, generator)[0]

    def losses(self, sc, a, r, sc2, terminated, cfg, brac: bool, generator=None,
               pi_out=None, sc_q=None) -> tuple[torch.Tensor, dict]:
        """Sum of L_Q, L_V and L_pi (each network receives only its own gradient); ``sc = [s, c]``.

        ``pi_out``: a policy sample ``self.pi(sc)`` already drawn this step (shared with the dual critic).
        ``sc_q``: ``[s, c]`` with a live c for L_Q alone (BASELINES.md E7: the critic trains the context).
        """
        with torch.no_grad():
            y = cfg.reward_scale * r + cfg.gamma * (1.0 - terminated) * self.vf_target(sc2).squeeze(-1)
        q_data = self.q(sc if sc_q is None else sc_q, a)
        loss_q = ((q_data - y) ** 2).mean(-1).sum()

        a_pi, logp, mean, log_std = pi_out if pi_out is not None else self.pi(sc, generator=generator)
        self.qf.requires_grad_(False)
        self.dual.requires_grad_(False)
        q_pi = self.q(sc, a_pi).min(0).values
        if brac and cfg.divergence == "kl":
            with torch.no_grad():
                beta_term = -F.softplus(self.dual(torch.cat([sc, a], -1)).squeeze(-1))
            div = beta_term + self._log_softplus(self.dual(torch.cat([sc, a_pi], -1)).squeeze(-1)) + 1.0
        elif brac:
            div = self.dual(torch.cat([sc, a_pi], -1)).squeeze(-1)
        self.qf.requires_grad_(True)
        self.dual.requires_grad_(True)

        v_target = (q_pi - logp).detach()
        loss_v = ((self.vf(sc).squeeze(-1) - v_target) ** 2).mean()
        loss_pi = (logp - q_pi).mean()
        logs = {}
        if brac:
            loss_pi = loss_pi + self.alpha_used(cfg).detach() * div.mean()
            if cfg.divergence == "kl":
                logs["divergence_pi"] = div.mean().detach()  # D̂ at this step's own policy sample
        loss_pi = loss_pi + cfg.policy_reg * ((mean ** 2).mean() + (log_std ** 2).mean())
        # 0-dim tensors, read back to the host only when logged (no device sync per step)
        logs.update({"loss_q": loss_q.detach() / 2, "loss_v": loss_v.detach(), "loss_pi": loss_pi.detach(),
                     "q_mean": q_data.mean().detach(), "log_pi": logp.mean().detach()})
        return loss_q + loss_v + loss_pi, logs

    @staticmethod
    def _log_softplus(x: torch.Tensor) -> torch.Tensor:
        return torch.log(F.softplus(x) + 1e-8)

    def alpha_used(self, cfg) -> torch.Tensor:
        """The alpha the policy loss uses: the stored value clipped to [0, alpha_max] (SPEC §7)."""
        return self.alpha.clamp(0.0, cfg.alpha_max)

    def dual_estimate(self, sc, a_beta, a_pi, form: str = "kl") -> torch.Tensor:
        """D̂ of KL(pi || beta) on a batch (a scalar); ``form`` as in the module docstring."""
        t_pi = self.dual(torch.cat([sc, a_pi], -1)).squeeze(-1)
        t_beta = self.dual(torch.cat([sc, a_beta], -1)).squeeze(-1)
        if form == "kl":
            return (-F.softplus(t_beta)).mean() + self._log_softplus(t_pi).mean() + 1.0
        if form == "kl-exp":
            return t_pi.mean() - torch.exp(t_beta - 1.0).mean()
        raise ValueError(f"unknown divergence form {form!r}")

    def dual_loss(self, sc, a_beta, a_pi, cfg, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
        """L_D = -D̂ (+ the "kl" output penalty, + BRAC's gradient penalty if ``dual_gp``); returns (L_D, D̂)."""
        est = self.dual_estimate(sc, a_beta, a_pi, cfg.divergence)
        loss = -est
        need_mix = (cfg.divergence == "kl" and cfg.dual_penalty > 0) or cfg.dual_gp > 0
        if need_mix:  # actions interpolated between beta's and pi's
            u = torch.rand(a_beta.shape[:-1] + (1,), generator=generator, device=a_beta.device)
            a_mix = (u * a_beta + (1 - u) * a_pi).requires_grad_(cfg.dual_gp > 0)
            out = self.dual(torch.cat([sc, a_mix], -1))
            if cfg.divergence == "kl" and cfg.dual_penalty > 0:  # keeps D's output on the scale of the target
                loss = loss + cfg.dual_penalty * (torch.relu(out.abs() - 1.0) ** 2).mean()
            if cfg.dual_gp > 0:
                (grad,) = torch.autograd.grad(out.sum(), a_mix, create_graph=True)
                loss = loss + cfg.dual_gp * (torch.relu(grad.norm(dim=-1) - 1.0) ** 2).mean()
        return loss, est.detach()

    def update_dual(self, sc, a_beta, cfg, opt, generator=None, a_pi=None, dist=None, extra=()) -> torch.Tensor:
        """``dual_iters`` steps of D; each draws a fresh policy sample unless ``a_pi`` is given, from ``dist``
        (``pi_dist(sc)``, detached) when given: D's steps leave the policy unchanged. ``extra``: the
        ``(sc, a_beta)`` of steps 2, 3, ... (``dual_batches = "fresh"``), each with a policy sample of its own
        states. Returns D̂ (of the last step)."""
        div = None
        for k in range(cfg.dual_iters):
            sc_k, a_beta_k, a_k, dist_k = sc, a_beta, a_pi, dist
            if 0 < k <= len(extra):
                (sc_k, a_beta_k), a_k, dist_k = extra[k - 1], None, None
            if a_k is None:
                with torch.no_grad():
                    a_k = self.pi(sc_k, generator=generator, dist=dist_k)[0]
            loss_d, div = self.dual_loss(sc_k, a_beta_k, a_k, cfg, generator)
            opt.zero_grad(set_to_none=True)
            loss_d.backward()
            opt.step()
        return div

    def adapt_alpha(self, div, cfg, opt=None) -> None:
        """Move alpha toward the target divergence (``alpha_optim``; ``opt`` is the Adam of the "adam" form)."""
        if cfg.alpha_optim == "sgd":
            with torch.no_grad():  # in float64 then rounded, as a Python float would be, without leaving the device
                div = torch.as_tensor(div, dtype=torch.float64, device=self.alpha.device)  # a tensor or a number
                self.alpha.add_(cfg.alpha_lr * (div - cfg.target_divergence))
            return
        loss_alpha = self.alpha * (cfg.target_divergence - div)
        opt.zero_grad(set_to_none=True)
        loss_alpha.backward()
        opt.step()
        with torch.no_grad():
            self.alpha.clamp_(0.0, cfg.alpha_max)

    def update_targets(self, tau: float) -> None:
        polyak_(self.vf_target, self.vf, tau)


def rl_inputs(rl: dict, c_task: torch.Tensor, grad_to_q: bool = False):
    """The RL batch (B, n, .) flattened to B * n rows with each task's context: ``[s, c]``, ``[s', c]`` (c
    detached), ``[s, c]`` with a live c for L_Q if ``grad_to_q`` (else None), a, r, terminated."""
    B, n = rl["obs"].shape[:2]
    c_live = c_task[:, None, :].expand(B, n, c_task.shape[-1])
    c_rl = c_live.detach()
    flat = lambda x: x.reshape(B * n, -1)  # noqa: E731
    sc, sc2 = flat(torch.cat([rl["obs"], c_rl], -1)), flat(torch.cat([rl["next_obs"], c_rl], -1))
    sc_q = flat(torch.cat([rl["obs"], c_live], -1)) if grad_to_q else None
    return sc, sc2, sc_q, flat(rl["act"]), rl["rew"].reshape(-1), rl["term"].reshape(-1)


class BRACSAC:
    """The backbone's whole update on one meta-batch (Algorithm 1, steps 4-5), around the main optimiser.

    ``losses`` trains the dual critic (its own optimiser, ``dual_iters`` steps) and returns the SAC losses
    for the main optimiser's backward; after the main step, ``after_step`` moves alpha toward the target
    divergence and the V target toward V. A second backbone (GENTLE's TD3+BC, BASELINES.md E9) is a class
    with the same three methods beside this one.
    """

    def __init__(self, ac: ActorCritic, cfg):
        from tcmrl.optim import Adam

        self.ac, self.cfg = ac, cfg
        self.opt_dual = Adam(ac.dual.parameters(), cfg.dual_lr)
        self.opt_alpha = Adam([ac.alpha], cfg.alpha_lr)

    def optimisers(self) -> dict:
        return {"opt_dual": self.opt_dual, "opt_alpha": self.opt_alpha}

    def state_dict(self) -> dict:
        return {}  # (its target V lives in the ActorCritic)

    def load_state_dict(self, st: dict) -> None:
        pass

    @torch.no_grad()
    def target_act(self, sc: torch.Tensor) -> torch.Tensor:
        """The deterministic action of the policy (BRAC-SAC keeps no target policy)."""
        return self.ac.act(sc, deterministic=True)

    def losses(self, rl: dict, c_task: torch.Tensor, generator: torch.Generator,
               grad_to_q: bool = False, dual_extra=(), heldout=None) -> tuple[torch.Tensor, dict]:
        """The SAC losses on the RL batch ``rl`` (B, n, .) with each task's context ``c_task`` (B, z).

        The RL losses never train the context, unless ``grad_to_q`` (E7: the method's ``rl_context``): then
        L_Q alone sees it live (CORRO's attention, ANOLE's embedding table), V, pi and D detached.
        ``dual_extra``: RL batches of the same tasks for D's later steps (``dual_batches = "fresh"``).
        ``heldout``: a batch of the same tasks from trajectories no loss trains on (``dual_holdout``): D̂ read there,
        after D's steps, with a fresh policy sample, is what alpha follows (``divergence_heldout``)."""
        cfg, ac = self.cfg, self.ac
        sc, sc2, sc_q, a, r, term = rl_inputs(rl, c_task, grad_to_q)
        extra = [(x[0], x[3]) for x in (rl_inputs(b, c_task) for b in dual_extra)]
        logs, pi_out = {}, None
        self._div = None
        if cfg.brac or cfg.train_dual_without_brac:
            dist = ac.pi_dist(sc)  # one policy forward serves every sample of this step: D's steps leave pi as it is
            if cfg.dual_fresh_samples:
                self._div = ac.update_dual(sc, a, cfg, self.opt_dual, generator, dist=tuple(x.detach() for x in dist),
                                           extra=extra)
                pi_out = ac.pi(sc, generator=generator, dist=dist)  # drawn after D's samples, as the actor's own
            else:  # one policy sample serves D and the actor loss (sessions 1-3)
                pi_out = ac.pi(sc, generator=generator, dist=dist)
                self._div = ac.update_dual(sc, a, cfg, self.opt_dual, generator, a_pi=pi_out[0].detach(), extra=extra)
            logs["divergence"] = self._div
        loss, rl_logs = ac.losses(sc, a, r, sc2, term, cfg, cfg.brac, generator, pi_out, sc_q)
        logs.update(rl_logs)
        if heldout is not None:
            with torch.no_grad():
                sc_h, _, _, a_h, _, _ = rl_inputs(heldout, c_task)
                logs["divergence_heldout"] = ac.dual_estimate(sc_h, a_h, ac.pi(sc_h, generator=generator)[0],
                                                              cfg.divergence)
        return loss, logs

    def after_step(self, logs: dict) -> None:
        cfg = self.cfg
        if cfg.brac:  # alpha rises when the divergence exceeds its target
            # "kl": D̂ at the actor's own sample, after D's steps (CSRO); "kl-exp": the dual loop's last D̂;
            # dual_holdout > 0: D̂ on trajectories D never trains on, either form
            self.ac.adapt_alpha(logs.get("divergence_heldout", logs.get("divergence_pi", self._div)), cfg,
                                self.opt_alpha)
            logs["alpha"] = self.ac.alpha_used(cfg).detach()
        self.ac.update_targets(cfg.tau)
