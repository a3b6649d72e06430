"""Meta-training and meta-testing: shared harness for every method, resume, CLI, learning."""

import dataclasses
import json
import os
import shutil
import statistics
import subprocess
import sys

import numpy as np
import pytest
import torch

from tcmrl.config import make_train_config
from tcmrl.data import collect
from tcmrl.errors import ConfigError
from tcmrl.methods import METHODS
from tcmrl.nets import bf16_matmul_supported, matmul_precision
from tcmrl.train import Trainer


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    return collect("point-robot", "quick", out_dir=str(tmp_path_factory.mktemp("d")), progress=False)


def _cfg(data, method="tcmrl", **kw):
    return make_train_config("point-robot", method, preset="tiny", data=data, **{"steps": 30, **kw})


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_trains_and_checkpoints(method, data_file, tmp_path):
    tr = Trainer(_cfg(data_file, method), str(tmp_path / "run"))
    before = {k: v.clone() for k, v in tr.encoder.state_dict().items()}
    logs = tr.train_step()
    assert logs and all(np.isfinite(v) for v in logs.values())
    learned = any(not torch.equal(before[k], v) for k, v in tr.encoder.state_dict().items())
    assert learned == tr.method.encoder_trained_by_loss  # the encoder learns from the method's loss, or never
    # every trainable parameter is in an optimiser (the rlkit forks left W out of theirs); the private modules of
    # a method that pretrains get theirs in ``pretrain`` (tested with the method)
    own = [o for o in vars(tr.method).values() if hasattr(o, "param_groups")]  # a method's own optimisers (E6)
    in_opt = {id(p) for o in (tr.opt, tr.opt_dual, tr.opt_alpha, *own) for g in o.param_groups for p in g["params"]}
    if tr.method.needs_pretraining():
        in_opt |= {id(p) for p in tr.method.private_parameters()}
    for mod in (tr.encoder, tr.method, tr.ac):
        for name, p in mod.named_parameters():
            if p.requires_grad:
                assert id(p) in in_opt, name
    tr.fit(progress=False)
    st = torch.load(os.path.join(tmp_path, "run", "checkpoint.pt"), weights_only=True)
    assert st["step"] == 30
    saved = json.load(open(tmp_path / "run" / "config.json"))
    assert saved["method"] == method and saved["steps"] == 30


@pytest.mark.parametrize("gp", [0.0, 5.0])
def test_brac_dual_critic_and_alpha(data_file, tmp_path, gp):
    tr = Trainer(_cfg(data_file, brac=True, dual_gp=gp, alpha_init=10.0, alpha_lr=0.5), str(tmp_path / f"b{gp}"))
    dual_before = [p.clone() for p in tr.ac.dual.parameters()]
    logs = [tr.train_step() for _ in range(3)]
    assert all(np.isfinite(v) for lg in logs for v in lg.values())
    assert {"divergence", "alpha"} <= set(logs[-1]) and logs[-1]["alpha"] != 10.0
    assert 0.0 <= logs[-1]["alpha"] <= tr.cfg.alpha_max
    assert any(not torch.equal(a, b) for a, b in zip(dual_before, tr.ac.dual.parameters()))


def test_tcmrl_logs_label_case_frequencies(data_file, tmp_path):
    tr = Trainer(_cfg(data_file, meta_batch=6), str(tmp_path / "r"))
    logs = tr.train_step()
    for case in ("all_equal", "two_equal", "all_distinct"):
        assert 0.2 < logs[f"cm_case_{case}"] < 0.5
    assert {"L_r", "L_s", "L_Cm", "L_For", "L_Back", "L_Inv", "L_Dm"} <= set(logs)


def test_bounded_cm_forms_log_eq9_beside_their_own_loss(data_file, tmp_path):
    """A run with a bounded ``cm_form`` also logs Eq. 9's L_Cm (``L_Cm_eq9``): on the first step (same seed, weights
    and draws) it is the default run's L_Cm; Huber with a delta above every residual is Eq. 9 itself."""
    base = Trainer(_cfg(data_file, meta_batch=6), str(tmp_path / "sq")).train_step()
    hub = Trainer(_cfg(data_file, meta_batch=6, cm_form="huber", cm_huber_delta=1e6), str(tmp_path / "h")).train_step()
    dist = Trainer(_cfg(data_file, meta_batch=6, cm_form="distance"), str(tmp_path / "d")).train_step()
    assert "L_Cm_eq9" not in base and base["L_Cm"] > 0
    assert hub["L_Cm_eq9"] == base["L_Cm"] == dist["L_Cm_eq9"]
    assert hub["L_Cm"] == pytest.approx(base["L_Cm"], rel=1e-5) and dist["L_Cm"] != pytest.approx(base["L_Cm"])


def test_ablation_switches_remove_losses(data_file, tmp_path):
    from tcmrl.methods import get_method

    VARIANTS = get_method("tcmrl").variants

    for variant, missing in [("no-cm", {"L_Cm"}), ("no-cycl", {"L_For", "L_Back", "L_Inv"})]:
        cfg = make_train_config("point-robot", "tcmrl", preset="tiny", variant=variant, data=data_file)
        logs = Trainer(cfg, str(tmp_path / variant)).train_step()
        assert not (missing & set(logs)), variant
    cfg = make_train_config("point-robot", "tcmrl", preset="tiny", variant="only-inv", data=data_file)
    logs = Trainer(cfg, str(tmp_path / "oi")).train_step()
    assert logs["L_For"] == 0 and logs["L_Back"] == 0 and logs["L_Inv"] > 0
    assert set(VARIANTS) >= {"no-for", "no-back", "no-inv", "only-for", "only-back"}


needs_bf16 = pytest.mark.skipif(not bf16_matmul_supported(), reason="no bf16 matmul units on this CPU")


@pytest.mark.parametrize("precision,brac,dual_batches", [("ieee", False, "same"), ("ieee", True, "same"),
                                                         ("ieee", True, "fresh"),
                                                         pytest.param("bf16", False, "same", marks=needs_bf16)])
def test_resume_gives_identical_results(data_file, tmp_path, precision, brac, dual_batches):
    # brac=True: the dual critic, its fresh policy samples, its penalty's mixing draws and alpha resume too;
    # "fresh": and the RL batches of D's later steps (drawn from the trainer's generator)
    cfg = lambda steps: _cfg(data_file, steps=steps, checkpoint_every=20, matmul_precision=precision,  # noqa: E731
                             brac=brac, dual_batches=dual_batches)
    full = Trainer(cfg(40), str(tmp_path / "full"))
    full.fit(progress=False)
    part = Trainer(cfg(40), str(tmp_path / "part"))
    part.fit(stop_at=27, progress=False)  # an interrupted run stops wherever it is (here at step 27)
    # A kill between checkpoints leaves only the step-20 checkpoint: build exactly that state, then resume.
    part2 = Trainer(cfg(20), str(tmp_path / "part2"))
    part2.fit(progress=False)
    resumed = Trainer(cfg(40), str(tmp_path / "part2"), resume=True)
    assert resumed.step == 20
    resumed.fit(progress=False)
    if brac:
        assert full.ac.alpha.item() != full.cfg.alpha_init
    for a, b in [(full.encoder, resumed.encoder), (full.ac, resumed.ac), (full.method, resumed.method)]:
        for (k, v), (_, w) in zip(a.state_dict().items(), b.state_dict().items()):
            assert torch.equal(v, w), k
    lines = lambda p: [json.loads(x) for x in open(p / "metrics.jsonl")]  # noqa: E731
    fa, fb = lines(tmp_path / "full"), lines(tmp_path / "part2")
    assert [r["step"] for r in fa] == [r["step"] for r in fb]
    assert [r["loss_q"] for r in fa] == [r["loss_q"] for r in fb]
    assert part.step == 27


def test_fresh_dual_batches_are_drawn_for_the_step_tasks(data_file, tmp_path, monkeypatch):
    """``dual_batches = "fresh"``: each step hands the backbone dual_iters - 1 more RL batches of the step's
    tasks (their rows of the data), shaped as its own; "same" hands none."""
    for mode, n_extra in (("fresh", 2), ("same", 0)):
        tr = Trainer(_cfg(data_file, steps=1, brac=True, dual_iters=3, dual_batches=mode), str(tmp_path / mode))
        seen, orig = [], tr.backbone.losses

        def spy(rl, c, g, grad_to_q=False, dual_extra=()):
            seen.append((rl, list(dual_extra)))
            return orig(rl, c, g, grad_to_q, dual_extra=dual_extra)

        rows, sample = [], tr.data.sample_transitions
        monkeypatch.setattr(tr.backbone, "losses", spy)
        monkeypatch.setattr(tr.data, "sample_transitions", lambda r, *a: rows.append(list(r)) or sample(r, *a))
        tr.train_step()
        rl, extra = seen[0]
        assert len(extra) == n_extra and len(rows) == 1 + n_extra
        assert all(r == rows[0] for r in rows)  # the step's tasks, in its order
        for b in extra:
            assert {k: v.shape for k, v in b.items()} == {k: v.shape for k, v in rl.items()}
            assert not torch.equal(b["obs"], rl["obs"])


def test_resume_may_change_the_runtime_fields(data_file, tmp_path):
    """``checkpoint_every`` (like ``steps`` and ``device``) is how a run executes, not what it computes: a run
    resumed by ``train_and_evaluate`` with a denser cadence checkpoints at it and ends bit-identical to an
    uninterrupted run; a field that changes the computation is refused on resume."""
    from tcmrl.agent import read_checkpoint
    from tcmrl.train import train_and_evaluate

    cfg = lambda steps, every, log=5: _cfg(data_file, steps=steps, checkpoint_every=every, log_every=log,  # noqa: E731
                                           eval_every=0)
    full = Trainer(cfg(30, 20), str(tmp_path / "full"))
    full.fit(progress=False)
    run = str(tmp_path / "part")
    Trainer(cfg(30, 20), run).fit(stop_at=20, progress=False)
    resumed = Trainer(cfg(30, 5), run, resume=True)
    resumed.fit(stop_at=27, progress=False)
    assert read_checkpoint(run)["step"] == 27 and resumed.cfg.checkpoint_every == 5
    train_and_evaluate(cfg(30, 5), run, offline=False)  # resumes from 27, with the requested cadence
    assert json.load(open(os.path.join(run, "config.json")))["checkpoint_every"] == 5
    final = Trainer(cfg(30, 5), run, resume=True, read_only=True)
    assert final.step == 30
    for (k, v), (_, w) in zip(full.ac.state_dict().items(), final.ac.state_dict().items()):
        assert torch.equal(v, w), k
    with pytest.raises(ConfigError, match="must be a multiple of 'log_every' = 5"):  # the run's own log_every
        train_and_evaluate(cfg(40, 3, log=1), run, offline=False)
    with pytest.raises(ConfigError, match=r"different config \(fields \['lr'\]\)"):
        Trainer(_cfg(data_file, steps=30, checkpoint_every=5, log_every=5, eval_every=0, lr=1e-3), run, resume=True)


def test_kept_checkpoints_hold_their_step_and_resume_as_the_run_did(data_file, tmp_path):
    """``keep_every`` keeps checkpoints/step-N.pt at those steps, through a resume that turns it on (a runtime
    field); a kept file is the run's state at N (a copy of the run resumed from it ends bit-identical to the
    run), later checkpoints do not change it; a value that is no multiple of checkpoint_every is refused."""
    from tcmrl.agent import read_checkpoint
    from tcmrl.train import train_and_evaluate

    cfg = lambda keep: _cfg(data_file, steps=30, checkpoint_every=5, log_every=5, eval_every=0,  # noqa: E731
                            keep_every=keep)
    run = str(tmp_path / "run")
    Trainer(cfg(0), run).fit(stop_at=10, progress=False)
    assert not os.path.exists(os.path.join(run, "checkpoints"))
    train_and_evaluate(cfg(10), run, offline=False)  # turned on at the resume
    kept = sorted(os.listdir(os.path.join(run, "checkpoints")))
    assert kept == ["step-0000020.pt", "step-0000030.pt"]
    at20 = torch.load(os.path.join(run, "checkpoints", kept[0]), weights_only=True)
    assert at20["step"] == 20 and read_checkpoint(run)["step"] == 30
    copy = str(tmp_path / "copy")
    os.makedirs(copy)
    for f in ("config.json", "split.json", "run.json"):
        shutil.copy(os.path.join(run, f), os.path.join(copy, f))
    shutil.copy(os.path.join(run, "checkpoints", kept[0]), os.path.join(copy, "checkpoint.pt"))
    again = Trainer(cfg(10), copy, resume=True)
    again.fit(progress=False)
    final = Trainer(cfg(10), run, resume=True, read_only=True)
    for (k, v), (_, w) in zip(final.ac.state_dict().items(), again.ac.state_dict().items()):
        assert torch.equal(v, w), k
    with pytest.raises(ConfigError, match="'keep_every' = 12 must be 0 or a multiple of 'checkpoint_every' = 5"):
        _cfg(data_file, checkpoint_every=5, log_every=5, keep_every=12)


@pytest.mark.parametrize("method", ["tcmrl", "focal"])
def test_context_only_trains_the_contexts_of_the_full_run_bit_for_bit(method, data_file, tmp_path):
    """Backbone "context_only": no actor-critic step, yet (the encoder learning from the method's losses alone,
    and those drawing from the numpy generator only) the encoder and the method's modules end bit-identical to
    the full BRAC run's, whose evaluations and fresh dual batches leave them alone; its logged context terms are
    the full run's; it cannot be meta-tested; methods whose contexts the actor-critic trains are refused."""
    from tcmrl.evaluation import evaluate_run

    cfg = lambda backbone: _cfg(data_file, method, steps=30, brac=True, eval_every=10,  # noqa: E731
                                dual_batches="fresh", backbone=backbone)
    full = Trainer(cfg("brac_sac"), str(tmp_path / "full"))
    full.fit(progress=False)
    probe = Trainer(cfg("context_only"), str(tmp_path / "ctx"))
    ac_before = {k: v.clone() for k, v in probe.ac.state_dict().items()}
    probe.fit(progress=False)
    for a, b in [(full.encoder, probe.encoder), (full.method, probe.method)]:
        for (k, v), (_, w) in zip(a.state_dict().items(), b.state_dict().items()):
            assert torch.equal(v, w), k
    assert all(torch.equal(v, probe.ac.state_dict()[k]) for k, v in ac_before.items())  # no RL update at all
    assert any(not torch.equal(v, full.ac.state_dict()[k]) for k, v in ac_before.items())
    lines = lambda p: [json.loads(x) for x in open(p / "metrics.jsonl")]  # noqa: E731
    fa, fb = lines(tmp_path / "full"), lines(tmp_path / "ctx")
    assert [r["step"] for r in fb] == [r["step"] for r in fa if "loss_context" in r]
    ctx_keys = {k for r in fb for k in r} - {"step", "steps_per_s", "time"}
    assert {"loss_context", "ctx_dist_inter"} <= ctx_keys and not ctx_keys & {"loss_q", "alpha", "divergence"}
    rows_a = [r for r in fa if "loss_context" in r]
    for ra, rb in zip(rows_a, fb):
        assert {k: rb[k] for k in ctx_keys if k in rb} == {k: ra[k] for k in ctx_keys if k in rb}
    assert not any("eval/return_ood" in r for r in fb)
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts", "same_contexts.py")
    script = lambda *runs: subprocess.run([sys.executable, path, *map(str, runs)], capture_output=True,  # noqa: E731
                                          text=True)
    same = script(tmp_path / "full", tmp_path / "ctx")
    assert same.returncode == 0 and "identical at all 3 shared logged steps (10-30" in same.stdout, same
    Trainer(dataclasses.replace(cfg("context_only"), seed=1), str(tmp_path / "other")).fit(progress=False)
    other = script(tmp_path / "full", tmp_path / "other")
    assert other.returncode == 1 and "identical through step None" in other.stdout, other
    missing = script(tmp_path / "full", tmp_path / "nowhere")
    assert missing.returncode == 2 and missing.stderr.count("\n") == 1 and "metrics.jsonl" in missing.stderr
    with pytest.raises(ConfigError, match="trained its contexts only"):
        evaluate_run(str(tmp_path / "ctx"))
    for other in ("corro", "anole", "gentle"):
        with pytest.raises(ConfigError, match=f"'context_only': method '{other}' trains its contexts"):
            _cfg(data_file, other, backbone="context_only")


def test_layernorm_encoder_normalises_each_hidden_layer_before_its_relu(data_file, tmp_path):
    """``enc_norm="layernorm"``: every hidden pre-activation of the encoder has mean 0 and variance 1 over its
    units (at the LayerNorm's initial gain 1, bias 0), whatever the input's scale; the run trains and the default
    encoder has no LayerNorm."""
    tr = Trainer(_cfg(data_file, enc_norm="layernorm", enc_hidden=48), str(tmp_path / "ln"))
    norms = [m for m in tr.encoder.net if isinstance(m, torch.nn.LayerNorm)]
    assert len(norms) == tr.cfg.n_hidden and all(m.normalized_shape == (48,) for m in norms)
    seen = []  # (a copy: the in-place ReLU overwrites the LayerNorm's output)
    hooks = [m.register_forward_hook(lambda m, i, o: seen.append(o.detach().clone())) for m in norms]
    x = 50.0 * torch.randn(64, tr.encoder.net[0].in_features)
    tr.encoder.net(x)
    for h in hooks:
        h.remove()
    for o in seen:
        torch.testing.assert_close(o.mean(-1), torch.zeros(64), atol=1e-5, rtol=0)
        torch.testing.assert_close(o.var(-1, unbiased=False), torch.ones(64), atol=1e-3, rtol=0)
    assert all(np.isfinite(v) for v in tr.train_step().values())
    plain = Trainer(_cfg(data_file), str(tmp_path / "plain"))
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in plain.encoder.modules())


def test_input_scaled_encoder_standardises_by_the_training_datas_statistics(data_file, tmp_path):
    """``enc_input_scale="data"``: the buffers are the mean and std of (obs, act, ctx_rew, next_obs) over the valid
    steps of the training trajectories (a loop over tasks, trajectories and steps), the encoder applies them
    before its MLP, they are in its state dict (and come back on resume); the default encoder has no buffers."""
    tr = Trainer(_cfg(data_file, enc_input_scale="data", checkpoint_every=10, steps=10), str(tmp_path / "sc"))
    d, rows = tr.data, []
    per_step = d.packed.reshape(d.n_tasks, d.max_traj, d.horizon, -1)
    for i in range(d.n_tasks):
        for j in range(d.counts[i]):
            for t in range(d.lengths[i, j]):
                rows.append(np.concatenate([per_step[i, j, t, d.slices[k]] for k in ("obs", "act", "ctx_rew",
                                                                                     "next_obs")]))
    rows = np.array(rows, np.float64)
    enc = tr.encoder
    np.testing.assert_allclose(enc.in_mean.numpy(), rows.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(enc.in_std.numpy(), rows.std(0), rtol=1e-5, atol=1e-6)
    assert (enc.in_std != 1).all()  # every feature varies in this data: the comparison is not ones = ones
    g = torch.Generator().manual_seed(0)
    o, a, r, o2 = (torch.randn(5, n, generator=g) for n in (d.field_dims()["obs"], d.field_dims()["act"], 1,
                                                            d.field_dims()["obs"]))
    with torch.no_grad():
        want = torch.tanh(enc.net((torch.cat([o, a, r, o2], -1) - enc.in_mean) / enc.in_std))
        torch.testing.assert_close(enc(o, a, r, o2), want)
    tr.fit(progress=False)
    saved = torch.load(tmp_path / "sc" / "checkpoint.pt", weights_only=True)

    def find(st, key):  # the checkpoint's tensor named ``key``, wherever its state dict nests it
        if isinstance(st, dict):
            for k, v in st.items():
                got = v if k == key else find(v, key)
                if got is not None:
                    return got
        return None

    torch.testing.assert_close(find(saved, "in_std"), enc.in_std)
    again = Trainer(_cfg(data_file, enc_input_scale="data", checkpoint_every=10, steps=20), str(tmp_path / "sc"),
                    resume=True)
    assert again.step == 10
    torch.testing.assert_close(again.encoder.in_mean, enc.in_mean)
    plain = Trainer(_cfg(data_file), str(tmp_path / "plain")).encoder
    assert not plain.input_scale and not any(k.startswith("in_") for k in plain.state_dict())


def test_preact_penalty_is_the_masked_mean_square_of_the_pre_tanh_outputs(data_file, tmp_path):
    """``enc_preact_reg`` = w adds w * mean u^2 over the real context transitions of the batch (u: the encoder's
    output before tanh) to the encoder's loss: the logged value against a loop over sequences and transitions of
    one batch with padding in it; the step's context loss exceeds the unpenalised run's on that batch by exactly
    w times it."""
    w = 0.5
    tr = Trainer(_cfg(data_file, enc_preact_reg=w), str(tmp_path / "reg"))
    plain = Trainer(_cfg(data_file), str(tmp_path / "plain"))
    rl, ctx = Trainer(_cfg(data_file), str(tmp_path / "draw")).sample()
    ctx["mask"][0, 0, ctx["mask"].shape[2] // 2:] = False  # a sequence ended early: its tail is padding
    ctx["mask"][1, 1, 3:] = False
    tr.sample = plain.sample = lambda: ({k: v.clone() for k, v in rl.items()},  # noqa: E731
                                        {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in ctx.items()})
    B, J, T = ctx["mask"].shape
    total, n = 0.0, 0
    with torch.no_grad():
        for b in range(B):
            for j in range(J):
                for t in range(T):
                    if ctx["mask"][b, j, t]:
                        h = torch.cat([ctx["obs"][b, j, t], ctx["act"][b, j, t], ctx["ctx_rew"][b, j, t],
                                       ctx["next_obs"][b, j, t]])
                        total += float((tr.encoder.net(h[None])[0] ** 2).mean())
                        n += 1
    assert n < B * J * T
    logs, logs0 = tr.train_step(), plain.train_step()
    assert logs["enc_preact_sq"] == pytest.approx(total / n, rel=1e-5)
    assert logs["loss_context"] - logs0["loss_context"] == pytest.approx(w * total / n, rel=1e-4)
    assert "enc_preact_sq" not in logs0 and tr.encoder.preact is None
    with pytest.raises(ConfigError, match="'enc_preact_reg' must be >= 0"):
        _cfg(data_file, enc_preact_reg=-1.0)


def test_encoder_gradient_bound_rescales_the_whole_encoder_gradient_before_the_step(data_file, tmp_path):
    """``enc_grad_clip`` = x scales the encoder's gradient (every loss reaching it) by min(1, x / ||g||) before
    the Adam step, one factor for all of its tensors; ``enc_grad_norm`` logs ||g|| before the bound, here against a
    loop over the gradients of an unbounded trainer on the same batch. The actor-critic's gradient is untouched;
    a frozen encoder (CORRO's RL phase) logs 0."""
    seen = {}

    def trainer(name, **kw):
        tr = Trainer(_cfg(data_file, **kw), str(tmp_path / name))
        enc, other = list(tr.encoder.parameters()), list(tr.ac.rl_parameters())
        step = tr.opt.step

        def record():  # the gradients as the optimiser receives them
            seen[name] = ([p.grad.clone() for p in enc if p.grad is not None],
                          [p.grad.clone() for p in other if p.grad is not None])
            step()

        tr.opt.step = record
        return tr

    free, bound = trainer("free"), trainer("bound", enc_grad_clip=1e-3)
    logs_free, logs_bound = free.train_step(), bound.train_step()
    g, g_rl = seen["free"]
    norm = sum(float((t.double() ** 2).sum()) for t in g) ** 0.5
    assert len(g) > 0 and norm > 1e-3  # the bound binds
    assert logs_free["enc_grad_norm"] == pytest.approx(norm, rel=1e-5)
    assert logs_bound["enc_grad_norm"] == pytest.approx(norm, rel=1e-5)
    for a, b in zip(g, seen["bound"][0]):
        torch.testing.assert_close(b, a * (1e-3 / norm), rtol=1e-4, atol=1e-12)
    for a, b in zip(g_rl, seen["bound"][1]):  # the actor-critic's gradient is not bounded
        torch.testing.assert_close(b, a, rtol=0, atol=0)
    big = trainer("big", enc_grad_clip=1e6)  # a bound above the norm changes nothing
    big.train_step()
    for a, b in zip(g, seen["big"][0]):
        torch.testing.assert_close(b, a, rtol=0, atol=0)
    frozen = Trainer(_cfg(data_file, "corro", enc_grad_clip=1.0), str(tmp_path / "frozen"))
    assert frozen.train_step()["enc_grad_norm"] == 0.0
    with pytest.raises(ConfigError, match="'enc_grad_clip' must be >= 0"):
        _cfg(data_file, enc_grad_clip=-1.0)


def test_replay_window_replays_a_kept_checkpoint_as_the_run_trained(data_file, tmp_path):
    """scripts/replay_window.py from a kept checkpoint prints, step by step, the L_Cm the run logged at those
    steps (it draws the run's batches); a bound on the encoder's gradient changes the steps after the first it
    clips; a missing checkpoint is one line, exit 2."""
    run = tmp_path / "run"
    Trainer(_cfg(data_file, steps=12, log_every=1, checkpoint_every=4, keep_every=4, eval_every=0),
            str(run)).fit(progress=False)
    logged = {r["step"]: r["L_Cm"] for r in map(json.loads, open(run / "metrics.jsonl")) if "L_Cm" in r}
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts", "replay_window.py")
    replay = lambda *a: subprocess.run([sys.executable, path, str(run), *map(str, a)],  # noqa: E731
                                       capture_output=True, text=True)
    out = replay(run / "checkpoints" / "step-0000004.pt", 8)
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines()]
    assert [int(r[0]) for r in rows] == list(range(5, 13))
    assert [float(r[2]) for r in rows] == [round(logged[s], 3) for s in range(5, 13)]
    norms = [float(r[6]) for r in rows]
    clipped = replay(run / "checkpoints" / "step-0000004.pt", 8, "--clip-encoder-grad", min(norms[:4]) / 2)
    assert clipped.returncode == 0 and clipped.stdout.splitlines()[0] == out.stdout.splitlines()[0]
    assert clipped.stdout.splitlines()[1:] != out.stdout.splitlines()[1:]
    missing = replay(run / "checkpoints" / "nope.pt", 2)
    assert missing.returncode == 2 and missing.stderr.count("\n") == 1 and "no such checkpoint" in missing.stderr


def test_train_and_evaluate_holds_the_run_lock_while_it_meta_tests(data_file, tmp_path, monkeypatch):
    """The final meta-test of a sweep trial is still the run's one writer: another process is refused and
    ``sweep --plan`` shows it running, not "to evaluate"."""
    from tcmrl import evaluation
    from tcmrl.files import RunLock
    from tcmrl.train import train_and_evaluate

    run, seen = str(tmp_path / "run"), []
    real = evaluation.evaluate_run

    def watched(run_dir, **kw):
        seen.append(RunLock.held(run_dir))
        with pytest.raises(ConfigError, match="another process is writing"):
            RunLock(run_dir).__enter__()
        return real(run_dir, **kw)

    monkeypatch.setattr(evaluation, "evaluate_run", watched)
    res = train_and_evaluate(_cfg(data_file, steps=4, checkpoint_every=2, log_every=2, eval_every=0), run,
                             offline=False)
    assert seen == [True] and res["step"] == 4 and not RunLock.held(run)


def test_the_bf16_probe_says_whether_the_setting_rounds_to_bf16():
    """On every CPU: the probe is True exactly where the bf16 setting rounds a matmul of other shapes to bf16's
    error. Session 41's Zen 5 (oneDNN runs the setting as a float32 kernel of its own, ~3e-7 off MKL's) fooled
    a probe that asked only whether the product changes."""
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(300, 128, generator=g), torch.randn(128, 96, generator=g)
    exact = a @ b
    with matmul_precision("bf16"):
        rel = ((a @ b - exact).norm() / exact.norm()).item()
    assert (rel > 1e-4) == bf16_matmul_supported(), rel
    assert rel < 1e-2


@needs_bf16
def test_bf16_matmul_precision_is_applied_and_scoped(data_file, tmp_path):
    a, b = torch.randn(512, 256), torch.randn(256, 256)
    exact = a @ b
    with matmul_precision("bf16"):
        fast = a @ b
    rel = ((fast - exact).norm() / exact.norm()).item()
    assert 1e-5 < rel < 1e-2  # rounded to bf16 inputs (8-bit mantissa), accumulated in float32
    assert torch.equal(a @ b, exact)  # restored on exit
    logs = {p: Trainer(_cfg(data_file, matmul_precision=p), str(tmp_path / p)).train_step() for p in ("ieee", "bf16")}
    assert torch.equal(a @ b, exact)  # train_step restores it too
    assert logs["ieee"]["loss_q"] != logs["bf16"]["loss_q"]
    assert logs["bf16"]["loss_q"] == pytest.approx(logs["ieee"]["loss_q"], rel=0.05)
    with pytest.raises(ConfigError, match="matmul_precision"):
        _cfg(data_file, matmul_precision="fp16")


def test_run_dir_protection_and_bad_config(data_file, tmp_path):
    Trainer(_cfg(data_file, steps=2), str(tmp_path / "r")).fit(progress=False)
    with pytest.raises(ConfigError, match="holds a run already"):
        Trainer(_cfg(data_file, steps=2), str(tmp_path / "r"))
    with pytest.raises(ConfigError, match="different config"):
        Trainer(_cfg(data_file, steps=2, lr=1e-3), str(tmp_path / "r"), resume=True)
    with pytest.raises(ConfigError, match="nothing to resume"):
        Trainer(_cfg(data_file), str(tmp_path / "empty"), resume=True)
    with pytest.raises(ConfigError, match="'K' = 64 exceeds"):
        Trainer(_cfg(data_file, K=64, ctx_concat=1), str(tmp_path / "k"))
    with pytest.raises(ConfigError, match="unknown method"):
        Trainer(make_train_config("point-robot", "nope", data=data_file), str(tmp_path / "m"))
    with pytest.raises(ConfigError, match="'meta_batch' = 99"):
        Trainer(_cfg(data_file, meta_batch=99), str(tmp_path / "mb"))


def test_cli_train_evaluate_and_errors(data_file, tmp_path, capsys):
    from tcmrl.cli import main

    run = str(tmp_path / "cli")
    assert main(["train", "--family", "point-robot", "--method", "focal", "--data", data_file, "--out", run,
                 "--steps", "5", "--preset", "tiny", "--quiet"]) == 0
    assert main(["evaluate", run]) == 0
    res = json.load(open(os.path.join(run, "eval", "results.json")))
    assert len(res["ood"]["per_task_return"]) == 20 and len(res["id"]["per_task_return"]) == 80
    assert len(res["ood"]["adaptation_curve"]) == 3
    ctx = np.load(os.path.join(run, "eval", "contexts.npz"), allow_pickle=False)
    assert ctx["ood_episode_contexts"].shape == (20, 3, 5) and ctx["offline_contexts"].shape == (100, 10, 5)
    capsys.readouterr()
    assert main(["train", "--family", "point-robot", "--method", "nope", "--data", data_file, "--out",
                 str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown method 'nope'" in err[0]
    assert main(["train", "--family", "point-robot", "--data", str(tmp_path / "none.h5"), "--out",
                 str(tmp_path / "y"), "--quiet"]) == 2
    assert "no such dataset file" in capsys.readouterr().err
    assert main(["train", "--family", "point-robot", "--data", data_file, "--out", str(tmp_path / "z"),
                 "--no-cm", "--no-cycl", "--quiet"]) == 2


@pytest.mark.slow
def test_learned_policy_beats_random_on_test_tasks(data_file, tmp_path):
    """A short TCMRL run on Point-Robot must clearly beat uniform random actions on unseen tasks."""
    from tcmrl.evaluation import evaluate_run

    cfg = make_train_config("point-robot", "tcmrl", preset="quick", data=data_file)
    Trainer(cfg, str(tmp_path / "learn")).fit(progress=False)
    res = evaluate_run(str(tmp_path / "learn"), splits=("test",), offline=True)["ood"]
    # measured once (seed 0, 1500 steps): online -14.5, offline-context -10.7, random -20.3; 4000 steps do better
    assert res["return"] > res["random_policy_return"] + 3.0, res
    assert res["offline_context_return"] > res["random_policy_return"] + 5.0, res


def test_bench_overhead_times_both_methods(data_file):
    from tcmrl import bench

    res = bench.bench_overhead("point-robot", threads=1, steps=1, rounds=1, data=data_file)
    assert set(res["step_s"]) == {"tcmrl", "focal"} and all(t > 0 for t in res["step_s"].values())
    assert res["overhead"] == pytest.approx(res["step_s"]["tcmrl"] / res["step_s"]["focal"] - 1)
    assert "over FOCAL" in bench.format_overhead(res)


def test_bench_train_worker_and_eval_report_their_figures(data_file):
    from tcmrl import bench

    spec = {"family": "point-robot", "method": "focal", "preset": "tiny", "threads": 1, "steps": 2, "warmup": 1,
            "data": data_file, "overrides": {"matmul_precision": "bf16"} if bf16_matmul_supported() else {}}
    r = bench._worker(spec)
    assert r["steps_per_s"] > 0 and r["flops_per_step"] > 0 and 0 < r["peak_rss_gib"] < 4
    assert r["achieved_flops"] == pytest.approx(r["flops_per_step"] * r["steps_per_s"])
    r["fraction_of_sgemm_peak"] = r["achieved_flops"] / r["sgemm_peak_flops"]
    text = bench.format_train({"threads": 1, "sgemm_peak_flops": r["sgemm_peak_flops"], "layer_sgemm_flops": 1e9,
                               "configs": {"tiny": r}})
    assert "steps/s" in text and ("bf16-input gemm peak" in text) == bf16_matmul_supported()
    ev = bench.bench_eval("point-robot", threads=1, data=data_file, splits=("test",))
    assert ev["test"]["tasks"] == 20 and ev["test"]["speedup"] > 1  # one batch beats 20 one-task calls
    assert "per-task loop" in bench.format_eval(ev)


def test_peak_rss_is_the_process_own_not_its_parents():
    import subprocess
    import sys

    from tcmrl.train import peak_rss_gib

    big = np.ones(600 * 2 ** 20 // 8)  # 600 MB resident here; ru_maxrss would hand it to the child
    child = subprocess.run([sys.executable, "-c", "from tcmrl.train import peak_rss_gib; print(peak_rss_gib())"],
                           capture_output=True, text=True, check=True)
    assert float(child.stdout) < peak_rss_gib() - 0.5
    del big


def test_pin_mmap_threshold_respects_zero_and_the_environment(monkeypatch):
    from tcmrl.train import pin_mmap_threshold

    assert pin_mmap_threshold(0) is False
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "131072")
    assert pin_mmap_threshold(16) is False  # the user's own setting wins
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_")
    import platform

    if platform.libc_ver()[0] == "glibc":
        assert pin_mmap_threshold(16) is True
    with pytest.raises(ConfigError, match="malloc_mmap_threshold_mib"):
        make_train_config("point-robot", malloc_mmap_threshold_mib=-1)


def test_k_is_refused_before_allocating_and_ignored_by_methods_without_it(data_file, tmp_path):
    # TCMRL: K = 1e6 would chain 50,000 trajectories per sequence; refused with the estimate, nothing allocated
    cfg = make_train_config("point-robot", "tcmrl", data=data_file, K=1_000_000)  # the paper's network sizes
    with pytest.raises(ConfigError, match=r"needs ~[0-9.]+ GiB for the encoder alone"):
        Trainer(cfg, str(tmp_path / "t"))
    assert not (tmp_path / "t" / "checkpoint.pt").exists()
    # FOCAL has no K (it is TCMRL's field): refused, naming FOCAL's fields; its sequences are one trajectory
    with pytest.raises(ConfigError, match="unknown field 'K'.*method 'focal'"):
        _cfg(data_file, "focal", K=1_000_000)
    assert Trainer(_cfg(data_file, "focal"), str(tmp_path / "f")).concat == 1
    # TCMRL without L_Cycl needs no long sequences either
    assert Trainer(_cfg(data_file, K=1_000, w_cycl=0.0), str(tmp_path / "n")).concat == 1


def test_csv_log_is_wide_and_reads_the_long_files_of_older_runs(tmp_path):
    import csv

    from tcmrl.loggers import CsvLogger, tb_tag

    path = str(tmp_path / "m.csv")
    lg = CsvLogger(path)
    lg.log(10, {"loss_q": 1.0, "alpha": 5.0})
    lg.log(20, {"loss_q": 0.5, "alpha": 6.0, "eval/return_ood": -3.0})  # a column that appears later
    rows = list(csv.reader(open(path)))
    assert rows == [["step", "loss_q", "alpha", "eval/return_ood"], ["10", "1.0", "5.0", ""],
                    ["20", "0.5", "6.0", "-3.0"]]
    CsvLogger(path, purge_after=10).log(30, {"loss_q": 0.1})  # a resume from step 10 drops step 20
    assert [r[0] for r in csv.reader(open(path))] == ["step", "10", "30"]
    long = tmp_path / "old.csv"
    long.write_text("step,key,value\n100,loss_q,2.0\n100,alpha,50.0\n200,loss_q,1.5\n")
    CsvLogger(str(long)).log(300, {"loss_q": 1.0})
    assert list(csv.reader(open(long))) == [["step", "loss_q", "alpha"], ["100", "2.0", "50.0"], ["200", "1.5", ""],
                                            ["300", "1.0", ""]]
    assert (tb_tag("loss_q"), tb_tag("L_Cm"), tb_tag("alpha"), tb_tag("eval/return_ood")) == (
        "losses/loss_q", "losses/L_Cm", "charts/alpha", "eval/return_ood")


def test_progress_off_a_terminal_is_plain_lines(capsys):
    from tcmrl.progress import PlainProgress, progress_bar

    bar = progress_bar(total=10, desc="train x", unit="step")  # pytest's stderr is not a terminal
    assert isinstance(bar, PlainProgress)
    bar.every = 0.0
    bar.update(4)
    bar.set_postfix(loss=1.5)
    bar.update(6)
    bar.close()
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and "train x: 4/10 step" in lines[0] and "10/10 step" in lines[-1]
    assert "loss=1.5" in lines[1] and "\r" not in "".join(lines)


def _tb_scalars(tb_dir: str) -> dict[str, list]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(tb_dir, size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def test_context_spread_and_saturated_units_match_a_loop_over_pairs_and_units():
    """The logged watch on the contexts: mean same-task / different-task distances against a loop over the
    pairs, and the tanh units stuck beyond ±0.99 with one sign in every context (a unit at +1 in some
    contexts and -1 in others still tells tasks apart: not counted)."""
    from tcmrl.train import _context_spread

    B, J, z = 4, 3, 6
    c = torch.rand(B, J, z, generator=torch.Generator().manual_seed(0)) * 1.8 - 0.9
    c[..., 1] = 0.995
    c[..., 3] = -0.999
    c[:2, :, 4], c[2:, :, 4] = 0.999, -0.999
    c[0, 0, 5] = 0.98  # one context below the bound: that unit is not stuck
    c[1:, :, 5] = 0.999
    out = _context_spread(c, bounded=True)
    intra, inter = [], []
    for a in range(B * J):
        for b in range(B * J):
            if a != b:
                (intra if a // J == b // J else inter).append(float((c.reshape(-1, z)[a] - c.reshape(-1, z)[b]).norm()))
    assert float(out["ctx_dist_intra"]) == pytest.approx(np.mean(intra), rel=1e-5)
    assert float(out["ctx_dist_inter"]) == pytest.approx(np.mean(inter), rel=1e-5)
    stuck = sum(all(float(x) > 0.99 for x in c[..., u].flatten()) or all(float(x) < -0.99 for x in c[..., u].flatten())
                for u in range(z))
    assert float(out["ctx_saturated_dims"]) == stuck == 2
    assert "ctx_saturated_dims" not in _context_spread(c)  # a linear or sphere encoder: not logged


def test_tensorboard_holds_grouped_curves_and_the_final_meta_test(data_file, tmp_path):
    from tcmrl.evaluation import evaluate_run

    run = str(tmp_path / "r")
    Trainer(_cfg(data_file, steps=20, log_every=10, checkpoint_every=10), run).fit(progress=False)
    res = evaluate_run(run, splits=("test", "train"))
    tags = _tb_scalars(os.path.join(run, "tb"))
    assert {"losses/loss_q", "losses/L_Cm", "charts/ctx_dist_inter", "charts/ctx_saturated_dims",
            "charts/steps_per_s"} <= set(tags)
    assert [s for s, _ in tags["losses/loss_q"]] == [10, 20]
    (step, value), = tags["eval/final_return_ood"]
    assert step == 20 and value == pytest.approx(res["ood"]["return"], rel=1e-6)
    assert tags["eval/final_return_id"][0][1] == pytest.approx(res["id"]["return"], rel=1e-6)
    assert tags["eval/random_policy_return_ood"][0][1] == pytest.approx(res["ood"]["random_policy_return"], rel=1e-6)


def test_weights_and_biases_logger_offline_resumes_into_one_run(data_file, tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    from tcmrl.evaluation import evaluate_run

    run = str(tmp_path / "r")
    cfg = lambda steps: _cfg(data_file, steps=steps, log_every=10, checkpoint_every=10,  # noqa: E731
                             wandb_project="tcmrl-test")
    Trainer(cfg(10), run).fit(progress=False)
    run_id = open(os.path.join(run, "wandb_id")).read().strip()
    Trainer(cfg(20), run, resume=True).fit(progress=False)
    evaluate_run(run, splits=("test",))
    assert open(os.path.join(run, "wandb_id")).read().strip() == run_id  # the resumed run logs into the same one
    offline = [d for d in os.listdir(os.path.join(run, "wandb")) if d.startswith("offline-run-")]
    # one folder per start (W&B suffixes "-1" to a second start within the same second), all of one run id
    assert offline and all(d.split("-")[3] == run_id for d in offline)
    assert all(any(f.endswith(".wandb") and os.path.getsize(os.path.join(run, "wandb", d, f)) > 0
                   for f in os.listdir(os.path.join(run, "wandb", d))) for d in offline)


def test_weights_and_biases_without_the_package_is_one_clear_error(data_file, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "wandb", None)  # as if not installed
    with pytest.raises(ConfigError, match=r"pip install 'tcmrl\[wandb\]'"):
        Trainer(_cfg(data_file, steps=10, log_every=10, checkpoint_every=10, wandb_project="p"),
                str(tmp_path / "r")).fit(progress=False)


def test_a_run_on_a_checkpoint_range_trains_and_meta_tests_on_that_range_only(data_file, tmp_path):
    """``data_first_checkpoint``: the trainer's tasks hold only those checkpoints' trajectories, run.json's data
    summary has their average, and the meta-test's offline contexts come from the same range."""
    from tcmrl.data import load
    from tcmrl.evaluation import evaluate_run

    ds = load(data_file)
    ck = ds.trajectories["checkpoint_id"]
    first = int(np.unique(ck)[-2])  # the last two checkpoints
    tr = Trainer(_cfg(data_file, steps=10, data_first_checkpoint=first), str(tmp_path / "r"))
    keep = ck >= first
    assert tr.data.counts.tolist() == [int(np.sum(keep & (ds.trajectories["task_id"] == t)))
                                       for t in tr.data.task_ids]
    tr.fit(progress=False)
    summ = json.load(open(tmp_path / "r" / "run.json"))["data"]["summary"]
    assert summ["checkpoints"] == [first, 0]
    assert summ["avg_return"] == pytest.approx(float(ds.returns()[keep].mean()))
    res = evaluate_run(str(tmp_path / "r"), splits=("test",), offline=True, eval_seeds=1)
    assert np.isfinite(res["ood"]["offline_context_return"])
    with pytest.raises(ConfigError, match="leave .* tasks without trajectories"):
        Trainer(_cfg(data_file, data_first_checkpoint=int(ck.max()) + 1), str(tmp_path / "bad"))
    assert not os.path.exists(tmp_path / "bad" / "config.json")
    # data_traj_per_checkpoint: the first trajectory of each task and checkpoint; run.json and the meta-test's
    # data (agent.load_run_data) say so
    from tcmrl.agent import load_run_data

    one = Trainer(_cfg(data_file, steps=2, data_traj_per_checkpoint=1), str(tmp_path / "one"))
    n_ck = len(np.unique(ck))
    assert one.data.counts.tolist() == [n_ck] * len(one.data.task_ids)
    one.fit(progress=False)
    summ = json.load(open(tmp_path / "one" / "run.json"))["data"]["summary"]
    assert summ["traj_per_checkpoint"] == 1 and "checkpoints" not in summ
    assert load_run_data(str(tmp_path / "one"), one.cfg).n_trajectories == n_ck * ds.n_tasks


def test_resume_refuses_a_dataset_with_other_content(data_file, tmp_path):
    """A run resumes on a remade dataset only when collection reproduced it (test_data's ``_same_content``: a
    remade file has the same fingerprint, its wall time being provenance, not content); a file at the run's data
    path whose content differs is refused before anything is written."""
    import shutil

    import h5py

    path, run = str(tmp_path / "data.h5"), str(tmp_path / "run")
    cfg = _cfg(path, steps=4, checkpoint_every=2, log_every=2, eval_every=0)
    shutil.copy(data_file, path)
    Trainer(cfg, run).fit(stop_at=2, progress=False)
    with h5py.File(path, "a") as f:
        f.attrs["behaviour_note"] = "edited"
    before = open(os.path.join(run, "run.json")).read()
    with pytest.raises(ConfigError, match="data.h5: not the dataset run .* started on") as e:
        Trainer(cfg, run, resume=True)
    assert "CPU" not in str(e.value)  # both written on this machine's kind: no hint about CPUs
    here = torch.backends.cpu.get_cpu_capability()
    with h5py.File(path, "a") as f:  # as if remade on another kind of CPU (meta is provenance, not content)
        f.attrs["meta"] = json.dumps({**json.loads(f.attrs["meta"]), "cpu": {"model": "m", "capability": "OTHER"}})
    with pytest.raises(ConfigError, match=f"collected on an {here} CPU, this one on an OTHER CPU"):
        Trainer(cfg, run, resume=True)
    assert open(os.path.join(run, "run.json")).read() == before
    shutil.copy(data_file, path)  # the same content again (as a bit-identical remake)
    with open(os.path.join(run, "metrics.jsonl"), "a") as fh:  # a line torn by a kill, or a copy taken mid-write
        fh.write('{"step": 4, "loss_q": 1.')
    resumed = Trainer(cfg, run, resume=True)
    assert resumed.step == 2
    resumed.fit(progress=False)
    steps = [json.loads(x)["step"] for x in open(os.path.join(run, "metrics.jsonl"))]
    assert steps == sorted(set(steps)) and steps[-1] == 4


def test_keep_inflight_carries_a_run_across_a_machine_restart(data_file, tmp_path):
    """scripts/keep_inflight.sh copies what a resume needs of a run still training; restored on a "fresh machine"
    (a new runs/ tree) the run continues bit for bit, and once it is meta-tested at its steps the copy goes."""
    import shutil
    import subprocess

    from tcmrl.train import train_and_evaluate

    cfg = _cfg(data_file, steps=6, checkpoint_every=2, log_every=2, eval_every=0)
    full = Trainer(cfg, str(tmp_path / "full"))
    full.fit(progress=False)
    runs, ev = tmp_path / "runs" / "v2", tmp_path / "ev"
    run = runs / "point-robot" / "tcmrl-full" / "seed0"
    Trainer(cfg, str(run)).fit(stop_at=4, progress=False)
    script = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts", "keep_inflight.sh")
    keep = lambda: subprocess.run(["bash", script, str(runs), str(ev)], check=True, capture_output=True,  # noqa: E731
                                  text=True).stdout
    assert "1 run(s) in training" in keep()
    kept = ev / "inflight" / "v2" / "point-robot" / "tcmrl-full" / "seed0"
    assert sorted(os.listdir(kept)) == ["checkpoint.pt", "config.json", "metrics.csv", "metrics.jsonl", "run.json",
                                        "split.json"]
    fresh = tmp_path / "fresh" / "v2"
    shutil.copytree(ev / "inflight" / "v2", fresh)
    resumed = Trainer(cfg, str(fresh / "point-robot" / "tcmrl-full" / "seed0"), resume=True)
    assert resumed.step == 4
    resumed.fit(progress=False)
    for (k, v), (_, w) in zip(full.ac.state_dict().items(), resumed.ac.state_dict().items()):
        assert torch.equal(v, w), k
    train_and_evaluate(cfg, str(run), offline=False)
    env = {**os.environ, "KEEP_FINISHED": "1"}  # a finished run kept so that a longer grid can extend it
    out = subprocess.run(["bash", script, str(runs), str(ev)], check=True, capture_output=True, text=True, env=env)
    assert "0 run(s) in training" in out.stdout and "1 finished one(s) kept" in out.stdout
    shutil.rmtree(fresh)
    shutil.copytree(ev / "inflight" / "v2", fresh)
    longer = Trainer(dataclasses.replace(cfg, steps=8), str(fresh / "point-robot" / "tcmrl-full" / "seed0"),
                     resume=True)
    assert longer.step == 6  # extended from its last checkpoint, not from step 0
    longer.release()
    bad = subprocess.run(["bash", script, str(runs), str(ev)], capture_output=True, text=True,
                         env={**os.environ, "KEEP_FINISHED": "yes"})
    assert bad.returncode == 2 and "KEEP_FINISHED must be 0 or 1" in bad.stderr and kept.exists()
    assert "0 run(s) in training" in keep() and not kept.exists()


def test_bf16_on_a_cpu_without_bf16_units_runs_exact_float32_and_says_so(data_file, tmp_path, monkeypatch):
    """oneDNN ignores bf16 matmul precision on a CPU without AVX512-BF16/AMX (and still reports bf16 support): a
    bf16 run there (a grid's setting, or a run resumed on another machine) warns, computes what an ``ieee`` run
    computes, and records the precision it really ran at in run.json, train_summary.json and its meta-test's
    results.json."""
    from tcmrl import nets

    monkeypatch.setattr(nets, "bf16_matmul_supported", lambda: False)
    with pytest.warns(UserWarning, match="no bf16 matmul units .* exact float32"):
        tr = Trainer(_cfg(data_file, steps=2, matmul_precision="bf16"), str(tmp_path / "bf16"))
    ref = Trainer(_cfg(data_file, steps=2), str(tmp_path / "ieee"))
    assert tr.train_step() == ref.train_step()
    tr.fit(progress=False)
    ref.release()
    assert json.load(open(tmp_path / "bf16" / "run.json"))["starts"][-1]["matmul_precision"] == "ieee"
    assert json.load(open(tmp_path / "bf16" / "train_summary.json"))["matmul_precision_effective"] == "ieee"
    assert json.load(open(tmp_path / "bf16" / "config.json"))["matmul_precision"] == "bf16"  # the run's setting
    from tcmrl.evaluation import evaluate_run

    assert evaluate_run(str(tmp_path / "bf16"), splits=("test",), eval_seeds=1)["matmul_precision"] == "ieee"


def test_midrun_eval_meta_tests_a_copy_and_archives_its_results(data_file, tmp_path):
    """scripts/midrun_eval.sh: the run is left as it was, the copy's meta-test and report land in
    MIDRUN_DIR/<family>/<method-variant>/<seed>/step-N/, and a second read of the same step is refused (exit 2);
    CHECKPOINT=FILE meta-tests a kept checkpoint (``keep_every``) as its own step."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    run = tmp_path / "runs" / "point-robot" / "tcmrl-full" / "seed0"
    Trainer(_cfg(data_file, steps=4, eval_every=0, checkpoint_every=2, log_every=1, keep_every=2),
            str(run)).fit(progress=False)
    before = sorted(os.listdir(run))
    env = {**os.environ, "MIDRUN_DIR": str(tmp_path / "midrun")}
    cmd = ["bash", os.path.join(root, "scripts", "midrun_eval.sh"), str(run), "1"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    step_dir = tmp_path / "midrun" / "point-robot" / "tcmrl-full" / "seed0" / "step-4"
    res = json.load(open(step_dir / "eval" / "results.json"))
    assert res["step"] == 4 and res["eval_seeds"] == [0] and "offline_context_return" in res["ood"]
    assert (step_dir / "eval" / "contexts.npz").exists() and "## Table 1" in (step_dir / "report.md").read_text()
    assert sorted(os.listdir(step_dir)) == ["config.json", "eval", "metrics.csv", "report.md", "run.json", "split.json"]
    assert sorted(os.listdir(run)) == before and not (run / "eval").exists()  # the run itself is untouched
    again = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert again.returncode == 2 and "exists already" in again.stderr
    kept = subprocess.run(cmd, capture_output=True, text=True,
                          env={**env, "CHECKPOINT": str(run / "checkpoints" / "step-0000002.pt")})
    assert kept.returncode == 0, kept.stderr
    res2 = json.load(open(step_dir.parent / "step-2" / "eval" / "results.json"))
    assert res2["step"] == 2 and res2["ood"]["return"] != res["ood"]["return"]
    bad = subprocess.run(cmd, capture_output=True, text=True, env={**env, "CHECKPOINT": str(tmp_path / "no.pt")})
    assert bad.returncode == 2 and "no such file" in bad.stderr
    # CHECKPOINT=kept: the kept checkpoint whose folder is gone is meta-tested again (the same numbers), the one
    # still there is skipped
    assert sorted(os.listdir(run / "checkpoints")) == ["step-0000002.pt", "step-0000004.pt"]
    shutil.rmtree(step_dir.parent / "step-2")
    every = subprocess.run(cmd, capture_output=True, text=True, env={**env, "CHECKPOINT": "kept"})
    assert every.returncode == 0, every.stderr
    assert "step 4 was read before, skipped" in every.stdout and every.stdout.count("midrun_eval: wrote") == 1
    redo = json.load(open(step_dir.parent / "step-2" / "eval" / "results.json"))["ood"]
    assert {k: v for k, v in redo.items() if k != "test_time_s"} == {k: v for k, v in res2["ood"].items()
                                                                     if k != "test_time_s"}
    assert json.load(open(step_dir / "eval" / "results.json")) == res
    shutil.rmtree(run / "checkpoints")
    none = subprocess.run(cmd, capture_output=True, text=True, env={**env, "CHECKPOINT": "kept"})
    assert none.returncode == 2 and "holds no step-N.pt" in none.stderr


def test_plot_midrun_tabulates_and_draws_each_checkpoint_meta_test(data_file, tmp_path, capsys):
    """``tcmrl plot --midrun DIR``: one table row per step-N/ that scripts/midrun_eval.sh wrote (the mean and the
    per-seed OOD returns, both protocols, ID), the run's dataset mean, the random policy and the paper's Table 2
    cell (read here by a plain scan of the CSV), and a figure; a folder without meta-tests or with two runs' is
    one line and exit 2."""
    import csv
    import shutil

    from tcmrl.cli import main
    from tcmrl.paper import __file__ as paper_init

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    run = tmp_path / "runs" / "point-robot" / "tcmrl-full" / "seed0"
    env = {**os.environ, "MIDRUN_DIR": str(tmp_path / "midrun")}
    midrun = lambda: subprocess.run(["bash", os.path.join(root, "scripts", "midrun_eval.sh"), str(run), "2"],  # noqa: E731
                                    capture_output=True, text=True, env=env, check=True)
    cfg = _cfg(data_file, steps=4, checkpoint_every=2, log_every=1, eval_every=0)
    Trainer(cfg, str(run)).fit(stop_at=2, progress=False)
    midrun()
    Trainer(cfg, str(run), resume=True).fit(progress=False)
    midrun()
    d = tmp_path / "midrun" / "point-robot" / "tcmrl-full" / "seed0"
    out = tmp_path / "m.png"
    assert main(["plot", "--midrun", str(d), "--out", str(out)]) == 0 and out.stat().st_size > 0
    text = capsys.readouterr().out
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert [ln.split(" | ")[0] for ln in rows] == ["| 2", "| 4"]
    for step, line in zip((2, 4), rows):
        res = json.load(open(d / f"step-{step}" / "eval" / "results.json"))
        ood, iid = res["ood"], res["id"]
        per_seed = " ".join(f"{v:.2f}" for v in ood["return_per_eval_seed"])
        assert len(ood["return_per_eval_seed"]) == 2
        assert line == (f"| {step} | **{ood['return']:.2f}** (2: {per_seed}) | {ood['offline_context_return']:.2f} | "
                        f"{iid['return']:.2f} / {iid['offline_context_return']:.2f} |")
    data_mean = json.load(open(run / "run.json"))["data"]["summary"]["avg_return"]
    with open(os.path.join(os.path.dirname(paper_init), "table2-returns.csv")) as fh:
        cell = next(r for r in csv.DictReader(ln for ln in fh if not ln.startswith("#"))
                    if (r["family"], r["split"], r["method"]) == ("point-robot", "ood", "TCMRL"))
    assert f"dataset mean {data_mean:.2f}" in text
    assert f"paper Table 2 (OOD) {float(cell['mean']):.2f} ± {float(cell['ci95']):.2f}" in text
    random = json.load(open(d / "step-4" / "eval" / "results.json"))["ood"]["random_policy_return"]
    assert f"random policy (OOD) {random:.2f}" in text
    oods = [json.load(open(d / f"step-{s}" / "eval" / "results.json"))["ood"]["return"] for s in (2, 4)]
    summary = [ln for ln in text.splitlines() if ln.startswith("checkpoints at steps ")]
    low, high = ((2, 4)[oods.index(f(oods))] for f in (min, max))
    assert summary == [f"checkpoints at steps 2-4 (2): OOD online mean {statistics.mean(oods):.2f}, s.d. "
                       f"{statistics.stdev(oods):.2f} over checkpoints; lowest {min(oods):.2f} (step "
                       f"{low}), highest {max(oods):.2f} (step {high}); "
                       f"inside the paper's {float(cell['mean']):.2f} ± {float(cell['ci95']):.2f}: "
                       f"{sum(abs(v - float(cell['mean'])) <= float(cell['ci95']) for v in oods)} of 2"]
    assert main(["plot", "--midrun", str(d), "--out", str(out), "--since", "3"]) == 0
    assert f"checkpoints at steps 4-4 (1): OOD online mean {oods[1]:.2f} over checkpoints;" in capsys.readouterr().out
    late = tmp_path / "late.png"
    assert main(["plot", "--midrun", str(d), "--out", str(late), "--since", "5"]) == 2 and not late.exists()
    err = capsys.readouterr().err
    assert "--since 5:" in err and "its last is step 4" in err and len(err.strip().splitlines()) == 1
    assert main(["plot", str(run), "--out", str(late), "--since", "2"]) == 2 and not late.exists()
    assert "--since goes with --midrun" in capsys.readouterr().err
    blocker = tmp_path / "a-file"
    blocker.write_text("x")  # an --out below a plain file cannot be written, even by root
    assert main(["plot", "--midrun", str(d), "--out", str(blocker / "m.png")]) == 2 and blocker.read_text() == "x"
    assert "cannot use as --out's folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["plot", "--midrun", str(tmp_path / "empty"), "--out", str(out)]) == 2
    other = tmp_path / "mixed"
    shutil.copytree(d, other)
    res_path = other / "step-4" / "eval" / "results.json"
    res_path.write_text(json.dumps({**json.load(open(res_path)), "seed": 1}))
    assert main(["plot", "--midrun", str(other), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "no step-N/eval/results.json" in err[0] and "different runs" in err[1]


@pytest.mark.parametrize("script", ["keep_inflight.sh", "archive_runs.sh"])
def test_evidence_scripts_refuse_an_unwritable_destination(script, tmp_path):
    """An EVIDENCE_DIR that cannot be written (here: below a plain file, which stops root too) is one line naming
    it and exit 2, before anything is copied."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    (tmp_path / "runs").mkdir()
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    out = subprocess.run(["bash", os.path.join(root, "scripts", script), str(tmp_path / "runs"), str(blocker / "ev")],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "cannot write to" in out.stderr and str(blocker) in out.stderr
    assert blocker.read_text() == "x"


def test_evidence_queue_runs_a_cpu_tagged_line_only_on_that_kind_of_cpu(tmp_path):
    """scripts/run_evidence.sh's queue: lines are taken in order, one job a line; a line that begins with
    cpu:KIND runs only where torch's kernel class is KIND (datasets, and so runs, differ between kinds), and
    is dropped elsewhere. Grids that do not exist (and a family that does not) fail fast, so the log shows what
    each line started."""
    import shutil
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    (repo / "grids").mkdir()
    for f in ("run_evidence.sh", "archive_runs.sh"):
        shutil.copy(os.path.join(root, "scripts", f), repo / "scripts" / f)
    os.symlink(os.path.join(root, ".venv"), repo / ".venv")
    here = torch.backends.cpu.get_cpu_capability()
    queue = tmp_path / "queue.txt"
    queue.write_text(f"# a comment\ncpu:NOT-{here} grid-a\ncpu:{here} grid-b grid-c\n\ndata:no-such-family\ngrid-d\n")
    subprocess.run(["bash", str(repo / "scripts" / "run_evidence.sh"), "queue", str(queue)], check=True,
                   capture_output=True, timeout=300)
    (log,) = (repo / "logs").glob("evidence-queue-*.log")
    text = log.read_text()
    started = [ln.split()[2] for ln in text.splitlines() if ln.startswith("== 20") and "skipped" not in ln]
    assert started == ["grid-b", "grid-c", "datasets", "grid-d"], text
    assert "== datasets no-such-family failed" in text  # a failed collection ends its line, not the lane
    assert f"skipped on this {here} machine: cpu:NOT-{here} grid-a" in text
    assert "== sweep grid-b failed" in text  # no such grid: the lane goes on to the next
    assert queue.read_text() == "# a comment\n\n"  # every job taken, the comment left
    # SNAPSHOT=1 runs the lane's code from a worktree of HEAD; a grid added to the checkout after that commit
    # is still found (read from the checkout), not refused as missing
    git = lambda *a: subprocess.run(["git", "-C", str(repo), *a], check=True, capture_output=True)  # noqa: E731
    git("init", "-q")
    git("add", "scripts")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "lane code")
    (repo / "grids" / "late.json").write_text(json.dumps({
        "out": "runs/x", "families": ["point-robot"], "methods": ["tcmrl"], "seeds": [0], "steps": 10,
        "data": {"point-robot": "datasets/none.h5"}}))
    queue.write_text("late\n")
    log.unlink()
    subprocess.run(["bash", str(repo / "scripts" / "run_evidence.sh"), "queue", str(queue)], check=True,
                   capture_output=True, timeout=300, env={**os.environ, "SNAPSHOT": "1"})
    (log,) = (repo / "logs").glob("evidence-queue-*.log")
    text = log.read_text()
    assert "late: the checkout's grid file" in text and "cannot read the grid file" not in text, text
    # the lane's worktree is gone when it ends (the linked datasets/runs/logs are not touched through it)
    trees = subprocess.run(["git", "-C", str(repo), "worktree", "list"], capture_output=True, text=True).stdout
    assert trees.count("\n") == 1 and (repo / "logs").is_dir() and log.exists(), trees


@pytest.mark.parametrize("grid", ["hopper-v2", "walker-v2", "ant-v2", "humanoid-v2", "humanoid-v2-tcmrl",
                                  "humanoid-v2-focal", "hopper-v2-tcmrl", "hopper-v2-focal"])
def test_mujoco_bench_configs_train_what_the_issue_10_grids_train(grid):
    """A family's bench config times the step its grid runs: every field that changes a gradient step is the
    same; only the run's length, logging, checkpoints kept, data path and the matmul precision the grid asks
    for may differ."""
    from tcmrl import bench
    from tcmrl.sweep import load_grid, trials

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    outside_the_step = {"steps", "eval_every", "checkpoint_every", "keep_every", "data", "matmul_precision",
                        "log_every"}
    for t in trials(load_grid(os.path.join(root, "grids", f"{grid}.json"))):
        name = next(n for n, (f, m, preset, over) in bench.BENCH_CONFIGS.items()
                    if (f, m) == (t["family"], t["method"]) and not preset and not over)
        family, method, preset, over = bench.BENCH_CONFIGS[name]
        ours = dataclasses.asdict(make_train_config(family, method, preset=preset, data="x.h5", eval_every=0, **over))
        theirs = dataclasses.asdict(make_train_config(t["family"], t["method"], variant=t["variant"], data="x.h5",
                                                      seed=t["seed"], **t["overrides"]))
        differ = {k for k in ours if ours[k] != theirs[k]}
        assert differ <= outside_the_step, (name, {k: (ours[k], theirs[k]) for k in differ - outside_the_step})
