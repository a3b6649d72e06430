"""Replay a window of a run's training from a kept checkpoint, step by step, with a change (read-only).

The run's sampler state is in the checkpoint, so the replay draws the same batches as the run did: a change
(a config field by ``--set``, or a bound on the encoder's gradient norm by ``--clip-encoder-grad``) is then
compared with the run on the very steps where something happened (Ant-Goal TCMRL's L_Cm burst at 3,673-3,690,
docs/results.md session 27). Prints per step L_Cm, L_Dm, the encoder's gradient norm (before any clip), the last
hidden layer's mean feature norm and the tanh units at one sign for the whole batch; nothing is written.

    python scripts/replay_window.py RUN RUN/checkpoints/step-0003600.pt 120 [--set enc_preact_reg=0.01]
        [--clip-encoder-grad 20]
"""

import os
import sys

import torch
from diagnose_context_terms import trainer_at  # (scripts/: this file's directory is on sys.path)

from tcmrl.cli import POSITIVE, _Parser
from tcmrl.config import load_config, with_overrides
from tcmrl.errors import TcmrlError


def main() -> None:
    p = _Parser(prog=os.path.basename(__file__))  # the CLI's: usage errors are one line, exit 2
    p.add_argument("run")
    p.add_argument("checkpoint")
    p.add_argument("steps", type=POSITIVE)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--clip-encoder-grad", type=float, default=0.0)
    a = p.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(os.path.join(a.run, "config.json"))
    items = dict(kv.split("=", 1) for kv in a.set if "=" in kv)
    if len(items) != len(a.set):
        raise TcmrlError("--set expects key=value")
    cfg = with_overrides(cfg, items, "--set", text=True)
    tr = trainer_at(a.run, cfg, a.checkpoint, changed=True)
    out_layer = [m for m in tr.encoder.modules() if isinstance(m, torch.nn.Linear)][-1]
    seen = {}
    out_layer.register_forward_hook(lambda m, i, o: seen.update(f=i[0].detach(), u=o.detach()))
    enc = [q for q in tr.encoder.parameters()]
    norms = []
    step = tr.opt.step

    def clipped_step():  # the encoder's gradient, measured, then bounded (if asked) before the one Adam step
        norms.append(float(torch.nn.utils.clip_grad_norm_(enc, a.clip_encoder_grad or float("inf"))))
        step()

    tr.opt.step = clipped_step
    for _ in range(a.steps):
        logs = tr.train_step()
        tr.step += 1
        f, c = seen["f"].reshape(-1, seen["f"].shape[-1]), torch.tanh(seen["u"].reshape(-1, seen["u"].shape[-1]))
        dead = int(((c > 0.99).all(0) | (c < -0.99).all(0)).sum())
        print(f"{tr.step} L_Cm {logs['L_Cm']:.3f} L_Dm {logs['L_Dm']:.3f} |g_enc| {norms[-1]:.2f} "
              f"feat {float(f.norm(dim=-1).mean()):.2f} dead {dead}", flush=True)


if __name__ == "__main__":
    try:
        main()
    except TcmrlError as e:  # bad input: one line, status 2, as the CLI
        sys.exit(print(f"replay_window.py: error: {e}", file=sys.stderr) or 2)
