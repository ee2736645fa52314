"""Recordings and journals decoded for evaluation: fixes per rover, controls, final reports.

Every payload is decoded by `navtest.schema` (fixes in bulk by `navtest.fixdecode.decode_fixes`,
the rest by `schema.decode`); what fails is counted by the schema's reason (`fix_bad_field`,
`control_missing_field`, ...), with the file and the message's byte offset in its chunk.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt

from navtest import fixdecode, schema
from navtest.errors import SchemaError
from navtest.fixes import FixArray
from navtest.recording.convention import MESSAGE_ENCODING
from navtest.recording.reader import McapReader, Messages, ReadLog, expand


@dataclass(frozen=True, slots=True)
class ControlRecord:
    """A recorded run-control message."""

    rover: str
    action: str
    t_pub_ns: int
    log_time_ns: int
    sender: str


@dataclass
class Recording(ReadLog):
    """What a recording (or a rover journal) holds, decoded for evaluation.

    `fixes[rover]` are the fixes in file order (duplicates kept; see
    `evaluator.live_runs.dedupe_sorted` for the evaluation order), `fix_t_pub_ns[rover]` their
    publish times (same order), `controls` every control message in file order, `finals` every
    final report seen (FinalReport dicts), `topics` messages per topic, `errors` what could
    not be read, by reason."""

    fixes: dict[str, FixArray] = field(default_factory=dict)
    fix_t_pub_ns: dict[str, npt.NDArray[np.int64]] = field(default_factory=dict)
    controls: list[ControlRecord] = field(default_factory=list)
    finals: list[dict[str, Any]] = field(default_factory=list)
    topics: Counter[str] = field(default_factory=Counter)


#: decode the fix payloads of this many bytes of chunks at once (numpy amortised, memory flat)
_BATCH_BYTES = 16 << 20


class _FixBatches:
    """Collects fix payload spans of many regions and decodes them in batches."""

    def __init__(self, rec: Recording) -> None:
        self.rec = rec
        self.parts: list[tuple[Messages, npt.NDArray[np.bool_], str]] = []
        self.size = 0
        self.out: dict[str, list[tuple[FixArray, npt.NDArray[np.int64]]]] = {}
        self.items: list[tuple[str, dict[str, Any]]] = []  # fix_batch items, in order

    def add(self, m: Messages, sel: npt.NDArray[np.bool_], where: str) -> None:
        self.parts.append((m, sel, where))
        self.size += len(m.data)
        if self.size >= _BATCH_BYTES:
            self.flush()

    def flush(self) -> None:
        if not self.parts:
            return
        data = b"".join(m.data for m, _s, _w in self.parts)
        starts, ends, base, wheres, offs = [], [], 0, [], []
        for m, sel, where in self.parts:
            starts.append(m.start[sel] + base)
            ends.append(m.end[sel] + base)
            wheres.extend([(where, m.offset)] * int(sel.sum()))
            offs.append(m.start[sel])
            base += len(m.data)
        self.parts.clear()
        self.size = 0
        start = np.concatenate(starts)
        d = fixdecode.decode_fixes(data, start, np.concatenate(ends))
        off_in = np.concatenate(offs)
        for i, e in d.rejects:
            where, pos = wheres[i]
            self.rec.error(
                f"fix_{e.reason}", f"{where}@byte {pos} (+{int(off_in[i])} in chunk): {e}"
            )
        for rover, fx in d.fixes.items():
            self.out.setdefault(rover, []).append((fx, d.t_pub_ns[rover]))

    def add_items(self, items: list[Any], where: str, reason: str) -> None:
        """Fix maps of a fix_batch message, or one fix of a schema-less channel (each
        validated like a Fix payload; rejects counted as `<reason>_<schema reason>`)."""
        payloads = [msgpack.packb(d) for d in items]
        data = b"".join(payloads)
        ends = np.cumsum([len(p) for p in payloads], dtype=np.int64)
        d = fixdecode.decode_fixes(data, ends - np.array([len(p) for p in payloads]), ends)
        for _i, e in d.rejects:
            self.rec.error(f"{reason}_{e.reason}", f"{where}: {e}")
        for rover, fx in d.fixes.items():
            self.out.setdefault(rover, []).append((fx, d.t_pub_ns[rover]))

    def finish(self) -> None:
        self.flush()
        for rover, parts in self.out.items():
            self.rec.fixes[rover] = FixArray.concat([p for p, _t in parts])
            self.rec.fix_t_pub_ns[rover] = np.concatenate([t for _p, t in parts])


def _decode_other(
    payload: bytes, log_time_ns: int, rec: Recording, fixes: _FixBatches, where: str
) -> None:
    """A non-fix navtest message: fix batches, controls and finals are kept."""
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        t = d.get("type") if isinstance(d, dict) else None
        if t == "fix":
            fixes.add_items([d], where, "fix")
        elif t == "fix_batch":
            fb = schema.from_dict(d, schema.FixBatch)
            fixes.add_items(list(fb.fixes), where, "fix_batch")
        elif t == "control":
            c = schema.from_dict(d, schema.Control)
            rec.controls.append(ControlRecord(c.rover, c.action, c.t_pub_ns, log_time_ns, c.sender))
        elif t == "final":
            rec.finals.append(schema.from_dict(d, schema.FinalReport).to_dict())
    except SchemaError as e:
        rec.error(f"{t}_{e.reason}", f"{where}: {e}")
    except Exception as e:  # msgpack raises several unrelated types for bad input
        rec.error("not_msgpack", f"{where}: payload of {len(payload)} bytes is not msgpack: {e}")


_OTHER_DECODED = ("navtest.fix_batch", "navtest.control", "navtest.final")


def read_recording(
    paths: str | Path | Sequence[str | Path], *, since_log_ns: int | None = None
) -> Recording:
    """Read a recording or journal (one file, several rotated files, or a folder of them);
    with `since_log_ns`, only chunks with messages logged at or after it (ns).

    Returns a Recording: fixes per rover (from `fix` and `fix_batch` messages, validated;
    file order), controls, finals, per-topic counts and errors by reason. Never raises for
    damaged content (counted instead); raises NavtestError when a file is missing or is not
    MCAP at all."""
    rec = Recording()
    fixes = _FixBatches(rec)
    for p in expand(paths):
        r = McapReader(p, rec, since_log_ns=since_log_ns)
        where = str(p)
        for m in r.regions():
            rec.messages += len(m)
            is_fix = np.zeros(len(m), dtype=bool)
            for cid in np.unique(m.channel).tolist():
                on = m.channel == cid
                k = int(on.sum())
                ch = r.channels.get(cid)
                if ch is None:
                    rec.error(
                        "unknown_channel",
                        f"{where}@byte {m.offset}: {k} messages on undeclared channel {cid}",
                    )
                    continue
                rec.topics[ch.topic] += k
                sname = ch.schema_name
                if sname == "navtest.fix":
                    is_fix |= on
                elif sname in _OTHER_DECODED or (sname == "" and ch.encoding == MESSAGE_ENCODING):
                    for i in np.flatnonzero(on).tolist():
                        a, b = int(m.start[i]), int(m.end[i])
                        _decode_other(m.data[a:b], int(m.log_time_ns[i]), rec, fixes, where)
            if is_fix.any():
                fixes.add(m, is_fix, where)
    fixes.finish()
    return rec


def read_fixes(paths: str | Path | Sequence[str | Path]) -> dict[str, FixArray]:
    """Rover id -> its fixes from a recording or journal, in GNSS-time order with duplicate
    epochs (same rover and GNSS time, e.g. after a backfill) counted once. Every complete
    chunk of a truncated file is used."""
    rec = read_recording(paths)
    out: dict[str, FixArray] = {}
    for rover, fx in rec.fixes.items():
        s = fx.sorted_by_time()
        keep = np.ones(len(s), dtype=bool)
        keep[1:] = s.t_ns[1:] != s.t_ns[:-1]
        out[rover] = s.take(keep)
    return out
