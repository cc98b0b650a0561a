"""One exception tree for the whole framework.

Every error raised on purpose by ``teleop`` derives from :class:`TeleopError`, so a
caller can catch the family; each subclass carries the data needed to debug it.
"""

from __future__ import annotations


class TeleopError(Exception):
    """Base class of every error raised on purpose by the framework."""


class ConfigError(TeleopError, ValueError):
    """A scenario or config value is wrong.

    Attributes:
        key: dotted path of the offending key (``"channel.delay.d_max"``).
        message: what is wrong with it (the text after ``key: ``).
    """

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}" if key else message)


class MessageError(TeleopError, ValueError):
    """A received message failed validation; it is counted and never applied.

    Attributes:
        reason: short machine-readable reason (``"non_finite"``, ``"bad_field"`` ...).
    """

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {message}")


class ModelError(TeleopError, ValueError):
    """A robot model or parameter set is invalid (bad URDF, negative mass ...)."""


class QPError(TeleopError, RuntimeError):
    """A quadratic program could not be solved.

    Attributes:
        level: index of the hierarchy level that failed (``-1`` if not applicable).
        status: solver status text.
    """

    def __init__(self, message: str, level: int = -1, status: str = "") -> None:
        self.level = level
        self.status = status
        super().__init__(message)


class AnalysisError(TeleopError, ValueError):
    """A stability/transparency analysis or tuning problem got bad input or is infeasible.

    Attributes:
        parameter: name of the offending parameter (``"Dm"``, ``"delay"`` ...).
    """

    def __init__(self, parameter: str, message: str) -> None:
        self.parameter = parameter
        super().__init__(f"{parameter}: {message}" if parameter else message)
