"""Errors a user can act on.

A `DriveposeError` carries three parts: *what* went wrong, *where* (file, field, sensor ...) and the *fix*.
The CLI prints them on one line and exits 1; library users can catch the subclasses.
"""
from __future__ import annotations


class DriveposeError(Exception):
    """An error with a one-line explanation: what, where, how to fix it."""

    def __init__(self, what: str, where: str | None = None, fix: str | None = None):
        self.what = what
        self.where = where
        self.fix = fix
        super().__init__(self.one_line())

    def one_line(self) -> str:
        parts = [self.what]
        if self.where:
            parts.append(f"({self.where})")
        text = " ".join(parts)
        if self.fix:
            text += f"; fix: {self.fix}"
        return text


class SceneFormatError(DriveposeError):
    """A scene on disk is missing, corrupt, of an unknown version or fails validation."""


class PluginError(DriveposeError):
    """A plugin cannot be found, loaded, or two distributions claim its name."""


class MissingDependencyError(PluginError):
    """A plugin needs an optional package that is not installed."""


class ConfigError(DriveposeError):
    """A configuration file or `--set key=value` override is invalid."""


class OptimizerDivergedError(DriveposeError):
    """An optimizer produced non-finite values or its loss blew up; nothing was written."""


class MetricUnavailableError(DriveposeError):
    """A metric cannot run on this input (too few images, missing weights ...)."""
