"""The selector parameters of a journal backfill request (a `get` on `keys.rover_journal`).

Built by the evaluator, parsed by the rover, defined here once like the wire messages in
`navtest.schema`: `BackfillRequest` is one request, `BackfillRequest.parameters()` writes its
selector parameters and `parse_request` reads them back, raising `SchemaError` (reason
`missing_param`, `bad_param` or `bad_range`) with a message saying what was received.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from navtest.errors import SchemaError

#: the widest seq range one request may ask for (about 3 h at 10 Hz)
MAX_REQUEST_SPAN = 100_000
_I64_MAX = (1 << 63) - 1
_INT_RE = re.compile(r"[0-9]{1,19}")


@dataclass(frozen=True)
class BackfillRequest:
    """One backfill request: seqs `from_seq..to_seq` (inclusive), optionally only fixes with
    `after_t_ns < t_gnss_ns < before_t_ns` (GNSS ns), and whether to republish them.

    Without seqs (`from_seq`/`to_seq` None) it asks for every fix inside the GNSS-time
    bracket, whatever its seq (`by_time`: a span across which the rover may have restarted,
    counting seqs from 0 again, as for a run a restarted evaluator resumes); both bounds are
    required then, and the rover answers at most `MAX_REQUEST_SPAN` fixes, the earliest."""

    from_seq: int | None
    to_seq: int | None
    after_t_ns: int | None = None
    before_t_ns: int | None = None
    publish: bool = False

    @classmethod
    def between(cls, after_t_ns: int, before_t_ns: int, publish: bool = False) -> BackfillRequest:
        """Every fix with `after_t_ns < t_gnss_ns < before_t_ns`, whatever its seq."""
        return cls(None, None, after_t_ns, before_t_ns, publish)

    @property
    def by_time(self) -> bool:
        """Whether it asks by GNSS time only (no seq range)."""
        return self.from_seq is None or self.to_seq is None

    def admits(self, seq: int, t_gnss_ns: int) -> bool:
        """Whether a fix with this seq and GNSS time (ns) answers the request."""
        return (
            (self.from_seq is None or self.from_seq <= seq)
            and (self.to_seq is None or seq <= self.to_seq)
            and (self.after_t_ns is None or t_gnss_ns > self.after_t_ns)
            and (self.before_t_ns is None or t_gnss_ns < self.before_t_ns)
        )

    def describe(self) -> str:
        """What it asks for, for log lines: `seq A-B` or `GNSS A-B ns`."""
        if self.by_time:
            return f"GNSS {self.after_t_ns}-{self.before_t_ns} ns"
        return f"seq {self.from_seq}-{self.to_seq}"

    def parameters(self) -> str:
        """The selector parameters of this request (what `parse_request` reads back)."""
        out = [] if self.by_time else [f"from={self.from_seq}", f"to={self.to_seq}"]
        if self.after_t_ns is not None:
            out.append(f"after={self.after_t_ns}")
        if self.before_t_ns is not None:
            out.append(f"before={self.before_t_ns}")
        if self.publish:
            out.append("publish=1")
        return ";".join(out)


def _int_param(name: str, value: str) -> int:
    if not _INT_RE.fullmatch(value):
        raise SchemaError(
            "bad_param", f"parameter {name}={value!r:.40}: expected a non-negative integer"
        )
    v = int(value)
    if v > _I64_MAX:
        raise SchemaError("bad_param", f"parameter {name}={value}: expected a value < 2^63")
    return v


def parse_request(params: str, *, max_span: int = MAX_REQUEST_SPAN) -> BackfillRequest:
    """Parse selector parameters (`from=..;to=..[;after=..][;before=..][;publish=0|1]`, or
    `after=..;before=..[;publish=0|1]` for every fix inside a GNSS-time bracket).

    Returns the request; raises SchemaError with reason `missing_param` (one of from/to
    without the other, or neither and not both of after/before), `bad_param` (not an
    integer, a repeated key, a bad publish flag) or `bad_range` (from > to, a range wider than
    `max_span`, after >= before). Unknown keys are ignored (forward compatible)."""
    got: dict[str, str] = {}
    for part in params.split(";"):
        if not part:
            continue
        k, sep, v = part.partition("=")
        if not sep:
            v = ""
        if k in got:
            raise SchemaError("bad_param", f"parameter {k!r} given twice in {params!r:.80}")
        got[k] = v
    lo: int | None = None
    hi: int | None = None
    if "from" in got or "to" in got or "after" not in got or "before" not in got:
        for k in ("from", "to"):
            if k not in got:
                raise SchemaError(
                    "missing_param",
                    f"parameter {k!r} is missing (expected from=<seq>;to=<seq>, or "
                    "after=<ns>;before=<ns> for a GNSS-time span)",
                )
        lo, hi = _int_param("from", got["from"]), _int_param("to", got["to"])
        if lo > hi:
            raise SchemaError("bad_range", f"from={lo} > to={hi}: expected from <= to")
        if hi - lo + 1 > max_span:
            raise SchemaError(
                "bad_range", f"from={lo};to={hi}: {hi - lo + 1} seqs, expected at most {max_span}"
            )
    after = _int_param("after", got["after"]) if "after" in got else None
    before = _int_param("before", got["before"]) if "before" in got else None
    if after is not None and before is not None and after >= before:
        raise SchemaError("bad_range", f"after={after} >= before={before}: expected after < before")
    pub = got.get("publish", "0")
    if pub not in ("0", "1", "true", "false"):
        raise SchemaError("bad_param", f"parameter publish={pub!r:.20}: expected 0 or 1")
    return BackfillRequest(lo, hi, after, before, pub in ("1", "true"))
