"""InputReport: what a reader found in one input (counts per message type and error reason),
and the one way an input file is read."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from navtest.errors import SourceError

#: how many error examples a report keeps
MAX_EXAMPLES = 20


def read_input_bytes(path: Path, limit: int | None = None) -> bytes:
    """The bytes of input file `path` (only its first `limit` bytes when given); raises
    SourceError naming the file and why it cannot be read."""
    try:
        if limit is None:
            return path.read_bytes()
        with path.open("rb") as f:
            return f.read(limit)
    except OSError as e:
        raise SourceError(f"{path}: cannot read: {e.strerror or e}") from e


@dataclass
class InputReport:
    """Summary of reading one input.

    source: file name (or "<bytes>"); format: "nmea", "ubx", "nmea+ubx+rtcm3", "csv", "tum"...;
    bytes_total: input size; epochs: fixes produced; messages: count per message type
    ("GGA", "UBX-NAV-PVT", "RTCM3-1005"...); errors: count per reason ("bad_checksum",
    "truncated", "garbage_bytes" (counted in bytes)...); error_examples: the first ~20, each
    naming file:line and/or byte offset; notes: remarks such as a missing date.
    """

    source: str
    format: str
    bytes_total: int = 0
    epochs: int = 0
    messages: dict[str, int] = field(default_factory=dict)
    errors: dict[str, int] = field(default_factory=dict)
    error_examples: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (the report's `input` section)."""
        return {
            "source": self.source,
            "format": self.format,
            "bytes_total": self.bytes_total,
            "epochs": self.epochs,
            "messages": dict(sorted(self.messages.items())),
            "errors": dict(sorted(self.errors.items())),
            "error_examples": list(self.error_examples),
            "notes": list(self.notes),
        }

    @property
    def error_total(self) -> int:
        """Number of rejects, garbage bytes excluded (they are counted in bytes)."""
        return sum(v for k, v in self.errors.items() if k != "garbage_bytes")

    def summary(self) -> str:
        """One line for stderr: source, format, epochs, errors per reason."""
        errs = ", ".join(f"{k} {v}" for k, v in sorted(self.errors.items())) or "no errors"
        return f"{self.source}: {self.format}, {self.epochs} fixes, {errs}"


def format_of(messages: Counter[str] | dict[str, int]) -> str:
    """Format name from the message types seen: "nmea", "ubx", "rtcm3" joined by '+'."""
    parts = []
    if any(not k.startswith(("UBX-", "RTCM3-")) for k in messages):
        parts.append("nmea")
    if any(k.startswith("UBX-") for k in messages):
        parts.append("ubx")
    if any(k.startswith("RTCM3-") for k in messages):
        parts.append("rtcm3")
    return "+".join(parts) or "unknown"
