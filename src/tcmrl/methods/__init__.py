"""Methods: context objectives over the shared backbone, one file each, registered by name (``METHODS``).

The rest of the library asks this registry (names, paper labels, configs, variants); no method is
named outside this package. ``FLAGSHIP`` is the paper's method, ``REFERENCE`` the baseline it is
benchmarked against (``tcmrl bench overhead``).
"""

from tcmrl.methods import anole, corro, csro, ertrl, focal, gentle, idaq, tcmrl, unicorn  # noqa: F401  (registers each)
from tcmrl.methods.base import DEFAULT_METHOD, METHODS, ContextBatch, ContextMethod, TrainView, get_method, register

FLAGSHIP = DEFAULT_METHOD
REFERENCE = focal.FOCAL.name

__all__ = ["DEFAULT_METHOD", "FLAGSHIP", "METHODS", "REFERENCE", "ContextBatch", "ContextMethod", "TrainView",
           "get_method", "register"]
