"""Each vectorised context loss against a slow, obviously-correct loop, on random inputs
(values and gradients), plus degenerate inputs (K = 2, K = T, one task, padding)."""

import math

import numpy as np
import pytest
import torch

from tcmrl.methods.focal import distance_metric_loss, focal_code_loss
from tcmrl.methods.tcmrl import (
    characteristic_metric,
    characteristic_metric_loss,
    cyclic_losses,
    draw_cm_triples,
    estimator_losses,
)
from tcmrl.nets import mlp


@pytest.fixture(autouse=True)
def float64():
    """Exact comparisons in double precision, restored afterwards (never leaks into other modules)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _grad(fn, *xs):
    xs = [x.detach().clone().requires_grad_(True) for x in xs]
    out = fn(*xs)
    if not out.requires_grad:  # e.g. L_Inv for K = 2: a constant zero
        return out.detach(), tuple(None for _ in xs)
    grads = torch.autograd.grad(out, xs, allow_unused=True)
    return out.detach(), grads


# -- L_Dm (Eq. 20) -----------------------------------------------------------------------------


def slow_dm(c, labels, zeta, eps, agg="pooled"):
    pos, neg = [], []
    for i in range(len(c)):
        for j in range(i + 1, len(c)):
            d2 = sum((c[i, k] - c[j, k]) ** 2 for k in range(c.shape[1]))
            if labels[i] == labels[j]:
                pos.append(d2)
            else:
                neg.append(zeta / (d2 + eps))
    if agg == "pooled":
        return sum(pos + neg) / len(pos + neg)
    return (sum(pos) / len(pos) if pos else 0.0) + (sum(neg) / len(neg) if neg else 0.0)


def slow_focal_code(c, labels, zeta=1.0, eps=0.1):
    pos, neg, n_pos, n_neg = 0.0, 0.0, 0, 0
    d = c.shape[1]
    for i in range(len(c)):
        for j in range(i + 1, len(c)):
            m2 = sum((c[i, k] - c[j, k]) ** 2 for k in range(d)) / d
            if labels[i] == labels[j]:
                pos, n_pos = pos + torch.sqrt(m2 + 1e-3), n_pos + 1
            else:
                neg, n_neg = neg + zeta / (m2 + eps), n_neg + 1
    return pos / (n_pos + 1e-3) + neg / (n_neg + 1e-3)


def test_distance_metric_loss_matches_loop():
    g = torch.Generator().manual_seed(0)
    c = torch.randn(10, 4, generator=g)
    labels = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3, 0, 4])
    for agg in ("pooled", "separate"):
        v, gv = _grad(lambda x: distance_metric_loss(x, labels, 1.5, 0.1, agg), c)
        s, gs = _grad(lambda x: slow_dm(x, labels.tolist(), 1.5, 0.1, agg), c)
        torch.testing.assert_close(v, s)
        torch.testing.assert_close(gv[0], gs[0])
    # separate means weigh the 3 same-task pairs like the 42 different-task ones: attraction counts more
    pooled = distance_metric_loss(c, labels, 1.5, 0.1, "pooled")
    assert distance_metric_loss(c, labels, 1.5, 0.1, "separate") != pooled


def test_focal_code_loss_matches_loop_and_hand_values():
    g = torch.Generator().manual_seed(3)
    c = torch.randn(9, 5, generator=g)
    labels = torch.tensor([0, 0, 1, 1, 2, 2, 3, 0, 4])
    v, gv = _grad(lambda x: focal_code_loss(x, labels), c)
    s, gs = _grad(lambda x: slow_focal_code(x, labels.tolist()), c)
    torch.testing.assert_close(v, s)
    torch.testing.assert_close(gv[0], gs[0])
    # BASELINES.md §4: different-task contexts (0, 0) and (1, 1) give 1 / 1.1 / 1.001 = 0.9082
    two = focal_code_loss(torch.tensor([[0.0, 0.0], [1.0, 1.0]]), torch.tensor([0, 1]))
    assert two.item() == pytest.approx(1 / 1.1 / 1.001) and round(two.item(), 4) == 0.9082
    # a same-task copy of the first adds a positive pair sqrt(1e-3) / 1.001 (and a second negative pair)
    three = focal_code_loss(torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]]), torch.tensor([0, 1, 0]))
    assert three.item() == pytest.approx(math.sqrt(1e-3) / 1.001 + 2 / 1.1 / 2.001)


# -- L_r, L_s (Eq. 2) --------------------------------------------------------------------------


def test_estimator_losses_match_loop():
    g = torch.Generator().manual_seed(1)
    B, J, T, o, a, z = 3, 2, 5, 3, 2, 4
    r_est, s_est = mlp(o + a + z, 1, 8, 1), mlp(o + a + z, o, 8, 1)
    ctx = {"obs": torch.randn(B, J, T, o, generator=g), "act": torch.randn(B, J, T, a, generator=g),
           "ctx_rew": torch.randn(B, J, T, 1, generator=g), "next_obs": torch.randn(B, J, T, o, generator=g)}
    mask = torch.ones(B, J, T, dtype=torch.bool)
    mask[1, 0, 3:] = False  # a sequence that ended early
    c_seq = torch.randn(B, J, z, generator=g)

    def slow(c):
        lr = ls = 0.0
        n = 0
        for b in range(B):
            for j in range(J):
                jj = (j + 1) % J  # context j predicts the next sequence of its task
                for t in range(T):
                    if not mask[b, jj, t]:
                        continue
                    x = torch.cat([ctx["obs"][b, jj, t], ctx["act"][b, jj, t], c[b, j]])
                    lr = lr + (r_est(x)[0] - ctx["ctx_rew"][b, jj, t, 0]) ** 2
                    s_hat = ctx["obs"][b, jj, t] + s_est(x)
                    ls = ls + ((s_hat - ctx["next_obs"][b, jj, t]) ** 2).mean()
                    n += 1
        return lr / n, ls / n

    for k in range(2):
        v, gv = _grad(lambda c: estimator_losses(r_est, s_est, c, ctx, mask)[k], c_seq)
        s, gs = _grad(lambda c: slow(c)[k], c_seq)
        torch.testing.assert_close(v, s)
        torch.testing.assert_close(gv[0], gs[0])
    # a subset of steps equals the loop restricted to those steps
    steps = torch.tensor([0, 2, 3])
    keep = torch.zeros(T, dtype=torch.bool)
    keep[steps] = True
    full_mask = mask.clone()
    mask &= keep
    for k in range(2):
        v = estimator_losses(r_est, s_est, c_seq, ctx, full_mask, steps)[k]
        torch.testing.assert_close(v, slow(c_seq)[k])


# -- L_Cm (Eq. 5-9) ----------------------------------------------------------------------------


@pytest.mark.parametrize("state_norm", ["l2", "l1"])
def test_characteristic_metric_terms_are_its_reward_and_state_terms_apart(state_norm):
    """``terms=True``: per pair, the mean over anchors of |r̂_i - r̂_j| and of the state norm of ŝ_i - ŝ_j (a loop
    over pairs and anchors), whose sum is d_Cm itself (scripts/diagnose_context_terms.py reads them apart)."""
    g = torch.Generator().manual_seed(3)
    P, n, o, a, z = 5, 7, 4, 2, 3
    r_est, s_est = mlp(o + a + z, 1, 16, 2), mlp(o + a + z, o, 16, 2)
    c_i, c_j = torch.randn(P, z, generator=g), torch.randn(P, z, generator=g)
    obs, act = torch.randn(P, n, o, generator=g), torch.randn(P, n, a, generator=g)
    with torch.no_grad():
        d_r, d_s = characteristic_metric(r_est, s_est, c_i, c_j, obs, act, state_norm, terms=True)
        whole = characteristic_metric(r_est, s_est, c_i, c_j, obs, act, state_norm)
        for p in range(P):
            x = [[torch.cat([obs[p, t], act[p, t], c]) for c in (c_i[p], c_j[p])] for t in range(n)]
            r = [float((r_est(xi) - r_est(xj)).abs()[0]) for xi, xj in x]
            ds = [s_est(xi) - s_est(xj) for xi, xj in x]
            s = [float(d.norm() if state_norm == "l2" else d.abs().sum()) for d in ds]
            assert float(d_r[p]) == pytest.approx(np.mean(r), rel=1e-9)
            assert float(d_s[p]) == pytest.approx(np.mean(s), rel=1e-9)
    torch.testing.assert_close(d_r + d_s, whole)


@pytest.mark.parametrize("detach,state_norm,form", [(True, "l2", "squared"), (False, "l2", "squared"),
                                                     (True, "l1", "squared"), (False, "l1", "squared"),
                                                     (True, "l2", "distance"), (False, "l2", "distance"),
                                                     (True, "l2", "huber"), (False, "l1", "huber")])
def test_characteristic_metric_loss_matches_loop(detach, state_norm, form):
    """Each ``cm_form`` against its formula written per pair: Eq. 9's (d_Cm^2 - d^2)^2, (d_Cm - d)^2, and for
    "huber" r^2 where |r| <= delta, else 2 delta (|r| - delta / 2), with r = d_Cm^2 - d^2 (both branches taken)."""
    g = torch.Generator().manual_seed(2)
    N, P, n, o, a, z = 6, 7, 4, 3, 2, 5
    r_est, s_est = mlp(o + a + z, 1, 8, 1), mlp(o + a + z, o, 8, 1)
    c = torch.randn(N, z, generator=g)
    i = torch.randint(0, N, (P,), generator=g)
    j = torch.randint(0, N, (P,), generator=g)
    so, sa = torch.randn(P, n, o, generator=g), torch.randn(P, n, a, generator=g)

    def slow(cc):
        total = 0.0
        for p in range(P):
            ci, cj = cc[i[p]], cc[j[p]]
            if detach:
                ci_t, cj_t = ci.detach(), cj.detach()
            else:
                ci_t, cj_t = ci, cj
            dcm = 0.0
            for t in range(n):
                xi, xj = torch.cat([so[p, t], sa[p, t], ci_t]), torch.cat([so[p, t], sa[p, t], cj_t])
                # Eq. 5-7 with the ground truth written out: it cancels in the difference.
                r_true, s_true = 0.3, so[p, t] * 0.7
                r_acc_i, r_acc_j = r_est(xi)[0] - r_true, r_est(xj)[0] - r_true
                s_acc_i = (so[p, t] + s_est(xi)) - s_true
                s_acc_j = (so[p, t] + s_est(xj)) - s_true
                ds = s_acc_i - s_acc_j
                s_term = torch.sqrt((ds ** 2).sum()) if state_norm == "l2" else ds.abs().sum()
                dcm = dcm + abs(r_acc_i - r_acc_j) + s_term
            dcm = dcm / n
            if detach:
                dcm = dcm.detach()
            d = torch.sqrt(((ci - cj) ** 2).sum())
            r = dcm ** 2 - d ** 2
            if form == "squared":
                total = total + r ** 2
            elif form == "distance":
                total = total + (dcm - d) ** 2
            else:
                residuals.append(float(r.detach()))
                total = total + (r ** 2 if abs(r) <= delta else 2 * delta * (abs(r) - delta / 2))
        return total / P

    # avoid i == j pairs for the sqrt in the slow loop's gradient
    j = torch.where(i == j, (j + 1) % N, j)
    delta, residuals = 1.0, []
    if form == "huber":  # delta at the residuals' median, so that half the pairs take each branch
        slow(c)
        delta, residuals = float(np.median(np.abs(residuals))), []
    v, gv = _grad(lambda cc: characteristic_metric_loss(r_est, s_est, cc, i, j, so, sa, detach, state_norm,
                                                        form=form, huber_delta=delta), c)
    s, gs = _grad(slow, c)
    torch.testing.assert_close(v, s)
    torch.testing.assert_close(gv[0], gs[0])
    if form == "huber":
        assert min(map(abs, residuals)) <= delta < max(map(abs, residuals))


def test_cm_triples_cover_the_three_cases():
    rng = np.random.default_rng(0)
    B, J, P = 8, 2, 3000
    i, j, k, case = draw_cm_triples(B, J, P, rng)
    ti, tj = i // J, j // J
    real = np.where((ti == tj) & (tj == k), 0, np.where((ti != tj) & (tj != k) & (ti != k), 2, 1))
    np.testing.assert_array_equal(case, real)
    freq = np.bincount(case, minlength=3) / P
    assert np.all(np.abs(freq - 1 / 3) < 0.02), freq
    assert np.all(i != j)  # partners are other sequences (same task: the other trajectory)
    assert np.all((0 <= k) & (k < B))
    # two-equal case uses all three sub-patterns
    two = case == 1
    assert {(a == b, b == c) for a, b, c in zip(ti[two], tj[two], k[two])} == {(True, False), (False, False),
                                                                             (False, True)}
    # degenerate batches: one task -> only all-equal; two tasks -> never all-distinct
    assert set(draw_cm_triples(1, 2, 30, rng)[3]) == {0}
    assert 2 not in set(draw_cm_triples(2, 2, 300, rng)[3])


# -- L_Cycl (Eq. 10-15) --------------------------------------------------------------------------


def slow_cyclic(c, valid, labels, W, inv, K):
    N, T, z = c.shape
    mean = lambda a, s, e: sum(c[a, u] for u in range(s, e + 1)) / (e - s + 1)  # noqa: E731
    win_ok = lambda a, t: all(valid[a, u] for u in range(t, t + K))  # noqa: E731
    out = []
    for direction in ("for", "back"):
        total, cnt = 0.0, 0
        for t in range(T - K + 1):
            for a in range(N):
                if not win_ok(a, t):
                    continue
                if direction == "for":
                    prior, tgt = mean(a, t, t + K - 2), lambda b: c[b, t + K - 1]  # noqa: E731
                else:
                    prior, tgt = mean(a, t + 1, t + K - 1), lambda b: c[b, t]  # noqa: E731
                num = torch.exp(prior @ W @ tgt(a))
                den = num + sum(torch.exp(prior @ W @ tgt(b)) for b in range(N)
                                if b != a and labels[b] != labels[a] and win_ok(b, t))
                total = total - torch.log(num / den)
                cnt += 1
        out.append(total / max(cnt, 1))
    total, cnt = 0.0, 0
    if K > 2:
        for t in range(T - K + 1):
            for a in range(N):
                if win_ok(a, t):
                    pred = inv(torch.cat([c[a, t], c[a, t + K - 1]]))
                    total = total + ((pred - mean(a, t + 1, t + K - 2)) ** 2).mean()
                    cnt += 1
    out.append(total / max(cnt, 1) if cnt else torch.zeros(()))
    return out


@pytest.mark.parametrize("K,T,labels,pad", [
    (4, 9, [0, 0, 1, 1, 2, 2], False),   # typical: two sequences per task
    (4, 9, [0, 0, 1, 1, 2, 2], True),    # with an early-terminated sequence
    (2, 6, [0, 1, 2], False),            # K = 2: no intermediate steps, L_Inv = 0
    (6, 6, [0, 0, 1, 1], False),         # K = T: a single window
    (3, 5, [0, 0], False),               # a batch of one task: no negatives
])
def test_cyclic_losses_match_loop(K, T, labels, pad):
    g = torch.Generator().manual_seed(3)
    N, z = len(labels), 3
    c = torch.randn(N, T, z, generator=g)
    valid = torch.ones(N, T, dtype=torch.bool)
    if pad:
        valid[2, T - 3:] = False
    W = torch.randn(z, z, generator=g) * 0.5
    inv = mlp(2 * z, z, 6, 1)
    lab = torch.tensor(labels)
    for k in range(3):
        v, gv = _grad(lambda cc, ww: cyclic_losses(cc, valid, lab, ww, inv, K)[k], c, W)
        s, gs = _grad(lambda cc, ww: slow_cyclic(cc, valid, labels, ww, inv, K)[k], c, W)
        torch.testing.assert_close(v, s.reshape(()) if torch.is_tensor(s) else torch.tensor(float(s)))
        for a_, b_ in zip(gv, gs):
            if b_ is None:
                assert a_ is None or torch.all(a_ == 0)
            else:
                torch.testing.assert_close(a_, b_)
    if K == 2:
        assert cyclic_losses(c, valid, lab, W, inv, K)[2].item() == 0.0
    if len(set(labels)) == 1:  # one task: the only candidate is the positive itself
        assert abs(cyclic_losses(c, valid, lab, W, inv, K)[0].item()) < 1e-12


def test_cyclic_window_subset_matches_loop_on_those_windows():
    g = torch.Generator().manual_seed(4)
    N, T, z, K = 4, 10, 3, 3
    c = torch.randn(N, T, z, generator=g)
    valid = torch.ones(N, T, dtype=torch.bool)
    lab = torch.tensor([0, 0, 1, 2])
    W, inv = torch.randn(z, z, generator=g), mlp(2 * z, z, 4, 1)
    starts = [1, 4, 7]
    sub = cyclic_losses(c, valid, lab, W, inv, K, starts=starts)
    # the loop over all windows, restricted to the chosen starts = the mean of per-window losses
    per_window = [cyclic_losses(c[:, s:s + K], valid[:, s:s + K], lab, W, inv, K) for s in starts]
    for k in range(3):
        torch.testing.assert_close(sub[k], torch.stack([w[k] for w in per_window]).mean())


def test_cyclic_k_larger_than_sequence_is_an_error():
    with pytest.raises(ValueError, match="exceeds"):
        cyclic_losses(torch.randn(2, 4, 3), torch.ones(2, 4, dtype=torch.bool), torch.tensor([0, 1]),
                      torch.eye(3), mlp(6, 3, 4, 1), 5)


def test_info_nce_of_perfectly_separated_tasks_is_small():
    # Contexts constant within a task and orthogonal across tasks, W = scale * I: loss -> 0.
    z, T = 4, 8
    base = torch.eye(z) * 10
    c = base[:, None, :].expand(z, T, z).clone()
    l_for, l_back, _ = cyclic_losses(c, torch.ones(z, T, dtype=torch.bool), torch.arange(z), torch.eye(z), None, 4,
                                     use_inv=False)
    assert l_for.item() < 1e-6 and l_back.item() < 1e-6
    assert math.isfinite(l_for.item())


def test_adam_matches_torch_fused_adam_and_shares_its_state_dict():
    from tcmrl.optim import Adam

    torch.manual_seed(0)
    ref_params = [torch.randn(5, 3, requires_grad=True), torch.randn(3, requires_grad=True)]
    ours_params = [p.detach().clone().requires_grad_(True) for p in ref_params]
    ref, ours = torch.optim.Adam(ref_params, lr=1e-2, fused=True), Adam(ours_params, lr=1e-2)
    for step in range(4):
        g = [torch.randn_like(p) for p in ref_params]
        for ps, opt in ((ref_params, ref), (ours_params, ours)):
            opt.zero_grad()
            for p, gg in zip(ps, g):
                if step or p.dim() == 2:  # the bias gets no gradient on the first step (lazy state)
                    p.grad = gg.clone()
            opt.step()
        for a, b in zip(ref_params, ours_params):
            assert torch.equal(a, b)
    # state dicts travel both ways and continue identically
    again = Adam([p.detach().clone().requires_grad_(True) for p in ref_params], lr=1e-2)
    again.load_state_dict(ref.state_dict())
    ref.load_state_dict(ours.state_dict())
    g = [torch.randn_like(p) for p in ref_params]
    for ps, opt in ((ref_params, ref), (again.params, again)):
        for p, gg in zip(ps, g):
            p.grad = gg.clone()
        opt.step()
    for a, b in zip(ref_params, again.params):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="state for 2 parameters, this optimiser has 3"):
        Adam([torch.zeros(1, requires_grad=True)] * 3, lr=1.0).load_state_dict(ref.state_dict())
