"""Table 1's context metrics and what lies under them (``context_geometry``) for a run's current checkpoint,
without a meta-test: the offline-trajectory contexts (10 per task, all tasks) exactly as ``tcmrl evaluate``
computes them. Cheap enough to watch a run in training (it reads the checkpoint, which is written atomically).

    python scripts/diagnose_context_geometry.py runs/v2/hopper-rand-params/tcmrl-full/seed0 [--data PATH]
"""

import os
import sys

import numpy as np
import torch

from tcmrl.agent import Agent, load_run_data, read_split
from tcmrl.analysis.contexts import context_geometry, context_metrics
from tcmrl.cli import POSITIVE, _Parser
from tcmrl.data import TaskData
from tcmrl.envs import get_family
from tcmrl.errors import TcmrlError
from tcmrl.evaluation import offline_trajectory_contexts


def main() -> None:
    p = _Parser(prog=os.path.basename(__file__))  # the CLI's: usage errors are one line, exit 2
    p.add_argument("run")
    p.add_argument("--data", help="the run's dataset at another path (checked against run.json)")
    p.add_argument("--per-task", type=POSITIVE, default=10)
    a = p.parse_args()
    torch.set_num_threads(1)
    agent = Agent.load(a.run)
    cfg = agent.cfg
    fam = get_family(cfg.family, **read_split(a.run, cfg))
    ds = load_run_data(a.run, cfg, a.data)
    ids, c = offline_trajectory_contexts(agent, TaskData.from_dataset(ds, "all"), a.per_task, seed=0)
    scalar = None if fam.spec.task_scalar is None else np.array([fam.spec.task_scalar(fam.task_params(int(i)))
                                                                for i in ids])
    flat = c.reshape(-1, c.shape[-1])
    print(f"{a.run}: step {agent.step}, {len(ids)} tasks x {c.shape[1]} offline-trajectory contexts of {c.shape[-1]}")
    for name, m in (("table 1", context_metrics(flat, np.repeat(ids, c.shape[1]))),
                    ("geometry", context_geometry(c, scalar))):
        print(f"  {name}: " + ", ".join(f"{k} {v:.4g}" for k, v in m.items()))
    print("  spread per unit: " + " ".join(f"{v:.3f}" for v in flat.std(0)))


if __name__ == "__main__":
    try:
        main()
    except TcmrlError as e:  # bad input: one line, status 2, as the CLI
        sys.exit(print(f"diagnose_context_geometry.py: error: {e}", file=sys.stderr) or 2)
