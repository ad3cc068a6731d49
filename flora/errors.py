"""User-facing errors. The CLI maps them to exit code 2 with the message alone (no traceback)."""

from __future__ import annotations


class FloraError(Exception):
    """An error caused by the user's input: bad config, bad file, wrong env. Exit code 2."""

    exit_code = 2


class ConfigError(FloraError):
    """A config value is invalid. ``key`` is the dotted path of the offending field."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}" if key else message)


class DataError(FloraError):
    """A file (bank, checkpoint, spec) is missing, truncated or belongs to something else."""


class BudgetExceeded(FloraError):
    """The oracle was asked about more pairs than its remaining budget allows."""
