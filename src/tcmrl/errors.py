"""Exceptions raised for bad user input. The CLI prints them as one line and exits with status 2."""


class TcmrlError(Exception):
    """Base class of every error caused by bad input (names, ids, shapes, files, configs)."""


class UnknownFamilyError(TcmrlError, KeyError):
    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class TaskError(TcmrlError, ValueError):
    """A task id out of range or malformed task parameters."""


class ActionError(TcmrlError, ValueError):
    """An action of the wrong shape or with non-finite entries."""


class DataError(TcmrlError, ValueError):
    """A dataset file that is missing, corrupt, of the wrong schema or inconsistent."""


class ConfigError(TcmrlError, ValueError):
    """A configuration value or run directory that cannot be used."""
