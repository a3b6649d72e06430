"""Ray, started the same way by every command that fans out (``tcmrl sweep``, ``tcmrl collect``).

With ``RAY_ADDRESS`` set, the driver joins that cluster and the cluster decides the CPUs (passing
``num_cpus`` to ``ray.init`` for an existing cluster raises); otherwise a local instance with
``workers`` CPUs (0 = all) is started. A cluster needs a file system shared by all nodes for the
run and data directories: tasks write their results there, not back through Ray.
"""

from __future__ import annotations

import os

from tcmrl.errors import ConfigError


def init_ray(workers: int = 0):
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install 'tcmrl[ray]'") from None
    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS")
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers or None, include_dashboard=False, log_to_driver=False)
    return ray
