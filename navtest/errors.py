"""The domain exception hierarchy. Every message says what was received and what was expected,
and where (file, line, byte offset, rover, key) when that is known."""

from __future__ import annotations


class NavtestError(Exception):
    """Base of every error navtest raises on purpose; the CLI prints it as one line."""


class TrialError(NavtestError):
    """A trial file is missing, unreadable, or has a wrong, missing or unknown key.

    Its message is one line (the CLI prints it as one): line breaks in the text it quotes (a
    parser's own message, the bytes of a file) become spaces."""

    def __init__(self, message: str = "") -> None:
        super().__init__(" ".join(str(message).splitlines()))


class ParseError(NavtestError):
    """Input bytes (a log line, a frame, a field) could not be understood."""

    def __init__(
        self,
        reason: str,
        message: str,
        *,
        source: str = "",
        line: int | None = None,
        offset: int | None = None,
    ) -> None:
        where = source
        if line is not None:
            where += f":{line}"
        if offset is not None:
            where += f"@byte {offset}"
        super().__init__(f"{where}: {message}" if where else message)
        #: short machine-readable reason used as a counter key (e.g. "bad_checksum")
        self.reason = reason
        self.source = source
        self.line = line
        self.offset = offset


class SchemaError(NavtestError):
    """A wire message failed validation (wrong type, missing field, bad value, bad version)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class ConfigError(NavtestError):
    """A command-line option, Zenoh configuration or environment setting is invalid."""


class SourceError(NavtestError):
    """A data source (serial port, TCP peer, NTRIP caster, file) failed or refused us."""


class EvaluationError(NavtestError):
    """Metrics cannot be computed from the given data (e.g. no usable fixes)."""
