"""The rover's side of journal backfill: it answers requests for fixes the network lost.

The rover declares a queryable on `keys.rover_journal(trial, rover)`
(`navtest/<trial>/rover/<rover>/journal`). A `get` with selector parameters

    from=<seq>;to=<seq>[;after=<t_gnss_ns>][;before=<t_gnss_ns>][;publish=1]
    after=<t_gnss_ns>;before=<t_gnss_ns>[;publish=1]

(`from`/`to` inclusive; `after`/`before` exclusive GNSS-time bounds, ns; the second form asks
for every fix in the bracket, whatever its seq, the earliest `MAX_REQUEST_SPAN` of them) is
answered with the fixes it has in that range, in GNSS-time order, as `schema.FixBatch`
replies of at most `MAX_FIXES_PER_REPLY` items, each item exactly the map that was published
(or would have been) as a `fix`. Nothing found: one empty FixBatch (so the asker knows the
rover answered). Bad parameters: one error reply whose
text starts with the reason (`missing_param: ...`, `bad_param: ...`, `bad_range: ...`); the rover
never stops for them. With `publish=1` the same batches also go out on the rover's own fix key
with the reliable BLOCK publisher, so the recorder and viewers get the backfill too (and the
recording re-evaluates to the evaluator's finals).

Sources, newest first: a bounded in-memory ring of the latest published payloads (`keep`
fixes, default 18,000 = 30 min at 10 Hz), then the on-disk MCAP journals of this trial and
rover (every file in the journal directory, this process run's and earlier ones), for what the
ring no longer (or never) held.

Sequence numbers across restarts: `seq` starts at 0 in every process run of the rover (the
evaluator's `sequence` report counts that as a reset), so seq numbers repeat across runs. The
GNSS-time bounds `after`/`before` (the fixes that bracket the gap) make a request unambiguous:
only fixes inside them are returned, so a restarted rover never answers with another process
run's fixes of the same seq, and a gap lost before a restart is still found in the older
journal file. Without bounds the newest fix of each seq wins (ring, then newest file first).
A span that may hold fixes of several process runs (a run a restarted evaluator resumes, the
time a restarted recorder was down) is asked for by time alone: every fix in it, each of its
process runs, keyed by (GNSS time, seq).

A rover killed while it had no Zenoh link starts again with a new seq count, so no request
reaches back to what its previous run journaled meanwhile: `undelivered` finds those fixes
(after that run's last journaled status that saw a link) and the agent publishes them once at
start, the same way as `publish=1`.

Queries are answered on a worker thread (reading a journal can take a while; Zenoh's callback
threads must not wait on disk).
"""

from __future__ import annotations

import contextlib
import logging
import queue
import re
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Any

import msgpack

from navtest import keys, schema
from navtest.backfill_query import MAX_REQUEST_SPAN, BackfillRequest, parse_request
from navtest.errors import ConfigError, SchemaError

log = logging.getLogger("navtest.rover")

#: fixes per FixBatch reply (a 500-fix batch is ~80 KB of msgpack)
MAX_FIXES_PER_REPLY = 500
#: default ring size: 30 min at 10 Hz
DEFAULT_KEEP = 18_000
#: requests waiting for the worker; more are refused ("busy") rather than queued without bound
MAX_QUEUED = 64


# ----------------------------------------------------------------------------- requests


def parse_seq_ranges(specs: Sequence[str]) -> list[tuple[int, int]]:
    """Seq ranges from `A-B` / `A` items (comma-separated or repeated flags), inclusive.
    Raises ConfigError naming the bad item."""
    out: list[tuple[int, int]] = []
    for spec in specs:
        for item in spec.split(","):
            item = item.strip()
            m = re.fullmatch(r"([0-9]{1,18})(?:-([0-9]{1,18}))?", item)
            if m is None:
                raise ConfigError(f"--drop-seq {item!r}: expected A-B or A (seq numbers, A <= B)")
            a = int(m.group(1))
            b = int(m.group(2)) if m.group(2) is not None else a
            if a > b:
                raise ConfigError(f"--drop-seq {item!r}: expected A <= B")
            out.append((a, b))
    return out


def seq_filter(ranges: Sequence[tuple[int, int]]) -> Callable[[int], bool] | None:
    """A predicate `seq -> in one of the ranges` (None when there are none)."""
    if not ranges:
        return None
    rs = tuple(ranges)
    return lambda seq: any(a <= seq <= b for a, b in rs)


# ----------------------------------------------------------------------------- sources


class FixRing:
    """The latest `keep` fixes (seq, GNSS time ns, exact payload) in publish order.
    Thread-safe: the rover thread appends, the backfill worker reads."""

    def __init__(self, keep: int = DEFAULT_KEEP) -> None:
        if keep < 0:
            raise ConfigError(f"--backfill-keep {keep}: expected >= 0")
        self.keep = keep
        self._d: deque[tuple[int, int, bytes]] = deque(maxlen=max(keep, 1))
        self._mx = threading.Lock()

    def __len__(self) -> int:
        return len(self._d) if self.keep else 0

    def append(self, seq: int, t_gnss_ns: int, payload: bytes) -> None:
        """Keep one fix (drops the oldest when full)."""
        if self.keep:
            with self._mx:
                self._d.append((seq, t_gnss_ns, payload))

    def holds_since(self, t_gnss_ns: int | None) -> bool:
        """Whether the ring holds every fix of this process run after GNSS time `t_gnss_ns`
        (its oldest kept fix is no later): a span after it needs no journal, since no
        earlier process run has fixes after the current one's start."""
        if not self.keep or t_gnss_ns is None:
            return False
        with self._mx:
            return bool(self._d) and self._d[0][1] <= t_gnss_ns

    def find(self, req: BackfillRequest) -> dict[tuple[int, int], bytes]:
        """(GNSS ns, seq) -> payload of the kept fixes that answer `req`: by seq, the newest
        of a repeated seq; by time (`req.by_time`), every one in the bracket."""
        if not self.keep:
            return {}
        with self._mx:
            if not self._d:
                return {}
            s0 = self._d[0][0]
            s_last = self._d[-1][0]
            # seqs are consecutive within one process run: jump to the first candidate
            # (a ring that is not consecutive, as after a seq reset, is scanned whole)
            contiguous = s_last - s0 == len(self._d) - 1
            start = 0
            if contiguous and req.from_seq is not None:
                start = max(0, req.from_seq - s0)
                if start >= len(self._d):
                    return {}
            items = list(islice(self._d, start, None))
        if req.by_time:
            return {(t, seq): p for seq, t, p in items if req.admits(seq, t)}
        newest: dict[int, tuple[int, bytes]] = {}
        for seq, t, p in items:
            if req.admits(seq, t):
                newest[seq] = (t, p)
            elif contiguous and req.to_seq is not None and seq > req.to_seq:
                break
        return {(t, seq): p for seq, (t, p) in newest.items()}


def journal_files(directory: Path | None) -> list[Path]:
    """The MCAP journal files in a rover's journal folder, newest first (by name: the names
    carry the UTC start time, and `_<k>` suffixes sort after their base)."""
    if directory is None or not directory.is_dir():
        return []
    return sorted(directory.glob("*.mcap"), reverse=True)


def journal_find(
    files: Iterable[Path],
    topic: str,
    req: BackfillRequest,
    want: set[int] | None,
    have: Iterable[tuple[int, int]] = (),
) -> tuple[dict[tuple[int, int], bytes], dict[str, int]]:
    """(GNSS ns, seq) -> payload of journaled fixes on `topic` that answer `req`: for the
    seqs in `want` (the first found of a seq wins, files in the order given), or with `want`
    None (a request by time) every fix in the bracket not in `have` ((GNSS ns, seq) already
    found; the files are read until one that starts at or before the span: older ones hold
    only earlier fixes). Every complete chunk of a file cut short (or still being written) is
    used (navtest.recording's reader, as for recordings). Returns (found, errors by reason:
    journal_truncated, journal_unreadable, journal_bad_payload, journal_<reader reason>)."""
    from navtest.errors import NavtestError
    from navtest.recording import Recording, iter_messages

    found: dict[tuple[int, int], bytes] = {}
    seen = set(have)
    errors: Counter[str] = Counter()
    # (the journal's MCAP sequence is the fix's seq: a cheap filter before decoding)
    want32 = None if want is None else {s & 0xFFFFFFFF for s in want}
    left = set() if want is None else set(want)
    for path in files:
        if want is not None and not left:
            break
        rec = Recording()
        t_first: int | None = None  # the file's earliest fix (GNSS ns)
        try:
            for m in iter_messages(path, rec):
                if m.topic != topic or (want32 is not None and m.sequence not in want32):
                    continue
                try:
                    d = msgpack.unpackb(m.data, raw=False)
                    seq, t = d["seq"], d["t_gnss_ns"]
                except Exception:
                    errors["journal_bad_payload"] += 1
                    continue
                if isinstance(t, int) and (t_first is None or t < t_first):
                    t_first = t
                if not (isinstance(seq, int) and isinstance(t, int) and req.admits(seq, t)):
                    continue
                if want is None:
                    if (t, seq) not in seen:
                        seen.add((t, seq))
                        found[(t, seq)] = bytes(m.data)
                elif seq in left:
                    left.discard(seq)
                    found[(t, seq)] = bytes(m.data)
        except NavtestError:  # unreadable, or not an MCAP file
            errors["journal_unreadable"] += 1
        # the end of a file cut short or still being written: what came before (every
        # complete chunk) was used
        if rec.truncated:
            errors["journal_truncated"] += 1
        for reason, n in rec.errors.items():
            if reason != "truncated":
                errors[f"journal_{reason}"] += n
        if (
            want is None
            and req.after_t_ns is not None
            and t_first is not None
            and t_first <= req.after_t_ns
        ):
            break  # (newest first: the older files hold only fixes before the span)
    return found, dict(errors)


def undelivered(path: Path, fix_topic: str, status_topic: str) -> list[bytes]:
    """The fixes of one journal file (an earlier run of the rover) that may never have reached
    anyone: those journaled after the last status of that run that saw a Zenoh link (all of
    them when none did). The agent journals its statuses for this; a file without statuses
    (written before they were journaled) gives none. Payloads in file order."""
    from navtest.errors import NavtestError
    from navtest.recording import Recording, iter_messages

    fixes: list[tuple[int, bytes]] = []
    linked_ns: int | None = None
    statuses = 0
    try:
        for m in iter_messages(path, Recording()):
            if m.topic == fix_topic:
                fixes.append((m.log_time_ns, m.data))
            elif m.topic == status_topic:
                statuses += 1
                try:
                    linked = msgpack.unpackb(m.data).get("zenoh_state") == "connected"
                except (ValueError, TypeError, AttributeError):  # not a status map
                    continue
                if linked:
                    linked_ns = m.log_time_ns
    except (NavtestError, OSError) as e:  # a file cut short: what came before the cut
        log.info("journal %s read up to a fault: %s", path, e)
    if not statuses:
        return []
    return [p for t, p in fixes if linked_ns is None or t > linked_ns]


def encode_batches(
    rover: str, payloads: Sequence[bytes], *, max_per: int = MAX_FIXES_PER_REPLY
) -> list[bytes]:
    """FixBatch payloads of `payloads` (published fix maps, in the order given), at most
    `max_per` fixes each; one empty batch when there are none."""
    t_pub = time.time_ns()
    maps = [msgpack.unpackb(p, raw=False) for p in payloads]
    if not maps:
        return [schema.FixBatch(rover=rover, t_pub_ns=t_pub, fixes=[]).encode()]
    return [
        schema.FixBatch(rover=rover, t_pub_ns=t_pub, fixes=maps[i : i + max_per]).encode()
        for i in range(0, len(maps), max_per)
    ]


# ----------------------------------------------------------------------------- the service


@dataclass(frozen=True)
class Answer:
    """What a request gets: its parsed form, the FixBatch payloads and how many fixes they
    hold, or (request None) the error text, which starts with the reason."""

    request: BackfillRequest | None
    batches: list[bytes]
    fixes: int
    error: str | None


class BackfillServer:
    """Answers backfill requests for one rover (see module doc). `keep()` is the agent's
    per-fix hook; `start()`/`close()` declare and undeclare the queryable."""

    def __init__(
        self,
        trial: str,
        rover: str,
        *,
        keep: int = DEFAULT_KEEP,
        journal_dir: Path | None = None,
        max_per_reply: int = MAX_FIXES_PER_REPLY,
        max_answer: int = MAX_REQUEST_SPAN,
    ) -> None:
        self.trial = trial
        self.rover = rover
        self.key = keys.rover_journal(trial, rover)
        self.key_fix = keys.rover_fix(trial, rover)
        self.ring = FixRing(keep)
        self.journal_dir = journal_dir
        self.max_per_reply = max_per_reply
        #: the most fixes one answer holds (only a request by time can ask for more)
        self.max_answer = max_answer
        self.counts: Counter[str] = Counter()
        self._publish: Callable[[bytes], None] | None = None
        self._q: queue.Queue[Any] = queue.Queue(MAX_QUEUED)
        self._qbl: Any = None
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()

    def keep(self, seq: int, t_gnss_ns: int, payload: bytes) -> None:
        """The agent's hook: a fix was made (published or, with --drop-seq, withheld)."""
        self.ring.append(seq, t_gnss_ns, payload)

    def answer(self, params: str) -> Answer:
        """The answer to selector parameters: FixBatch payloads, or an error text starting
        with the reason when they are bad. Never raises for bad input."""
        try:
            req = parse_request(params)
        except SchemaError as e:
            self.counts[f"error_{e.reason}"] += 1
            return Answer(None, [], 0, f"{e.reason}: {e}")
        found = self.ring.find(req)
        n_ring = len(found)
        want: set[int] | None = None
        if req.from_seq is not None and req.to_seq is not None:
            want = set(range(req.from_seq, req.to_seq + 1)) - {s for _t, s in found}
            journal = bool(want)
        else:  # by time: the journal only for what lies before the ring's oldest fix
            journal = not self.ring.holds_since(req.after_t_ns)
        n_journal = 0
        if journal and self.journal_dir is not None:
            more, errs = journal_find(
                journal_files(self.journal_dir), self.key_fix, req, want, found
            )
            self.counts.update(errs)
            n_journal = len(more)
            found.update(more)
        keys_t = sorted(found)  # GNSS-time order (seq order within a process run)
        cut = ""
        if len(keys_t) > self.max_answer:
            self.counts["answers_cut"] += 1
            cut = f", the earliest {self.max_answer} of {len(keys_t)}"
            keys_t = keys_t[: self.max_answer]
        payloads = [found[k] for k in keys_t]
        self.counts["requests"] += 1
        self.counts["fixes_from_ring"] += n_ring
        self.counts["fixes_from_journal"] += n_journal
        log.info(
            "backfill %s: %s: %d fixes (%d from memory, %d from the journal)%s%s",
            self.rover,
            req.describe(),
            len(payloads),
            n_ring,
            n_journal,
            cut,
            ", republished" if req.publish and payloads else "",
        )
        batches = encode_batches(self.rover, payloads, max_per=self.max_per_reply)
        return Answer(req, batches, len(payloads), None)

    def handle(self, q: Any) -> None:
        """Answer one Zenoh query (replies, and the republication with publish=1)."""
        import zenoh

        enc = zenoh.Encoding(schema.ENCODING)
        try:
            a = self.answer(str(q.parameters))
            if a.error is not None or a.request is None:
                log.warning("backfill %s: bad request %r: %s", self.rover, str(q.selector), a.error)
                q.reply_err(str(a.error).encode())
                return
            for b in a.batches:
                q.reply(q.key_expr, b, encoding=enc)
            if a.request.publish and self._publish is not None and a.fixes:
                # the same batches on the fix key: recorder and viewers get the backfill too
                for b in a.batches:
                    self._publish(b)
                    self.counts["batches_published"] += 1
        except Exception as e:  # a bad query must never stop the rover
            self.counts["error_internal"] += 1
            log.warning("backfill %s: answering %s failed: %r", self.rover, q.selector, e)
            with contextlib.suppress(Exception):
                q.reply_err(f"internal: {type(e).__name__}: {e}".encode())
        finally:
            with contextlib.suppress(Exception):
                q.drop()

    def _on_query(self, q: Any) -> None:
        try:
            self._q.put_nowait(q)
        except queue.Full:
            self.counts["error_busy"] += 1
            try:
                q.reply_err(b"busy: too many backfill requests waiting; ask again later")
                q.drop()
            except Exception:
                pass

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                q = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            self.handle(q)

    def start(self, session: Any, publish: Callable[[bytes], None]) -> None:
        """Declare the queryable; `publish` puts a payload on the rover's fix key (the
        agent's reliable BLOCK publisher)."""
        self._publish = publish
        self._stop.clear()
        self._worker = threading.Thread(
            target=self._work, name=f"backfill-{self.rover}", daemon=True
        )
        self._worker.start()
        self._qbl = session.declare_queryable(self.key, self._on_query)
        log.info(
            "backfill %s: answering on %s (%d fixes in memory, journal %s)",
            self.rover,
            self.key,
            self.ring.keep,
            self.journal_dir or "off",
        )

    def close(self) -> None:
        """Undeclare the queryable and stop the worker (queries still waiting get an error)."""
        if self._qbl is not None:
            with contextlib.suppress(Exception):
                self._qbl.undeclare()
            self._qbl = None
        self._stop.set()
        if self._worker is not None:
            self._worker.join(5)
            self._worker = None
        while True:
            try:
                q = self._q.get_nowait()
            except queue.Empty:
                break
            try:
                q.reply_err(b"stopping: the rover agent is shutting down")
                q.drop()
            except Exception:
                pass


def attach(
    agent: Any,
    *,
    keep: int = DEFAULT_KEEP,
    drop_seq: Sequence[str] = (),
    enabled: bool = True,
) -> None:
    """Give a RoverAgent its backfill server (ring + journal folder) and the hidden fault
    injection `drop_seq` (fixes with those seqs are journaled and kept, not published)."""
    agent.drop_seq = seq_filter(parse_seq_ranges(drop_seq))
    if enabled:
        jdir = agent.journal.dir if agent.journal is not None else None
        agent.backfill = BackfillServer(agent.trial, agent.rover_id, keep=keep, journal_dir=jdir)
