"""Methods: context objectives over the shared backbone, registered by name (``METHODS``)."""

from tcmrl.methods import focal, tcmrl  # noqa: F401  (registers "focal" and "tcmrl")
from tcmrl.methods.base import METHODS, ContextBatch, ContextMethod, get_method, register

__all__ = ["METHODS", "ContextBatch", "ContextMethod", "get_method", "register"]
