"""The method seam (issue 11): one harness over every registered method, the seam's guarantees, and the
unit cases of BASELINES.md for CSRO (§2), UNICORN (§4) and ER-TRL (§7)."""

import ast
import json
import math
import os
import pathlib
import sys
import warnings

import numpy as np
import pytest
import torch

from tcmrl.agent import Agent
from tcmrl.config import load_config, make_train_config
from tcmrl.data import collect
from tcmrl.methods import METHODS, get_method
from tcmrl.train import Trainer

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    return collect("point-robot", "quick", out_dir=str(tmp_path_factory.mktemp("d")), progress=False)


def _cfg(data, method, **kw):
    return make_train_config("point-robot", method, preset="tiny", data=data, **{"steps": 20, **kw})


# -- the seam ------------------------------------------------------------------------------------


# diagnostics logged since the golden files were made (they read the contexts or the gradients, change no loss)
LOGGED_SINCE_GOLDEN = {"ctx_saturated_dims", "enc_grad_norm"}


def test_losses_bit_identical_to_before_the_seam(data_file, tmp_path):
    """TCMRL's and FOCAL's logs of three steps equal, bit for bit, those of the code before the refactor
    (tests/golden/make_method_losses.py, run at the commit before it) on a machine whose kernel fingerprints
    (scripts/kernel_probe.py) are those of a machine that reproduced the file (``RECORDED``'s "golden" in
    tests/test_as_kind.py); the context-spread diagnostics to rounding (session 6 computes them without a device
    sync). Elsewhere, to float32 kernel rounding against the Intel AVX-512 file: AVX2 differs from it by up to
    1.6e-3, and MKL picks kernels by vendor, so neither the CPU kind nor its vendor decides (session 41's AMD Zen 5
    runs AVX512 kernels: 5e-4 off the Xeons' file, bit for bit on the AMD AVX2 one, yet its log-softmax rounds
    otherwise than AVX2's, so it is compared to rounding)."""
    sys.path.insert(0, str(ROOT / "tests" / "golden"))
    from make_method_losses import CASES, logs_of

    from test_as_kind import RECORDED, agrees, probe

    here = probe()["hashes"]
    match = [r["golden"] for r in RECORDED if "golden" in r and agrees(here, r)]
    exact = bool(match)
    name = match[0] if exact else "method_losses-AVX512-GenuineIntel.json"
    want = json.loads((ROOT / "tests" / "golden" / name).read_text())
    for method, brac in CASES:
        got = logs_of(data_file, method, brac, str(tmp_path / f"{method}{brac}"))
        for step, (g, w) in enumerate(zip(got, want[f"{method}-brac{int(brac)}"])):
            assert set(g) - LOGGED_SINCE_GOLDEN == set(w), (method, brac)
            for k, v in w.items():
                if k.startswith("ctx_dist_") or not exact:  # diagnostics: now a masked sum (no device sync)
                    rel = 1e-5 if exact else 1e-2
                    assert float(g[k]) == pytest.approx(float.fromhex(v), rel=rel), (method, brac, step, k)
                    continue
                assert float(g[k]).hex() == v, (method, brac, step, k, g[k], float.fromhex(v))


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_resumes_loads_evaluates_and_round_trips(method, data_file, tmp_path):
    from tcmrl.analysis.landscape import landscape
    from tcmrl.evaluation import evaluate_run

    cfg = lambda steps: _cfg(data_file, method, steps=steps, checkpoint_every=10, brac=True)  # noqa: E731
    full = Trainer(cfg(20), str(tmp_path / "full"))
    full.fit(progress=False)
    Trainer(cfg(10), str(tmp_path / "part")).fit(progress=False)
    resumed = Trainer(cfg(20), str(tmp_path / "part"), resume=True)
    assert resumed.step == 10
    resumed.fit(progress=False)
    for name, mod in full.agent.modules().items():  # bit-identical resume, the method's own state included
        for (k, v), (_, w) in zip(mod.state_dict().items(), resumed.agent.modules()[name].state_dict().items()):
            assert torch.equal(v, w), (name, k)
    assert json.dumps(full.method.extra_state(), default=str) == json.dumps(resumed.method.extra_state(), default=str)
    # config.json round-trips, the method's block and variant included
    saved = json.loads((tmp_path / "full" / "config.json").read_text())
    assert saved["method"] == method and saved["variant"] == "full" and isinstance(saved["method_config"], dict)
    assert load_config(str(tmp_path / "full" / "config.json")) == cfg(20)
    # the agent loads from the run alone: same weights, same contexts and actions as the trainer's
    agent = Agent.load(str(tmp_path / "full"))
    assert agent.step == 20
    for name, mod in agent.modules().items():
        for (k, v), (_, w) in zip(mod.state_dict().items(), full.agent.modules()[name].state_dict().items()):
            assert torch.equal(v, w), (name, k)
    res = evaluate_run(str(tmp_path / "full"), splits=("test",), offline=True)
    assert np.isfinite(res["ood"]["return"])
    if full.method.offline_contexts:
        assert np.isfinite(res["ood"]["offline_context_return"])
    else:  # no context from an offline trajectory (ANOLE): the protocol is skipped, not given a noise number
        assert "offline_context_return" not in res["ood"]
    # the landscape leaves the method's own state (ER-TRL's GAN) untouched
    before = {k: v.clone() for k, v in full.method.state_dict().items()}
    files = {p: p.read_bytes() for p in (tmp_path / "full").iterdir() if p.is_file()}
    ls = landscape(str(tmp_path / "full"), grid=3, n_batches=1)
    assert np.isfinite(ls["loss_center"])
    assert {p: p.read_bytes() for p in (tmp_path / "full").iterdir() if p.is_file()} == files  # it only reads
    after = Agent.load(str(tmp_path / "full")).method.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_cli_train_every_method_and_its_help(method, data_file, tmp_path, capsys):
    from tcmrl.cli import main

    run = str(tmp_path / "r")
    assert main(["train", "--family", "point-robot", "--method", method, "--data", data_file, "--out", run,
                 "--steps", "2", "--preset", "tiny", "--quiet"]) == 0
    # --config reruns a saved run, --set changes it, --print-config shows the result without training
    capsys.readouterr()
    assert main(["train", "--config", os.path.join(run, "config.json"), "--set", "lr=1e-3", "--print-config"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["lr"] == 1e-3 and printed["method"] == method
    with pytest.raises(SystemExit):
        main(["train", "--method", method, "--help"])
    out = capsys.readouterr().out
    assert f"method '{method}'" in out
    for f in get_method(method).field_names():
        assert f in out


def test_method_fields_are_set_like_any_other_and_checked(data_file):
    from tcmrl.errors import ConfigError

    c = make_train_config("point-robot", "csro", text_overrides={"w_club": "5", "lr": "1e-3"})
    assert c.m.w_club == 5.0 and c.lr == 1e-3
    with pytest.raises(ConfigError, match="unknown field 'K'.*method 'csro'"):
        make_train_config("point-robot", "csro", K=8)  # K is TCMRL's
    with pytest.raises(ConfigError, match="field 'w_club' must be float"):
        make_train_config("point-robot", "csro", text_overrides={"w_club": "big"})
    with pytest.raises(ConfigError, match="unknown variant 'no-cm' of method 'focal'"):
        make_train_config("point-robot", "focal", variant="no-cm")
    # per-family defaults: the source's latent sizes and weights (BASELINES.md §10)
    assert make_train_config("hopper-rand-params", "unicorn").latent == 40
    assert make_train_config("walker-rand-params", "csro").latent == 40
    assert make_train_config("cheetah-vel", "csro").m.w_club == 10.0
    assert make_train_config("hopper-rand-params", "ertrl").m.w_ent == 5.0
    assert make_train_config("cheetah-vel", "tcmrl").m.K == 32
    for cls in METHODS.values():
        cls.check_declarations()
        assert cls.paper_name
    idaq = get_method("idaq")  # a test-time variant may only touch meta-test fields
    for bad in ({"full": {}, "native": dict(adapt_episodes=10, lr=1e-3)}, {"full": {}}):
        with pytest.raises(TypeError, match="test_time_variants: 'native'"):
            type("Bad", (idaq,), {"variants": bad}).check_declarations()


def _method_name_uses(path: pathlib.Path, names: set[str]) -> list[str]:
    """String constants equal to a method name where code would branch or key on it: comparisons, dict
    keys, container elements, defaults and keyword arguments named ``method``."""
    tree = ast.parse(path.read_text())
    hits = []

    def check(node, why):
        if isinstance(node, ast.Constant) and node.value in names:
            hits.append(f"{path.name}:{node.lineno} {why} {node.value!r}")

    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            for c in [node.left, *node.comparators]:
                check(c, "compares")
        elif isinstance(node, ast.Dict):
            for k in node.keys:
                check(k, "keys a dict on")
        elif isinstance(node, (ast.List, ast.Tuple, ast.Set)):
            for e in node.elts:
                check(e, "lists")
        elif isinstance(node, ast.keyword) and node.arg == "method":
            check(node.value, "passes")
        elif isinstance(node, ast.arguments):
            for d in [*node.defaults, *node.kw_defaults]:
                check(d, "defaults to")
        elif isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")) in (
                "make_train_config", "get_method"):
            for a in node.args:
                check(a, "calls with")
    return hits


def test_no_method_is_named_outside_methods():
    src = ROOT / "src" / "tcmrl"
    hits = [h for p in sorted(src.rglob("*.py")) if "methods" not in p.relative_to(src).parts
            for h in _method_name_uses(p, set(METHODS))]
    assert not hits, hits
    # the check itself finds such uses
    probe = ROOT / "tests" / "golden" / "make_method_losses.py"
    assert _method_name_uses(probe, set(METHODS))


# -- CSRO (BASELINES.md §2) -----------------------------------------------------------------------------


def test_csro_club_unit_case():
    from tcmrl.methods.csro import club_terms, psi_loss

    z, mu, var = (torch.tensor([[[0.0], [2.0]]]), torch.tensor([[[0.0], [2.0]]]), torch.ones(1, 2, 1))
    mask = torch.ones(1, 2, dtype=torch.bool)
    p, n = club_terms(z, mu, var, mask)
    assert p.item() == 0.0 and n.item() == -2.0 and (p - n).item() == 2.0
    assert psi_loss(z, mu, var, mask).item() == 0.0


def test_csro_negative_term_by_moments_equals_the_double_loop():
    from tcmrl.methods.csro import club_terms

    g = torch.Generator().manual_seed(0)
    B, T, d = 3, 7, 4
    z = torch.randn(B, T, d, generator=g, requires_grad=True)
    mu = torch.randn(B, T, d, generator=g)
    var = torch.rand(B, T, d, generator=g) + 0.3
    mask = torch.rand(B, T, generator=g) > 0.2
    _, n = club_terms(z, mu, var, mask)
    (gz,) = torch.autograd.grad(n, z)
    total, count = 0.0, 0
    for b in range(B):  # the reference's O(T^2) form: every (i, j) of one task's valid transitions
        valid = [t for t in range(T) if mask[b, t]]
        for i in valid:
            for dd in range(d):
                total = total + sum((z[b, j, dd] - mu[b, i, dd]) ** 2 for j in valid) / len(valid) / var[b, i, dd]
                count += 1
    n_loop = -total / count
    (gz_loop,) = torch.autograd.grad(n_loop, z)
    assert n.item() == pytest.approx(n_loop.item(), rel=1e-5)
    assert torch.allclose(gz, gz_loop, atol=1e-6)


def test_csro_variance_is_bounded(data_file, tmp_path):
    tr = Trainer(_cfg(data_file, "csro"), str(tmp_path / "c"))
    _, var = tr.method.q_psi(torch.randn(50, 2) * 100, torch.randn(50, 2) * 100)
    assert var.min() > 0.31 and var.max() < 1.32
    logs = tr.train_step()
    assert {"L_psi", "L_club", "L_Dm"} <= set(logs)


# -- UNICORN (BASELINES.md §4) ----------------------------------------------------------------------


def test_unicorn_unit_cases():
    from tcmrl.methods.focal import focal_code_loss
    from tcmrl.methods.unicorn import gaussian_nll, soft_bound
    from tcmrl.nets import ContextEncoder

    g = torch.Generator().manual_seed(1)
    m, y = torch.randn(6, 3, generator=g), torch.randn(6, 3, generator=g)
    mask = torch.ones(6, dtype=torch.bool)
    assert gaussian_nll(m, torch.zeros(6, 3), y, mask).item() == pytest.approx(0.5 * ((m - y) ** 2).mean().item())
    assert soft_bound(torch.zeros(3), torch.full((3,), -10.0), torch.full((3,), 10.0)).abs().max() < 1e-4
    c = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    assert focal_code_loss(c, torch.tensor([0, 1])).item() == pytest.approx(1 / 1.1 / 1.001, rel=1e-6)
    c3 = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    assert focal_code_loss(c3, torch.tensor([0, 1, 0])).item() == pytest.approx(
        math.sqrt(1e-3) / 1.001 + 2 / 1.1 / 2.001, rel=1e-6)
    enc = ContextEncoder(2, 2, 5, 16, 2, "tanh", "learned_var")
    with torch.no_grad():
        enc.log_var.fill_(math.log(0.01))
    assert torch.allclose(enc.variance(), torch.full((5,), 0.1))
    x = [torch.randn(4, 2), torch.randn(4, 2), torch.randn(4, 1), torch.randn(4, 2)]
    assert torch.equal(enc(*x), enc(*x))  # no generator: no noise (contexts for acting)
    assert not torch.equal(enc(*x, generator=torch.Generator().manual_seed(0)), enc(*x))


def test_unicorn_trains_the_encoder_variance(data_file, tmp_path):
    tr = Trainer(_cfg(data_file, "unicorn"), str(tmp_path / "u"))
    assert tr.encoder.noise == "learned_var"
    before = tr.encoder.log_var.detach().clone()
    logs = tr.train_step()
    assert {"L_Dm", "NLL_s", "NLL_r"} <= set(logs)
    assert not torch.equal(before, tr.encoder.log_var)


# -- ER-TRL (BASELINES.md §7) --------------------------------------------------------------------------


def test_ertrl_entropy_and_gan_unit_cases():
    import torch.nn.functional as F

    from tcmrl.methods.ertrl import gaussian_entropy

    h = gaussian_entropy(torch.tensor([[-1.0], [1.0]]))
    assert h.item() == pytest.approx(0.5 * math.log(2 * math.pi * math.e * 2.00001), abs=1e-5)
    assert h.item() == pytest.approx(1.76551, abs=1e-5)
    logit = torch.zeros(8)  # D = 0.5 everywhere
    l_d = F.binary_cross_entropy_with_logits(logit, torch.ones(8)) + F.binary_cross_entropy_with_logits(
        logit, torch.zeros(8))
    assert l_d.item() == pytest.approx(2 * math.log(2)) and F.binary_cross_entropy_with_logits(
        logit, torch.ones(8)).item() == pytest.approx(math.log(2))


def test_ertrl_makes_five_gan_steps_and_the_entropy_leaves_g_alone(data_file, tmp_path):
    tr = Trainer(_cfg(data_file, "ertrl"), str(tmp_path / "e"))
    m = tr.method
    steps = {"g": 0, "d": 0}
    for key, opt in (("g", m.opt_g), ("d", m.opt_d)):
        orig = opt.step

        def counted(orig=orig, key=key):
            steps[key] += 1
            orig()
        opt.step = counted
    g_before = {k: v.clone() for k, v in m.G.state_dict().items()}
    batch = tr.context_batch(*tr.sample())
    loss, logs = m.loss(batch)
    assert steps == {"g": 5, "d": 5} and {"L_D", "L_G", "L_ent", "L_Dm"} <= set(logs)
    g_after_gan = {k: v.clone() for k, v in m.G.state_dict().items()}
    assert any(not torch.equal(g_before[k], g_after_gan[k]) for k in g_before)  # the GAN steps trained G
    for p in m.G.parameters():
        p.grad = None
    loss.backward()
    assert all(p.grad is None for p in m.G.parameters())  # L_ent's gradient reaches the encoder, not G
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in tr.encoder.parameters())
    m.loss(tr.context_batch(*tr.sample()))
    assert steps == {"g": 10, "d": 10}
    nb = tr.context_batch(*tr.sample())
    nb.train = False  # e.g. the landscape: the loss only, no GAN steps
    m.loss(nb)
    assert steps == {"g": 10, "d": 10}


# -- a trained policy to act with (issue 13, 1) ----------------------------------------------------------


def test_evaluate_with_several_eval_seeds_is_the_mean_of_one_seed_runs(data_file, tmp_path, capsys):
    """``eval_seeds`` k: the returns of the seeds 3..3+k-1, each as a one-seed evaluate gives it, averaged."""
    from tcmrl.cli import main
    from tcmrl.evaluation import evaluate_run

    run = str(tmp_path / "r")
    Trainer(_cfg(data_file, "tcmrl", steps=5), run).fit(progress=False)
    one = [evaluate_run(run, seed=s, splits=("test",), offline=True, eval_seeds=1)["ood"] for s in (3, 4, 5)]
    res = evaluate_run(run, seed=3, splits=("test",), offline=True, eval_seeds=3)
    got = res["ood"]
    assert res["eval_seeds"] == [3, 4, 5]
    assert got["return_per_eval_seed"] == pytest.approx([r["return"] for r in one])
    assert got["return"] == pytest.approx(np.mean([r["return"] for r in one]))
    assert got["per_task_return"] == pytest.approx(np.mean([r["per_task_return"] for r in one], 0))
    assert got["adaptation_curve"] == pytest.approx(np.mean([r["adaptation_curve"] for r in one], 0))
    assert got["offline_context_return"] == pytest.approx(np.mean([r["offline_context_return"] for r in one]))
    assert len(set(got["return_per_eval_seed"])) > 1  # the seeds do differ: the mean is not one seed's
    assert main(["evaluate", run, "--eval-seeds", "2"]) == 0
    assert "over eval seeds" in capsys.readouterr().out
    before = torch.get_num_threads()
    try:  # the timings' thread count is chosen and recorded; it changes the wall time, not the returns
        by_threads = {}
        for t in (1, 2):
            assert main(["evaluate", run, "--eval-seeds", "2", "--threads", str(t)]) == 0
            by_threads[t] = json.load(open(f"{run}/eval/results.json"))
            assert by_threads[t]["torch_threads"] == t
        assert by_threads[1]["ood"]["return"] == pytest.approx(by_threads[2]["ood"]["return"], abs=1e-4)
    finally:
        torch.set_num_threads(before)
    with pytest.raises(SystemExit) as bad:
        main(["evaluate", run, "--threads", "0"])
    assert bad.value.code == 2 and "--threads" in capsys.readouterr().err
    from tcmrl.train import train_and_evaluate  # a sweep's final meta-test takes the config's eval_seeds

    assert train_and_evaluate(_cfg(data_file, "tcmrl", steps=3, eval_seeds=2), str(tmp_path / "s"),
                              offline=False)["eval_seeds"] == [0, 1]


def test_load_run_meta_policy_reproduces_evaluate(data_file, tmp_path, capsys):
    """``tcmrl.load_run`` acting in Algorithm 2's loop by hand gives ``tcmrl evaluate``'s returns."""
    import tcmrl
    from tcmrl.cli import main
    from tcmrl.envs import get_family
    from tcmrl.evaluation import evaluate_run
    from tcmrl.rollout import vector_step

    run = str(tmp_path / "r")
    Trainer(_cfg(data_file, "tcmrl", steps=5), run).fit(progress=False)
    res = evaluate_run(run, splits=("test",), eval_seeds=1)["ood"]  # the loop below is evaluation seed 0
    fam = get_family("point-robot")
    ids = fam.test_tasks
    policy = tcmrl.load_run(run)  # what a user writes: Algorithm 2 by hand, 2 adaptation episodes + 1
    policy.reset(len(ids))
    H, rng = fam.horizon, np.random.default_rng(0)  # evaluate's seed 0 draws reset seeds and random actions
    venv = fam.make_vector_env(ids)
    for episode in range(3):
        final = episode == 2
        fixed = policy.context() if final else None
        obs, _ = venv.reset(seed=int(rng.integers(2**31)))
        total = np.zeros(len(ids))
        for _ in range(H):
            a = policy.act(obs, deterministic=final, context=fixed)
            if not final:
                explore = policy.count().numpy() < H  # t_r = one horizon of random actions
                a[explore] = rng.uniform(-1, 1, (int(explore.sum()), a.shape[1]))
            nxt_obs, nxt, r, _, _, _ = vector_step(venv, a)
            if not final:
                policy.observe(obs, a, r, nxt)
            total += r
            obs = nxt_obs
    venv.close()
    assert policy.count().tolist() == [2 * H] * len(ids)
    np.testing.assert_allclose(total, res["per_task_return"], atol=1e-3)
    # the same through the command: per-episode returns per task, the mean equal to evaluate's
    capsys.readouterr()
    assert main(["rollout", run, "--episodes", "3"]) == 0
    out = capsys.readouterr().out
    mean = float(out.strip().splitlines()[-1].split()[-1])
    assert mean == pytest.approx(res["return"], abs=0.01)
    assert main(["rollout", run, "--task", "9999"]) == 2
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium's warning on a render_mode the env lacks: not asked any more
        assert main(["rollout", run, "--gif", str(tmp_path / "x.gif")]) == 2  # point robots have no renderer
    captured = capsys.readouterr()
    assert "no renderer" in captured.err and "task" not in captured.out  # refused before any episode ran
    assert not (tmp_path / "x.gif").exists()
    (tmp_path / "afile").write_text("")
    assert main(["rollout", run, "--gif", str(tmp_path / "afile" / "x.gif")]) == 2  # an unwritable --gif: before all
    assert "--gif's folder" in capsys.readouterr().err and (tmp_path / "afile").read_text() == ""


def test_a_moved_run_finds_its_data_refuses_another_and_evaluate_only_reads(data_file, tmp_path, capsys):
    import shutil

    from tcmrl.cli import main

    work = tmp_path / "work"
    (work / "datasets").mkdir(parents=True)
    shutil.copy(data_file, work / "datasets" / "d.h5")
    cwd = os.getcwd()
    try:  # trained from inside "work" with a relative --data path
        os.chdir(work)
        Trainer(_cfg("datasets/d.h5", "focal", steps=3), "runs/r").fit(progress=False)
    finally:
        os.chdir(cwd)
    info = json.loads((work / "runs" / "r" / "run.json").read_text())
    assert info["data"]["relative_to_run"] == "../../datasets/d.h5" and info["starts"][0]["versions"]["torch"]
    moved = tmp_path / "elsewhere"
    shutil.move(str(work), moved)  # run and data moved together: found through the run-relative path
    run = str(moved / "runs" / "r")
    before = {p.name: p.read_bytes() for p in (moved / "runs" / "r").iterdir() if p.is_file()}
    assert main(["evaluate", run]) == 0
    after = {p.name: p.read_bytes() for p in (moved / "runs" / "r").iterdir() if p.is_file()}
    assert after == before  # evaluate writes only eval/
    other = collect("point-robot", "quick", out_dir=str(tmp_path / "o"), progress=False, n_traj=2)
    capsys.readouterr()
    assert main(["evaluate", run, "--data", other]) == 2
    assert "not the dataset" in capsys.readouterr().err
    os.remove(moved / "datasets" / "d.h5")
    assert main(["evaluate", run]) == 2
    assert "cannot find its dataset" in capsys.readouterr().err


def test_one_writer_per_run_and_one_line_for_a_refused_pickle(data_file, tmp_path):
    import pickle

    from tcmrl.errors import ConfigError

    run = str(tmp_path / "r")
    first = Trainer(_cfg(data_file, "focal", steps=2), run)
    with pytest.raises(ConfigError, match="another process is writing this run directory"):
        Trainer(_cfg(data_file, "focal", steps=2), str(tmp_path / "r"), resume=False)
    first.fit(progress=False)  # the lock goes with the end of fit
    with pytest.raises(ConfigError, match="holds a run already"):
        Trainer(_cfg(data_file, "focal", steps=2), run)
    # a checkpoint holding an arbitrary object is refused in one line that never suggests weights_only=False
    torch.save({"step": pickle.PickleError("not a tensor")}, os.path.join(run, "checkpoint.pt"))
    with pytest.raises(ConfigError) as e:
        Agent.load(run)
    assert "\n" not in str(e.value) and "weights_only=False" not in str(e.value)
    with pytest.raises(ConfigError, match="multiple of 'log_every'"):
        _cfg(data_file, "focal", checkpoint_every=15)


# -- IDAQ (BASELINES.md §6) ----------------------------------------------------------------------------


def test_idaq_selection_and_kept_context_unit_cases():
    from tcmrl.evaluation import TestView
    from tcmrl.methods.idaq import IDAQStrategy, farthest_candidate

    # used z's {0}, candidates {1, 3, -2} (d = 1) pick 3; with none used, the first candidate
    cand = torch.tensor([[[1.0], [3.0], [-2.0]]])
    assert farthest_candidate(cand, torch.tensor([[[0.0]]])).item() == 1
    assert farthest_candidate(cand, None).item() == 0
    # returns -5, -2, -3 with contexts A, B, C keep B, whose z is the final one; a later episode scoring -1
    # (acting on the kept context) is appended and supplies the final z
    s = IDAQStrategy(n_cand=2, n_explore=3)
    s.begin(TestView(agent=None, n=1, rng=np.random.default_rng(0), train_contexts=torch.zeros(4, 1)))
    A, B, C, D = (torch.tensor([[v]]) for v in (1.0, 2.0, 3.0, 5.0))
    zs = []
    for e, (ret, ctx) in enumerate([(-5.0, A), (-2.0, B), (-3.0, C)]):
        z = s.acting_context(e)
        zs.append(z)
        s.end_episode(e, np.array([ret]), ctx, z)
    assert torch.equal(s.final_context(None), zs[1]) and torch.equal(s.acting_context(3), B)
    later = s.acting_context(3)
    s.end_episode(3, np.array([-1.0]), D, later)
    assert torch.equal(s.final_context(None), later) and torch.equal(s.acting_context(4), (B + D) / 2)
    assert s.used.shape == (1, 3, 1)  # each exploration episode's z was recorded as used


def test_idaq_meta_tests_with_training_task_contexts(data_file, tmp_path):
    from tcmrl.errors import ConfigError
    from tcmrl.evaluation import evaluate_run, meta_test

    run = str(tmp_path / "i")
    Trainer(_cfg(data_file, "idaq", steps=3), run).fit(progress=False)
    res = evaluate_run(run, splits=("test",))["ood"]
    assert np.isfinite(res["return"]) and len(res["adaptation_curve"]) == 3
    agent = Agent.load(run)
    from tcmrl.envs import get_family

    with pytest.raises(ConfigError, match="training tasks' offline contexts"):
        meta_test(agent, get_family("point-robot"), [0, 1])
    assert make_train_config("point-robot", "idaq", variant="native").adapt_episodes == 10


def test_a_test_time_variant_meta_tests_a_full_run_as_training_it_would(data_file, tmp_path, capsys):
    """IDAQ's ``native`` changes only the meta-test: trained as ``native`` the weights are those of ``full``
    (in-training evaluation included), and ``evaluate FULL --variant native`` gives the native run's returns,
    in eval-native/ beside eval/; the report lists it under IDAQ's variants; a variant that changes training,
    or a non-full run, is refused in one line."""
    import subprocess

    from tcmrl.analysis.report import load_runs, report
    from tcmrl.cli import main
    from tcmrl.evaluation import evaluate_run

    full, native = str(tmp_path / "full"), str(tmp_path / "native")
    for run, variant in ((full, "full"), (native, "native")):
        Trainer(_cfg(data_file, "idaq", steps=4, eval_every=2, variant=variant), run).fit(progress=False)
    a, b = (torch.load(f"{r}/checkpoint.pt", weights_only=True) for r in (full, native))
    for k in ("encoder", "ac"):
        assert all(torch.equal(a[k][n], b[k][n]) for n in a[k])
    want = evaluate_run(native, eval_seeds=2)
    got = evaluate_run(full, eval_seeds=2, variant="native")
    assert got["test_time_variant"] == "native" and got["adapt_episodes"] == 10
    assert len(got["ood"]["adaptation_curve"]) == 11
    for tag in ("ood", "id"):
        assert got[tag]["return_per_eval_seed"] == pytest.approx(want[tag]["return_per_eval_seed"])
    assert os.path.exists(f"{full}/eval-native/contexts.npz") and not os.path.exists(f"{full}/eval")
    evaluate_run(full, eval_seeds=1)  # eval/ stays the full run's own meta-test
    runs = load_runs([full])
    assert [r["variant"] for r in runs] == ["full", "native"] and runs[1]["config"].adapt_episodes == 10
    assert runs[0]["info"]["starts"][0]["matmul_precision"] == "ieee"  # run.json, read once per run
    md = open(report([full], str(tmp_path / "rep"), tsne=False)).read()
    assert "## Ablations of IDAQ" in md and "| point-robot | native | 1 |" in md and "eval-native` (idaq, native" in md
    t2 = md.split("## Table 2")[1].split("\n## ")[0]  # BASELINES.md §6: "also report idaq_native", in Table 2
    assert "| point-robot | idaq | 1 |" in t2 and "| point-robot | idaq (native, meta-test only) | 1 |" in t2
    assert "meta-test only)\" holds" in t2
    ev = tmp_path / "evidence"
    subprocess.run(["bash", str(ROOT / "scripts" / "archive_runs.sh"), str(tmp_path), str(ev)], check=True,
                   capture_output=True)
    assert (ev / tmp_path.name / "full" / "eval-native" / "results.json").exists()
    capsys.readouterr()
    assert main(["evaluate", native, "--variant", "native"]) == 2  # a native run is not re-varied
    assert "'full' run" in capsys.readouterr().err
    tc = str(tmp_path / "t")
    Trainer(_cfg(data_file, "tcmrl", steps=2), tc).fit(progress=False)
    refusals = (("no-cycl", "changes training"), ("nope", "unknown variant 'nope'"), ("full", "leave --variant out"))
    for v, msg in refusals:
        assert main(["evaluate", tc, "--variant", v]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0]
    assert not os.path.exists(f"{tc}/eval-no-cycl")


# -- ANOLE (BASELINES.md §8) ---------------------------------------------------------------------------


def _anole(n_tasks=3, **kw):
    from types import SimpleNamespace

    from tcmrl.evaluation import TestView

    cfg = make_train_config("point-robot", "anole", preset="tiny", **kw)
    m = get_method("anole")(cfg, 2, 2)
    s = m.test_strategy()
    s.begin(TestView(SimpleNamespace(device=torch.device("cpu")), n_tasks, np.random.default_rng(0), None, 2, 20))
    return m, s


def _episode(rng, n, H=20, rewards=None):
    obs = rng.standard_normal((n, H, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, H, 2)).astype(np.float32)
    nxt = rng.standard_normal((n, H, 2)).astype(np.float32)
    rew = rng.standard_normal((n, H)).astype(np.float32) if rewards is None else rewards
    return {"observations": obs, "actions": act, "next_observations": nxt, "rewards": rew,
            "mask": np.ones((n, H), bool)}


def test_anole_unit_cases():
    from tcmrl.methods.anole import lie_budget, n_candidates, preference_loss, volume_table, window_sums

    # K = 10, eps = 0.2: E = 2, the Hamming ball holds 1 + 10 + 45 = 56, N_c = max(n_train, 1024 // 56 = 18)
    assert lie_budget(10, 0.2) == 2 and volume_table(10)[10, 3] == 56
    assert n_candidates(5, 10, 0.2) == 18 and n_candidates(80, 10, 0.2) == 80
    t = volume_table(4)
    for r in range(5):
        for lies in range(-1, 5):
            assert t[r, lies + 1] == sum(math.comb(r, i) for i in range(lies + 1))  # 0 for lies < 0
    # equal predicted sums: P = 1/2, BCE = log 2, whichever fragment truly wins
    x = torch.tensor([1.5, -2.0])
    assert preference_loss(x, x, torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])).item() == pytest.approx(
        math.log(2))
    a = torch.randn(3, 4, 30)
    slow = torch.stack([a[..., s:s + 7].sum(-1) for s in range(30 - 7 + 1)], -1)
    assert torch.allclose(window_sums(a, 7), slow, atol=1e-5)


def test_anole_berlekamp_choice_equals_the_loop():
    from tcmrl.methods.anole import berlekamp_choice, volume_table

    rng = np.random.default_rng(1)
    K, q = 10, 3
    table = volume_table(K)
    prefers = rng.random((4, 18, 30)) < 0.5
    scores = rng.integers(0, q + 1, (4, 18))
    E = np.array([2, 2, 3, 2])
    got = berlekamp_choice(prefers, scores, E, q, K, table)
    for i in range(4):
        worst = []
        for p in range(30):
            vols = []
            for answer in (False, True):
                v = 0
                for c in range(18):
                    x = scores[i, c] + (prefers[i, c, p] == answer)
                    v += sum(math.comb(K - q - 1, j) for j in range(E[i] - (q + 1 - x) + 1))
                vols.append(v)
            worst.append(max(vols))
        assert got[i] == int(np.argmin(worst)), i


def test_anole_noiseless_oracle_keeps_the_true_embedding_on_top():
    """With no flips and rewards that the true embedding predicts exactly, the candidate equal to it agrees
    with every answer: it ends with the maximum score K, and the final context is it."""
    m, s = _anole(n_tasks=3, noise=0.0)
    rng = np.random.default_rng(2)
    true = torch.randn(3, m.latent)
    s.candidates[:, 0] = true
    for e in range(2):
        ep = _episode(rng, 3)
        ep["rewards"] = s.predicted_rewards(ep)[:, 0, :]  # the true embedding's rewards
        s.end_episode(e, ep["rewards"].sum(1), None, None, traj=ep)
    assert s.q == 10 and (s.scores[:, 0] == 10).all() and (s.scores.max(1) == 10).all()
    others_top = (s.scores[:, 1:] == 10).sum(1)
    if (others_top == 0).all():
        assert torch.equal(s.final_context(None), true)


def test_anole_the_critic_trains_the_embedding_table_and_nothing_else_does(data_file, tmp_path):
    tr = Trainer(_cfg(data_file, "anole", steps=1, pref_weight=0.0, kl_weight=0.0), str(tmp_path / "a"))
    mu0, enc0 = tr.method.mu.detach().clone(), [p.detach().clone() for p in tr.encoder.parameters()]
    rows = tr.sample()[1]["rows"]
    tr.rng = np.random.default_rng(tr.cfg.seed)  # the step draws the same batch
    tr.train_step()
    tr.release()
    moved = (tr.method.mu.detach() != mu0).any(1).numpy()
    assert moved[rows].all() and not np.delete(moved, rows).any()  # L_Q reached exactly the batch's rows
    assert all(torch.equal(a, b) for a, b in zip(enc0, tr.encoder.parameters()))  # no encoder in ANOLE
    cfg = make_train_config("point-robot", "anole")
    assert cfg.latent == 5 and cfg.m.n_queries == 10 and cfg.m.noise == 0.2


# -- CORRO (BASELINES.md §3) ---------------------------------------------------------------------------


def test_corro_unit_cases():
    from tcmrl.methods.corro import info_nce

    q = torch.tensor([[1.0, 0.0]])
    neg = torch.tensor([[[0.0, 1.0]] * 16])
    assert info_nce(q, q, neg, 0.1).item() == pytest.approx(math.log(1 + 16 * math.exp(-10)), rel=1e-4)  # 7.26e-4
    cfg = make_train_config("point-robot", "corro", variant="rr")
    m = get_method("corro")(cfg, 2, 2)
    t = {"obs": torch.randn(4000, 2), "act": torch.randn(4000, 2), "ctx_rew": torch.randn(4000, 1),
         "next_obs": torch.randn(4000, 2)}
    neg = m.negatives(t, 16, torch.Generator().manual_seed(0))
    assert torch.equal(neg["next_obs"], t["next_obs"][:, None].expand(4000, 16, 2))  # RR keeps s'
    d = neg["ctx_rew"] - t["ctx_rew"][:, None]
    assert abs(d.mean().item()) < 0.01 and d.std().item() == pytest.approx(0.5, rel=0.02)
    # equal attention scores give the (masked) mean; nothing collected gives zeros
    with torch.no_grad():
        m.attn.weight.zero_()
    c = torch.randn(3, 2, 7, cfg.latent)
    mask = torch.rand(3, 2, 7) < 0.7
    mask[:, :, 0] = True
    mean = get_method("focal").aggregate(c, mask, (1, 2))
    assert torch.allclose(m.aggregate(c, mask, (1, 2)), mean, atol=1e-6)
    assert torch.equal(m.aggregate(c[:, :, :0], mask[:, :, :0], 2), torch.zeros(3, 2, cfg.latent))


def test_corro_pretrains_then_freezes_the_encoder_and_the_critic_trains_the_attention(data_file, tmp_path):
    run = str(tmp_path / "c")
    tr = Trainer(_cfg(data_file, "corro", steps=5, cvae_steps=30, contrastive_steps=30), run)
    enc0 = [p.detach().clone() for p in tr.encoder.parameters()]
    summary = tr.fit(progress=False)
    assert summary["pretrain_steps"] == 60 and summary["pretrain_time_s"] > 0
    lines = [json.loads(x) for x in open(os.path.join(run, "pretrain_metrics.jsonl"))]
    assert {"pretrain/loss_cvae", "pretrain/L_CORRO"} <= {k for x in lines for k in x}
    assert not all(torch.equal(a, b) for a, b in zip(enc0, tr.encoder.parameters()))  # pretraining moved it
    tr = Trainer(_cfg(data_file, "corro", steps=8, cvae_steps=30, contrastive_steps=30), run, resume=True)
    enc1 = [p.detach().clone() for p in tr.encoder.parameters()]
    attn0 = tr.method.attn.weight.detach().clone()
    tr.fit(progress=False)
    assert all(torch.equal(a, b) for a, b in zip(enc1, tr.encoder.parameters()))  # frozen during RL
    assert all(p.grad is None for p in tr.encoder.parameters())
    assert tr.method.attn.weight.grad is not None and not torch.equal(attn0, tr.method.attn.weight)
    # only L_Q reaches (w, b): with the critic's loss scaled to zero, their gradient vanishes
    tr2 = Trainer(_cfg(data_file, "corro", steps=1), str(tmp_path / "c2"))
    tr2.cfg.reward_scale = 0.0
    for mod in (tr2.ac.qf, tr2.ac.vf_target):
        for p in mod.parameters():
            p.data.zero_()
    tr2.train_step()
    tr2.release()
    assert tr2.method.attn.weight.grad.abs().max().item() == 0.0


def test_corro_pretraining_interrupted_resumes_bit_identically(data_file, tmp_path, monkeypatch):
    cfg = lambda: _cfg(data_file, "corro", steps=4, cvae_steps=30, contrastive_steps=30,  # noqa: E731
                       pretrain_checkpoint_every=10)
    full = Trainer(cfg(), str(tmp_path / "full"))
    full.fit(progress=False)
    part = Trainer(cfg(), str(tmp_path / "part"))
    calls = {"n": 0}
    real = Trainer.save_checkpoint

    def crash_after_two(self):
        real(self)
        calls["n"] += 1
        if calls["n"] == 2:  # inside the CVAE phase, at its step 20
            raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "save_checkpoint", crash_after_two)
    with pytest.raises(KeyboardInterrupt):
        part.fit(progress=False)
    monkeypatch.setattr(Trainer, "save_checkpoint", real)
    resumed = Trainer(cfg(), str(tmp_path / "part"), resume=True)
    assert resumed.method.pretrain_steps() == 20
    resumed.fit(progress=False)
    for name, mod in full.agent.modules().items():
        for (k, v), w in zip(mod.state_dict().items(), resumed.agent.modules()[name].state_dict().values()):
            assert torch.equal(v, w), (name, k)
    steps = [json.loads(x)["step"] for x in open(tmp_path / "part" / "pretrain_metrics.jsonl")]
    assert steps == sorted(steps) and len(steps) == len(set(steps))  # no step logged twice after the resume


# -- GENTLE (BASELINES.md §5) and the TD3+BC backbone --------------------------------------------------


def test_gentle_unit_cases():
    from types import SimpleNamespace

    from tcmrl.methods.gentle import other_tasks
    from tcmrl.rl.td3bc import td3bc_actor_loss

    cfg = make_train_config("point-robot", "gentle", preset="tiny")
    m = get_method("gentle")(cfg, 2, 2)
    M = m.cfg.n_members
    # the ensemble's width is the family's net size n (the source's hidden_size=net_size): 64 on the point robot,
    # 256 on cheetah, unless dyn_hidden says otherwise
    for family, n in (("point-robot", 64), ("cheetah-vel", 256)):
        g = get_method("gentle")(make_train_config(family, "gentle"), 2, 2)
        assert [w.shape[-1] for w in g.dynamics.weights] == [n, n, n, 3]
    wide = make_train_config("point-robot", "gentle", preset="tiny", dyn_hidden=32)
    assert get_method("gentle")(wide, 2, 2).dynamics.weights[0].shape[-1] == 32
    # members that output constants relabel to their mean: (r, Δs) = c_m, so s' = s + mean_m c_m
    with torch.no_grad():
        m.dynamics.weights[-1].zero_()
        consts = torch.randn(m.n_train * M, 1, 3)
        m.dynamics.biases[-1].copy_(consts)
    s, a = torch.randn(2, 5, 2), torch.randn(2, 5, 2)
    r, s2 = m.dynamics.relabel(np.array([3, 7]), s, a)
    want = consts.view(m.n_train, M, 3)[[3, 7]].mean(1)  # (2, 3)
    assert torch.allclose(r, want[:, None, :1].expand(2, 5, 1), atol=1e-6)
    assert torch.allclose(s2, s + want[:, None, 1:], atol=1e-6)
    # the augmentation never gives a task itself, and its n_aug tasks are distinct
    o = other_tasks(80, 3, np.random.default_rng(0))
    assert not (o == np.arange(80)[:, None]).any() and all(len(set(row)) == 3 for row in o)
    # the mix: 13 real and 243 pool rows of 256 (pool rows marked by their observations)
    m.cfg.ctx_size, m.cfg.real_ratio = 256, 0.95
    m.pool = {k: torch.full((80 * 10, d), 1e6) for k, d in (("obs", 2), ("act", 2), ("ctx_rew", 1), ("next_obs", 2))}
    m.pool_count, m.pool_start = np.full(80, 10), np.arange(80) * 10
    ctx = {k: torch.randn(4, 2, 20, d) for k, d in (("obs", 2), ("act", 2), ("ctx_rew", 1), ("next_obs", 2))}
    ctx["mask"] = torch.ones(4, 2, 20, dtype=torch.bool)
    out = m.prepare_context(ctx, np.array([0, 5, 9, 79]), np.random.default_rng(1))
    assert out["obs"].shape == (4, 1, 256, 2) and out["mask"].all()
    from_pool = (out["obs"][..., 0] == 1e6).sum(-1)
    assert (from_pool == 243).all() and m.n_real() == 13
    # TD3+BC with Q = 4: lambda = 2.5 / 4 = 0.625 and the actor loss -2.5 + MSE
    a_pi, a_data = torch.rand(10, 2), torch.rand(10, 2)
    loss, lam = td3bc_actor_loss(torch.full((2, 10), 4.0), a_pi, a_data, 2.5)
    assert lam.item() == pytest.approx(0.625)
    assert loss.item() == pytest.approx(-2.5 + ((a_pi - a_data) ** 2).mean().item())
    # a perfect decoder gives L_GENTLE = 0 (here: zero outputs and a context set of zeros)
    with torch.no_grad():
        m.dec[-1].weight.zero_()
        m.dec[-1].bias.zero_()
    zero = {k: torch.zeros(3, 1, 8, d) for k, d in (("obs", 2), ("act", 2), ("ctx_rew", 1), ("next_obs", 2))}
    assert m.loss(SimpleNamespace(ctx=zero, c_task=torch.randn(3, m.latent)))[0].item() == 0.0


@pytest.mark.parametrize("seed", range(5))
def test_gentle_early_stopping_is_mbpos_rule_per_task(seed):
    """``track_best`` (all tasks' members at once) against MBPO's loop, one ensemble per task: a member improves
    below 99% of its best; a task's counter resets when any member improved, else grows; at ``patience`` the
    task stops and its members' bests never change again."""
    from tcmrl.methods.gentle import tasks_stopped, track_best

    g = torch.Generator().manual_seed(seed)
    n, M, patience, epochs = 7, 3, 2, 15
    E = n * M
    rate, until = torch.rand(E, generator=g) * 0.3, torch.randint(1, 10, (E,), generator=g)
    curves = torch.stack([torch.exp(-rate * torch.minimum(torch.tensor(e), until)) *
                          (1 + 0.03 * torch.rand(E, generator=g)) for e in range(epochs)])
    best, since = torch.full((E,), float("inf")), torch.zeros(E, dtype=torch.long)
    ref_best, counter, stopped, stop_epoch = [float("inf")] * E, [0] * n, [False] * n, [None] * n
    for e in range(epochs):
        better = track_best(curves[e], best, since, M, patience)
        expect = [False] * E
        for k in range(n):
            if stopped[k]:
                continue
            improved = False
            for j in range(k * M, (k + 1) * M):
                if curves[e, j].item() < 0.99 * ref_best[j]:
                    ref_best[j], expect[j], improved = curves[e, j].item(), True, True
            counter[k] = 0 if improved else counter[k] + 1
            stopped[k] = counter[k] >= patience
            stop_epoch[k] = e if stopped[k] else None
        assert better.tolist() == expect, e
        assert best.tolist() == pytest.approx(ref_best), e
        assert tasks_stopped(since, M, patience).tolist() == stopped, e
    # the case a global rule gets wrong: tasks stop at different epochs
    assert len({x for x in stop_epoch if x is not None}) > 1, stop_epoch


def test_gentle_pretrains_its_ensembles_and_the_faithful_variant_resumes_on_td3bc(data_file, tmp_path):
    cfg = lambda steps: _cfg(data_file, "gentle", variant="faithful", steps=steps, checkpoint_every=10,  # noqa: E731
                             log_every=10)
    full = Trainer(cfg(20), str(tmp_path / "full"))
    assert full.cfg.backbone == "td3bc" and type(full.backbone).__name__ == "TD3BC"
    summary = full.fit(progress=False)
    assert 1 <= summary["pretrain_steps"] <= full.cfg.m.dyn_max_epochs and bool(full.method.dyn_done)
    assert full.method.pool is not None and full.method.pool["obs"].shape[0] == 80 * 4 * full.cfg.m.pool_per_task
    Trainer(cfg(10), str(tmp_path / "part")).fit(progress=False)
    resumed = Trainer(cfg(20), str(tmp_path / "part"), resume=True)
    resumed.fit(progress=False)
    for name, mod in full.agent.modules().items():
        for (k, v), w in zip(mod.state_dict().items(), resumed.agent.modules()[name].state_dict().values()):
            assert torch.equal(v, w), (name, k)
    for k, v in full.backbone.qf_target.state_dict().items():  # TD3+BC's targets are in the checkpoint
        assert torch.equal(v, resumed.backbone.qf_target.state_dict()[k]), k
    logs = [json.loads(x) for x in open(tmp_path / "full" / "metrics.jsonl")]
    assert "bc_lambda" in logs[-1] and "L_rec" in logs[-1]
