"""tcmrl: context-based offline meta-reinforcement learning (TCMRL and baselines).

Public API::

    import tcmrl
    fam = tcmrl.envs.get_family("point-robot")
    policy = tcmrl.load_run("runs/pr-tcmrl")   # a trained run as a meta-policy over n tasks
    policy.reset(n); a = policy.act(obs); policy.observe(obs, a, r, next_obs)
"""

__version__ = "0.1.0"

from tcmrl import envs  # noqa: E402  (registers the Gymnasium ids)
from tcmrl.errors import TcmrlError  # noqa: E402


def load_run(run_dir: str, seed: int = 0):
    """The meta-policy of a trained run (``tcmrl.agent.MetaPolicy``); reads no dataset."""
    from tcmrl.agent import load_run as _load

    return _load(run_dir, seed)


__all__ = ["envs", "TcmrlError", "__version__", "load_run"]
