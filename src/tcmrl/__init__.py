"""tcmrl: context-based offline meta-reinforcement learning (TCMRL and baselines).

Public API::

    import tcmrl
    fam = tcmrl.envs.get_family("point-robot")
"""

__version__ = "0.1.0"

from tcmrl import envs  # noqa: E402  (registers the Gymnasium ids)
from tcmrl.errors import TcmrlError  # noqa: E402

__all__ = ["envs", "TcmrlError", "__version__"]
