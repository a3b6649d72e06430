"""What each TCMRL term does to the contexts at a run's checkpoint (read-only; nothing is written or stepped).

For a few meta-batches of the run's own sampler:
- per term (L_r, L_s, L_Dm, L_Cm, L_For, L_Back, L_Inv and their sum, with the run's weights), the gradient g of
  the term with respect to the encoder's pre-tanh outputs u of every context transition: its norm beside the
  sum's, and the outward push per unit, mean(-g * sign(u)) / mean|g| (> 0: a descent step grows |u|, towards
  saturation), averaged over the live units and over the constant ones (spread < 1% of the widest);
- L_Cm's target against the context distance (Eq. 9 asks d_Cm^2 = ||c_i - c_j||^2): their means over the
  method's own pairs, by same-task pairs and different-task pairs, and the share of different-task pairs whose
  d_Cm is below the distance (there L_Cm pulls the two contexts together); and d_Cm's two terms apart, the reward
  estimates' |r̂_i - r̂_j| and the state estimates' ||ŝ_i - ŝ_j||, by same-task and different-task pairs (a term
  whose different-task mean is no larger than its same-task mean carries no task into the target);
- the Adam step of the encoder's output layer, |m_hat / sqrt(v_hat)| per row, live against constant units;
- the last hidden layer's ReLU features (the output layer's input): their mean norm, the share of units that
  are 0 for every transition of the batches, and the cosine of the output rows to the mean feature.

    python scripts/diagnose_context_terms.py runs/v2/cheetah-vel/tcmrl-full/seed0 [--batches 3]
        [--checkpoint runs/v2/cheetah-vel/tcmrl-full/seed0/checkpoints/step-0002500.pt]

``--checkpoint``: read a kept checkpoint (``keep_every``) instead of the run's latest.

The run is opened read-only (no lock, nothing written), so a run still training can be read as it goes: its
checkpoint is replaced atomically. It loads the run's whole dataset, as training does (cheetah `fast`: 3.4 GB).
"""

import dataclasses
import os
import sys
import tempfile

import numpy as np
import torch

from tcmrl.cli import POSITIVE, _Parser
from tcmrl.config import load_config
from tcmrl.errors import TcmrlError
from tcmrl.methods.tcmrl import characteristic_metric, draw_cm_triples
from tcmrl.train import Trainer

TERMS = {"L_r": dict(w_s=0, w_dm=0, w_cm=0, w_cycl=0), "L_s": dict(w_r=0, w_dm=0, w_cm=0, w_cycl=0),
         "L_Dm": dict(w_r=0, w_s=0, w_cm=0, w_cycl=0), "L_Cm": dict(w_r=0, w_s=0, w_dm=0, w_cycl=0),
         "L_For": dict(w_r=0, w_s=0, w_dm=0, w_cm=0, use_back=False, use_inv=False),
         "L_Back": dict(w_r=0, w_s=0, w_dm=0, w_cm=0, use_for=False, use_inv=False),
         "L_Inv": dict(w_r=0, w_s=0, w_dm=0, w_cm=0, use_for=False, use_back=False), "sum": {}}


def main() -> None:
    p = _Parser(prog=os.path.basename(__file__))  # the CLI's: usage errors are one line, exit 2
    p.add_argument("run")
    p.add_argument("--batches", type=POSITIVE, default=3)
    p.add_argument("--checkpoint", default="", help="a kept checkpoint of the run (default: its latest)")
    a = p.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(f"{a.run}/config.json")
    if cfg.method != "tcmrl":
        raise TcmrlError(f"{a.run}/config.json: method {cfg.method!r}; this looks at TCMRL's terms")
    tr = trainer_at(a.run, cfg, a.checkpoint) if a.checkpoint else Trainer(cfg, a.run, resume=True, read_only=True)
    report(tr, a)


def trainer_at(run: str, cfg, checkpoint: str, changed: bool = False) -> Trainer:
    """A read-only Trainer of ``run`` at ``checkpoint`` (a kept one): the run's files beside it in a temporary
    directory, as the run directory's own would be; ``changed``: with ``cfg`` written as its config.json
    (``replay_window.py``'s ``--set``) instead of the run's."""
    if not os.path.isfile(checkpoint):
        raise TcmrlError(f"{checkpoint}: no such checkpoint")
    with tempfile.TemporaryDirectory() as tmp:
        for f in ("split.json", "run.json") if changed else ("config.json", "split.json", "run.json"):
            if os.path.exists(os.path.join(run, f)):
                os.symlink(os.path.abspath(os.path.join(run, f)), os.path.join(tmp, f))
        if changed:
            with open(os.path.join(tmp, "config.json"), "w") as fh:
                fh.write(cfg.to_json())
        os.symlink(os.path.abspath(checkpoint), os.path.join(tmp, "checkpoint.pt"))
        return Trainer(cfg, tmp, resume=True, read_only=True)


def report(tr, a) -> None:
    out_layer = [m for m in tr.encoder.modules() if isinstance(m, torch.nn.Linear)][-1]
    cap, feats = {}, []
    out_layer.register_forward_hook(lambda m, i, o: cap.__setitem__("u", o))
    out_layer.register_forward_hook(lambda m, i, o: feats.append(i[0].detach().reshape(-1, i[0].shape[-1])))
    base, grads, cm = tr.method.cfg, {k: [] for k in TERMS}, []
    for b_i in range(a.batches):
        rl, ctx = tr.sample()
        for name, over in TERMS.items():
            tr.method.cfg = dataclasses.replace(base, **over)
            b = tr.context_batch(rl, ctx, np.random.default_rng([b_i, 1]), torch.Generator().manual_seed(b_i))
            b.train = False
            g, = torch.autograd.grad(tr.method.loss(b)[0], cap["u"])
            u = cap["u"].detach()
            grads[name].append((g.reshape(-1, u.shape[-1]), u.reshape(-1, u.shape[-1])))
        with torch.no_grad():
            B, J, _, z = b.c_t.shape
            c = b.c_seq.reshape(B * J, z)
            i, j, k, case = draw_cm_triples(B, J, B * J, np.random.default_rng(b_i))
            n = min(base.cm_anchor, rl["obs"].shape[1])
            kt = torch.as_tensor(k, device=c.device)
            # d_Cm = reward term + state term; the reward term does not depend on the state norm
            (d_r, d_s), (_, d_s1) = (characteristic_metric(tr.method.r_est, tr.method.s_est, c[i], c[j],
                                                           rl["obs"][kt, :n], rl["act"][kt, :n], norm, terms=True)
                                     for norm in ("l2", "l1"))
            d_cm, d_l1 = d_r + d_s, d_r + d_s1
            cm.append((d_cm, (c[i] - c[j]).norm(dim=-1), torch.as_tensor(i // J == j // J), d_l1, d_r, d_s))
    tr.method.cfg = base
    u_all = torch.cat([u for _, u in grads["sum"]])
    spread = torch.tanh(u_all).std(0)
    live = spread >= 0.01 * spread.max()
    print(f"{a.run}: step {tr.step}; {int(live.sum())} live units, {int((~live).sum())} constant; mean |u| "
          f"{float(u_all.abs().mean(0)[live].mean()):.2f} live, "
          + (f"{float(u_all.abs().mean(0)[~live].mean()):.2f} constant" if (~live).any() else "no constant unit"))
    ref = torch.cat([g for g, _ in grads["sum"]]).norm()
    for name in TERMS:
        g, u = (torch.cat(x) for x in zip(*grads[name]))
        push = (-(g * torch.sign(u))).mean(0) / g.abs().mean(0).clamp_min(1e-30)
        print(f"  {name:6s} |g| / |g_sum| {float(g.norm() / ref):.3f}; outward push: live units "
              f"{float(push[live].mean()):+.3f}"
              + (f", constant units {float(push[~live].mean()):+.3f}" if (~live).any() else ""))
    d_cm, d, same, d_l1, d_r, d_s = (torch.cat(x) for x in zip(*cm))
    print(f"  L_Cm pairs: same task d_Cm {float(d_cm[same].mean()):.3f} vs ||c_i - c_j|| {float(d[same].mean()):.3f}; "
          f"different tasks d_Cm {float(d_cm[~same].mean()):.3f} vs {float(d[~same].mean()):.3f}, correlation "
          f"{float(np.corrcoef(d_cm[~same].cpu(), d[~same].cpu())[0, 1]):.3f}, d_Cm below the distance in "
          f"{float((d_cm[~same] < d[~same]).double().mean()):.3f} of them; with the state term in L1 (Eq. 7 names "
          f"no norm): different tasks {float(d_l1[~same].mean()):.3f}")
    print(f"  d_Cm's terms, same task / different tasks: reward |r̂_i - r̂_j| {float(d_r[same].mean()):.4f} / "
          f"{float(d_r[~same].mean()):.4f}, state ||ŝ_i - ŝ_j|| {float(d_s[same].mean()):.4f} / "
          f"{float(d_s[~same].mean()):.4f}")
    w = out_layer.weight
    st = tr.opt.state.get(next(i for i, q in enumerate(tr.opt.params) if q is w))
    if st is not None:
        b1, b2 = tr.opt.betas
        t = float(st["step"])
        step = (st["exp_avg"] / (1 - b1 ** t)) / ((st["exp_avg_sq"] / (1 - b2 ** t)).sqrt() + tr.opt.eps)
        per_row = step.abs().mean(1)
        print(f"  Adam |m/sqrt(v)| of the output layer's rows: live {float(per_row[live].mean()):.3f}"
              + (f", constant {float(per_row[~live].mean()):.3f}" if (~live).any() else ""))
    f = torch.cat(feats)
    cos = torch.nn.functional.cosine_similarity(w.detach(), f.mean(0)[None], dim=-1).abs()
    print(f"  last hidden features: mean norm {float(f.norm(dim=-1).mean()):.2f}, units 0 for every transition "
          f"{float((f <= 0).all(0).double().mean()):.2f}; |cosine| of output rows to the mean feature: live "
          f"{float(cos[live].mean()):.3f}" + (f", constant {float(cos[~live].mean()):.3f}" if (~live).any() else ""))


if __name__ == "__main__":
    try:
        main()
    except TcmrlError as e:  # bad input: one line, status 2, as the CLI
        sys.exit(print(f"diagnose_context_terms.py: error: {e}", file=sys.stderr) or 2)
