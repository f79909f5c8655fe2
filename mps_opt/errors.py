"""Errors raised on bad input. Each names the file (and record) it is about, so the CLI
can print it as one line and exit 2."""

from __future__ import annotations


class MpsOptError(Exception):
    """Base class of the errors the CLI reports as one line with exit code 2."""


class InputError(MpsOptError):
    """A file could not be read or does not hold what it should."""

    def __init__(self, path, problem: str, record: int | None = None):
        self.path = str(path)
        self.problem = problem
        self.record = record
        where = self.path if record is None else f"{self.path} (record {record})"
        super().__init__(f"{where}: {problem}")


class ConfigError(MpsOptError):
    """A config file or override is invalid; the message names file and key."""


class RolloutsError(MpsOptError):
    """Rollouts do not match the scenario or the challenge specification."""


class BackendUnavailable(MpsOptError):
    """A solver / proposal / executor backend is unknown or its package is missing."""
