"""The BRAC-SAC backbone as SPEC §7 states it: the plain alpha step, the "kl" dual estimate with its
output penalty (checked on a 1-D case with a known KL), fresh policy samples, bounded contexts."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from tcmrl.config import LEGACY_VALUES, load_config, make_train_config
from tcmrl.errors import ConfigError
from tcmrl.nets import ContextEncoder
from tcmrl.rl import ActorCritic


def _ac(**kw):
    cfg = make_train_config("cheetah-vel", "tcmrl", preset="tiny", **kw)
    return ActorCritic(1, 1, 0, 16, 1, cfg.alpha_init), cfg


def test_alpha_plain_step_by_hand_and_clip_where_used():
    ac, cfg = _ac(alpha_init=10.0, alpha_max=100.0)
    assert cfg.alpha_optim == "sgd" and cfg.alpha_lr == 1.0 and cfg.target_divergence == 0.05
    ac.adapt_alpha(0.30, cfg)  # 10 + 1 * (0.30 - 0.05)
    assert ac.alpha.item() == pytest.approx(10.25)
    ac.adapt_alpha(0.0, cfg)  # 10.25 + (0 - 0.05)
    assert ac.alpha.item() == pytest.approx(10.20)
    # the stored value is not clipped; the value the policy loss uses is
    with torch.no_grad():
        ac.alpha.fill_(-3.0)
    assert ac.alpha_used(cfg).item() == 0.0 and ac.alpha.item() == -3.0
    with torch.no_grad():
        ac.alpha.fill_(250.0)
    assert ac.alpha_used(cfg).item() == 100.0
    ac.adapt_alpha(0.05, cfg)  # at the target: no move
    assert ac.alpha.item() == 250.0


def test_alpha_adam_form_moves_about_lr_per_step():
    ac, cfg = _ac(alpha_init=50.0, alpha_optim="adam", alpha_lr=1e-3)
    from tcmrl.optim import Adam

    opt = Adam([ac.alpha], cfg.alpha_lr)
    for _ in range(10):
        ac.adapt_alpha(0.5, cfg, opt)  # far above the target, yet alpha moves ~1e-3 a step
    assert ac.alpha.item() == pytest.approx(50.0 + 10 * 1e-3, abs=2e-4)


class _RatioCritic(nn.Module):
    """A dual 'critic' on the last input column (the action) that outputs a known function."""

    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, x):
        return self.fn(x[..., -1:])


def _gauss_logpdf(a, mu, sd):
    return -0.5 * ((a - mu) / sd) ** 2 - math.log(sd) - 0.5 * math.log(2 * math.pi)


# pi = N(0.3, 0.8), beta = N(0, 1): KL(pi || beta) = log(1/0.8) + (0.8^2 + 0.3^2) / 2 - 1/2
MU_P, SD_P, MU_B, SD_B = 0.3, 0.8, 0.0, 1.0
KL = math.log(SD_B / SD_P) + (SD_P ** 2 + (MU_P - MU_B) ** 2) / (2 * SD_B ** 2) - 0.5


def _samples(n=400_000, seed=0):
    g = torch.Generator().manual_seed(seed)
    a_pi = MU_P + SD_P * torch.randn(n, 1, generator=g, dtype=torch.float64)
    a_b = MU_B + SD_B * torch.randn(n, 1, generator=g, dtype=torch.float64)
    return torch.zeros(n, 1, dtype=torch.float64), a_b, a_pi


@pytest.mark.parametrize("form", ["kl", "kl-exp"])
def test_dual_estimate_is_the_kl_at_the_optimal_critic(form):
    """At its optimum the estimate equals KL(pi || beta): softplus D = pi / beta ("kl"), D = 1 + log pi/beta."""
    log_ratio = lambda a: _gauss_logpdf(a, MU_P, SD_P) - _gauss_logpdf(a, MU_B, SD_B)  # noqa: E731
    if form == "kl":  # softplus^-1(r) = log(expm1(r))
        fn = lambda a: torch.log(torch.expm1(log_ratio(a).exp()))  # noqa: E731
    else:
        fn = lambda a: 1.0 + log_ratio(a)  # noqa: E731
    ac = ActorCritic(1, 1, 0, 8, 1).double()
    ac.dual = _RatioCritic(fn)
    sc, a_b, a_pi = _samples()
    est = ac.dual_estimate(sc, a_b, a_pi, form).item()
    assert est == pytest.approx(KL, abs=0.01)  # Monte Carlo error ~2e-3 at 4e5 samples
    # any other critic gives less (a lower bound): here the optimum shifted
    ac.dual = _RatioCritic(lambda a: fn(a) + 0.3)
    assert ac.dual_estimate(sc, a_b, a_pi, form).item() < est


def test_dual_training_reaches_the_kl_and_penalty_by_hand():
    torch.manual_seed(0)
    ac = ActorCritic(1, 1, 0, 32, 2).double()
    cfg = make_train_config("cheetah-vel", "tcmrl", preset="tiny", dual_penalty=0.0)
    opt = torch.optim.Adam(ac.dual.parameters(), 3e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(600):
        sc, a_b, a_pi = _samples(2048, seed=int(torch.randint(1 << 30, (1,), generator=g)))
        loss, _ = ac.dual_loss(sc, a_b, a_pi, cfg, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    sc, a_b, a_pi = _samples(200_000, seed=7)
    assert ac.dual_estimate(sc, a_b, a_pi, "kl").item() == pytest.approx(KL, abs=0.02)
    # the output penalty: D = 3 everywhere -> 5 * (3 - 1)^2 = 20 on top of -D̂
    ac.dual = _RatioCritic(lambda a: torch.full_like(a, 3.0))
    pen = make_train_config("cheetah-vel", "tcmrl", preset="tiny")
    loss, est = ac.dual_loss(*_samples(64), pen, g)
    assert pen.dual_penalty == 5.0
    assert (loss + est).item() == pytest.approx(20.0)


def test_fresh_policy_sample_for_each_dual_step(monkeypatch):
    ac, cfg = _ac(dual_iters=3)
    calls = []
    orig = ac.pi
    monkeypatch.setattr(ac, "pi", lambda *a, **k: calls.append(1) or orig(*a, **k))
    sc, a = torch.randn(32, 1), torch.rand(32, 1) * 2 - 1
    ac.update_dual(sc, a, cfg, torch.optim.Adam(ac.dual.parameters(), 1e-4))
    assert len(calls) == 3
    calls.clear()
    ac.update_dual(sc, a, cfg, torch.optim.Adam(ac.dual.parameters(), 1e-4), a_pi=torch.zeros(32, 1))
    assert not calls  # the shared-sample form (sessions 1-3) draws none


def _hand_dual_steps(ref, batches, c_task, cfg, g):
    """D's steps written out, one per RL batch, each on a policy sample at its states (one forward a sample, as
    sessions 4-13 ran it): the reference the backbone's update_dual is held to. Returns the last D̂."""
    from tcmrl.optim import Adam
    from tcmrl.rl.brac_sac import rl_inputs

    opt = Adam(ref.dual.parameters(), cfg.dual_lr)
    for b in batches:
        sc_k, _, _, a_k, _, _ = rl_inputs(b, c_task)
        with torch.no_grad():
            pi_k = ref.pi(sc_k, generator=g)[0]
        loss_d, div = ref.dual_loss(sc_k, a_k, pi_k, cfg, g)
        opt.zero_grad()
        loss_d.backward()
        opt.step()
    return div


def test_one_policy_forward_per_step_same_numbers_as_a_forward_per_sample():
    """The dual critic's fresh samples and the actor's share one forward of the policy network (it does not
    change during D's steps): D's parameters and the SAC losses equal, bit for bit, those of the form that ran
    the policy once per sample (sessions 4-13), which is written out here as the reference."""
    import copy

    from tcmrl.rl import BRACSAC
    from tcmrl.rl.brac_sac import rl_inputs

    cfg = make_train_config("cheetah-vel", "tcmrl", preset="tiny", dual_iters=3)
    assert cfg.dual_fresh_samples and cfg.brac and cfg.divergence == "kl"
    torch.manual_seed(0)
    B, n, obs, act, z = 3, 8, 5, 2, 4
    rl = {"obs": torch.randn(B, n, obs), "next_obs": torch.randn(B, n, obs), "act": torch.rand(B, n, act) * 2 - 1,
          "rew": torch.randn(B, n), "term": (torch.rand(B, n) < 0.1).float()}
    c_task = torch.tanh(torch.randn(B, z))
    ac = ActorCritic(obs, act, z, 16, 2, cfg.alpha_init)
    ref = copy.deepcopy(ac)

    forwards = []
    ac.policy.register_forward_hook(lambda *_: forwards.append(1))
    g = torch.Generator().manual_seed(3)
    loss, logs = BRACSAC(ac, cfg).losses(rl, c_task, g)
    assert len(forwards) == 1  # was 1 + dual_iters

    g_ref = torch.Generator().manual_seed(3)
    div = _hand_dual_steps(ref, [rl] * cfg.dual_iters, c_task, cfg, g_ref)
    sc, sc2, _, a, r, term = rl_inputs(rl, c_task)
    loss_ref, logs_ref = ref.losses(sc, a, r, sc2, term, cfg, True, g_ref)
    assert loss.item() == loss_ref.item() and logs["divergence"].item() == div.item()
    assert {k: v.item() for k, v in logs_ref.items()} == {k: logs[k].item() for k in logs_ref}
    for p, q in zip(ac.dual.parameters(), ref.dual.parameters()):
        assert torch.equal(p, q)
    loss.backward()
    loss_ref.backward()
    for p, q in zip(ac.policy.parameters(), ref.policy.parameters()):
        assert torch.equal(p.grad, q.grad)


def test_fresh_dual_batches_train_d_on_each_batch_in_turn():
    """``dual_batches = "fresh"`` (CSRO's _optimize_c): D's step k trains on RL batch k (the step's own, then
    the extra ones, same tasks and contexts), each with a policy sample at its own states, as a hand loop does;
    the SAC losses stay on the step's batch. "same" ignores nothing it is given: without extra batches the two
    forms are one."""
    import copy

    from tcmrl.rl import BRACSAC
    from tcmrl.rl.brac_sac import rl_inputs

    cfg = make_train_config("cheetah-vel", "tcmrl", preset="tiny", dual_iters=3, dual_batches="fresh")
    torch.manual_seed(1)
    B, n, obs, act, z = 3, 8, 5, 2, 4

    def batch():
        return {"obs": torch.randn(B, n, obs), "next_obs": torch.randn(B, n, obs),
                "act": torch.rand(B, n, act) * 2 - 1, "rew": torch.randn(B, n),
                "term": (torch.rand(B, n) < 0.1).float()}

    rl, extra = batch(), [batch(), batch()]
    c_task = torch.tanh(torch.randn(B, z))
    ac = ActorCritic(obs, act, z, 16, 2, cfg.alpha_init)
    ref = copy.deepcopy(ac)
    g = torch.Generator().manual_seed(3)
    loss, logs = BRACSAC(ac, cfg).losses(rl, c_task, g, dual_extra=extra)

    g_ref = torch.Generator().manual_seed(3)
    div = _hand_dual_steps(ref, [rl, *extra], c_task, cfg, g_ref)
    sc, sc2, _, a, r, term = rl_inputs(rl, c_task)
    loss_ref, _ = ref.losses(sc, a, r, sc2, term, cfg, True, g_ref)
    for p, q in zip(ac.dual.parameters(), ref.dual.parameters()):
        assert torch.equal(p, q)
    assert loss.item() == loss_ref.item() and logs["divergence"].item() == div.item()
    # the same D steps on the step's batch only (the "same" form) end elsewhere
    same = copy.deepcopy(ref)
    BRACSAC(same, cfg).losses(rl, c_task, torch.Generator().manual_seed(3))
    assert not all(torch.equal(p, q) for p, q in zip(same.dual.parameters(), ac.dual.parameters()))
    with pytest.raises(ConfigError, match="dual_batches"):
        make_train_config("cheetah-vel", "tcmrl", dual_batches="new")


def test_encoder_output_bounded_and_sizes_configurable():
    cfg = make_train_config("point-robot", "tcmrl", enc_hidden=200, enc_layers=3)
    enc = ContextEncoder.from_config(cfg, 2, 2)
    lin = [m for m in enc.net if isinstance(m, nn.Linear)]
    assert [m.out_features for m in lin] == [200, 200, 200, cfg.latent]
    x = [torch.randn(50, d) * 100 for d in (2, 2, 1, 2)]
    assert enc(*x).abs().max() <= 1.0
    enc_lin = ContextEncoder.from_config(make_train_config("point-robot", "tcmrl", enc_out="linear"), 2, 2)
    assert len([m for m in enc_lin.net if isinstance(m, nn.Linear)]) == cfg.n_hidden + 1  # 0 = follow the RL nets
    assert enc_lin(*x).abs().max() > 1.0
    with pytest.raises(ConfigError, match="enc_out"):
        make_train_config("point-robot", "tcmrl", enc_out="relu")


def test_defaults_per_method_and_legacy_configs(tmp_path):
    focal = make_train_config("point-robot", "focal")
    tc = make_train_config("point-robot", "tcmrl")
    assert (focal.m.dm_form, focal.m.w_dm) == ("code", 10.0)
    assert (tc.m.dm_form, tc.m.dm_agg, tc.m.w_dm) == ("paper", "separate", 1.0)
    assert make_train_config("point-robot", "focal", w_dm=2.0).m.w_dm == 2.0  # overrides win
    # a flat config.json of sessions 1-4 (no method block, no variant), saved before these fields existed,
    # keeps the behaviour it was trained with, and its variant is recovered from its switches
    new = json.loads(make_train_config("point-robot", "tcmrl", variant="no-cycl").to_json())
    block = new.pop("method_config")
    raw = {k: v for k, v in {**new, **block}.items() if k not in LEGACY_VALUES}
    raw.pop("variant")
    raw["alpha_lr"] = 1e-3
    path = tmp_path / "config.json"
    path.write_text(json.dumps(raw))
    old = load_config(str(path))
    assert (old.alpha_optim, old.divergence, old.enc_out, old.m.dm_agg, old.dual_fresh_samples) == (
        "adam", "kl-exp", "linear", "pooled", False)
    assert old.variant == "no-cycl" and old.m.w_cycl == 0.0 and old.m.K == 16
    # a flat FOCAL config held TCMRL's fields too: they are dropped, not refused
    raw.update(method="focal", w_cycl=1.0)
    path.write_text(json.dumps(raw))
    old = load_config(str(path))
    assert old.method == "focal" and old.variant == "full" and not hasattr(old.m, "K")
    assert np.isclose(old.alpha_lr, 1e-3)


def test_brac_step_logs_divergence_and_alpha_moves_by_the_rule(tmp_path):
    from tcmrl.data import collect
    from tcmrl.train import Trainer

    data = collect("cheetah-vel", "quick", out_dir=str(tmp_path / "d"), progress=False, total_steps=60,
                   random_steps=60, update_after=60, checkpoint_every=60, keep_from=60, keep_to=60, n_traj=2)
    cfg = make_train_config("cheetah-vel", "tcmrl", preset="tiny", data=data, steps=3, alpha_init=50.0)
    tr = Trainer(cfg, str(tmp_path / "r"))
    a0 = tr.ac.alpha.item()
    logs = tr.train_step()
    assert {"divergence", "divergence_pi", "alpha"} <= set(logs)
    assert logs["alpha"] == pytest.approx(a0 + logs["divergence_pi"] - 0.05, rel=1e-5)


def test_dual_holdout_keeps_trajectories_from_every_loss_and_alpha_follows_their_divergence(tmp_path):
    """dual_holdout: a random share of each training task's trajectories leaves the training data (the same split
    for the same seed, another for another seed; together the whole data, in data order), and alpha's step reads D̂
    on a batch of them: alpha = alpha_0 + D̂_heldout - target, while divergence_pi is still logged."""
    from tcmrl.data import collect
    from tcmrl.data.sampler import TaskData
    from tcmrl.train import Trainer

    data = collect("cheetah-vel", "quick", out_dir=str(tmp_path / "d"), progress=False, total_steps=60,
                   random_steps=60, update_after=60, checkpoint_every=30, keep_from=30, keep_to=60, n_traj=2)
    cfg = make_train_config("cheetah-vel", "tcmrl", preset="tiny", data=data, steps=3, alpha_init=50.0,
                            dual_holdout=0.3)
    tr = Trainer(cfg, str(tmp_path / "r"))
    from tcmrl.data import load

    full = TaskData.from_dataset(load(data))
    assert (full.counts == 4).all() and (tr.data.counts == 3).all() and (tr.heldout.counts == 1).all()
    per = lambda d: d.packed.reshape(d.n_tasks, d.max_traj, d.horizon, -1)  # noqa: E731 (one row per trajectory)
    kept, held, whole = per(tr.data), per(tr.heldout), per(full)
    for k in range(full.n_tasks):
        both = [*kept[k, :3], *held[k, :1]]
        match = [[j for j in range(4) if np.array_equal(x, whole[k, j])] for x in both]
        assert sorted(m[0] for m in match) == [0, 1, 2, 3], k  # disjoint and covering: each a trajectory of k
        assert [m[0] for m in match[:3]] == sorted(m[0] for m in match[:3])  # kept in data order
    other = Trainer(make_train_config("cheetah-vel", "tcmrl", preset="tiny", data=data, steps=3, dual_holdout=0.3,
                                      seed=5), str(tmp_path / "r5"))
    assert np.array_equal(Trainer(cfg, str(tmp_path / "r2")).heldout.packed, tr.heldout.packed)
    assert not np.array_equal(other.heldout.packed, tr.heldout.packed)
    a0 = tr.ac.alpha.item()
    logs = tr.train_step()
    assert {"divergence_heldout", "divergence_pi", "alpha"} <= set(logs)
    assert logs["divergence_heldout"] != logs["divergence_pi"]
    assert logs["alpha"] == pytest.approx(a0 + logs["divergence_heldout"] - 0.05, rel=1e-5)
    for bad, msg in ((dict(dual_holdout=1.0), "must be in \\[0, 1\\)"),
                     (dict(dual_holdout=0.2, brac=False), "without BRAC")):
        with pytest.raises(ConfigError, match=f"'dual_holdout'.*{msg}"):
            make_train_config("cheetah-vel", "tcmrl", preset="tiny", data=data, **bad)
    one = collect("cheetah-vel", "quick", out_dir=str(tmp_path / "d1"), progress=False, total_steps=60,
                  random_steps=60, update_after=60, checkpoint_every=60, keep_from=60, keep_to=60, n_traj=1)
    with pytest.raises(ConfigError, match="'dual_holdout' = 0.3: .*2 trajectories"):
        Trainer(dataclasses.replace(cfg, data=one), str(tmp_path / "r1"))


def _dual_bias_probe():
    import importlib.util
    import os

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts", "dual_bias_probe.py")
    spec = importlib.util.spec_from_file_location("dual_bias_probe", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_dual_bias_probe_policy_has_the_kl_it_is_built_with():
    """scripts/dual_bias_probe.py: pi's KL from beta, by Monte Carlo over both Gaussians' log-densities at pi's
    pre-tanh samples (the tanh's Jacobian cancels), is the --kl asked for; a finite data set keeps beta's actions."""
    mod = _dual_bias_probe()
    for kl in (0.0, 0.05, 0.4):
        probe = mod.Probe(5, 3, 4, tasks=6, states_per_task=500, pairs=0, kl=kl, std=0.37, seed=1)
        sc, a_beta, (mean, log_std), fresh = probe.batch(6, 500)
        u = mean + log_std.exp() * torch.randn(mean.shape, generator=torch.Generator().manual_seed(2))
        beta_mean = probe.beta_mean(sc)
        log_n = lambda m: (-0.5 * ((u - m) / log_std.exp()) ** 2).sum(-1)  # noqa: E731 (equal stds, constants cancel)
        assert (log_n(mean) - log_n(beta_mean)).mean().item() == pytest.approx(kl, abs=0.02)
        assert sc.shape == (3000, 9) and a_beta.shape == fresh.shape == (3000, 3) and a_beta.abs().max() < 1
    fixed = mod.Probe(5, 3, 4, tasks=6, states_per_task=500, pairs=600, kl=0.0, std=0.37, seed=1)
    assert fixed.fixed.shape == (6, 100, 3)
    _, a_data, _, a_new = fixed.batch(6, 50)  # the data set's actions, and new ones of beta at the same states
    assert all(any(torch.equal(a, b) for b in fixed.fixed.reshape(-1, 3)) for a in a_data[:20])
    assert not torch.equal(a_data, a_new)
    with pytest.raises(ValueError, match="--pairs"):
        mod.Probe(5, 3, 4, tasks=6, states_per_task=50, pairs=600, kl=0.0, std=0.37, seed=1)


def test_dual_bias_probe_orders_known_divergences():
    """The backbone's dual critic, trained as update_dual trains it, reports a larger D̂ for a larger known KL."""
    import argparse

    mod = _dual_bias_probe()
    base = dict(obs_dim=3, act_dim=2, latent=2, std=0.37, pairs=0, tasks=4, states_per_task=200, steps=300,
                every=100, meta_batch=4, rl_batch=64, hidden=32, n_hidden=2, dual_lr=1e-3, dual_iters=3,
                dual_penalty=5.0, seed=0)
    near = mod.run(argparse.Namespace(**base, kl=0.0))[-1]
    far = mod.run(argparse.Namespace(**base, kl=1.0))[-1]
    assert far[1] > near[1] + 0.1 and math.isnan(near[2]), (near, far)  # (no data set: no second reading)
    fixed = mod.run(argparse.Namespace(**{**base, "pairs": 400, "steps": 100}, kl=1.0))[-1]
    assert fixed[2] > 0.1 and abs(fixed[1] - fixed[2]) < 0.2, fixed  # both readings see the policy's shift
