"""One exception hierarchy for qbfd, grouped by cause.

Every error a user can provoke with bad input derives from :class:`QbfdError`
and says *where* the problem is (file, line, field, key) and *what* the bad
value was, so that a message alone is enough to fix the input.
"""

from __future__ import annotations


class QbfdError(Exception):
    """Base class of every error raised on purpose by qbfd."""


class InvalidNameError(QbfdError, ValueError):
    """A robot or component name, or a key expression, is not acceptable."""


class DecodeError(QbfdError, ValueError):
    """Untrusted bytes from the wire are not a valid qbfd message.

    This is the only error a decoder raises, whatever is wrong with the input
    (bad msgpack, wrong type, NaN, unknown schema version, oversize, ...).
    ``reason`` says which, in one word a counter can be labelled with:
    ``too_large``, ``not_msgpack``, ``bad_version`` or ``bad_field``.
    """

    REASONS = ("too_large", "not_msgpack", "bad_version", "bad_field")

    def __init__(self, message: str, reason: str = "bad_field"):
        super().__init__(message)
        self.reason = reason


class ModelError(QbfdError, ValueError):
    """A cause-effect model file or a compiled model is invalid.

    Parameters
    ----------
    source:
        File the model came from (or ``"<string>"``).
    problems:
        One human-readable line per problem, each naming the field and value.
    """

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{source}: invalid model\n{lines}")


class TraceError(QbfdError, ValueError):
    """A line of an observation trace cannot be used."""

    def __init__(self, source: str, line: int, message: str):
        self.source = source
        self.line = line
        super().__init__(f"{source}:{line}: {message}")


class ConfigError(QbfdError, ValueError):
    """A service configuration file or flag is invalid."""
