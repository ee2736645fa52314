"""`navtest record`: every sample on a trial's keys into MCAP (navtest.recording convention).

One FifoChannel subscription on `navtest/<trial>/**`; each sample is written with its exact
payload, receipt time as log time and the sender's `t_pub_ns` as publish time. Fixes also go
to a per-rover Foxglove LocationFix channel. The chunk in progress is closed at least every
`flush_s` seconds, so a crash or `kill -9` loses at most that much; files rotate by size or
time (`<stem>-NNN.mcap`). Payloads that are not valid msgpack maps are still recorded (on a
schema-less channel of their key) and counted: a recorder never drops data it cannot read.

Nothing lost while it was down or the network dropped fixes (`RecordGaps`): per rover the
recorder follows the seqs of the fixes it records with the evaluator's own machinery (the
reorder window and gaps of `evaluator.ordering.RoverOrder`, the requests of
`evaluator.backfill.BackfillManager`: at most `max_request` seqs each, one per rover at a time,
`rate_hz` a second over all rovers, `tries` requests with a doubling wait), and asks the
rover's journal (`keys.rover_journal`, `navtest.backfill_query` parameters, without
`publish=1`) for what is missing. Started again with the same command line after a crash, it
first reads its earlier files of the same output name (`FILE.mcap`, `FILE.1.mcap`, ... or the
rotated `FILE-NNN.mcap`; complete chunks of a crashed one; only their last `resume_window_s`,
an hour, of log time: older chunks are passed over unread, so a restart after days of
recording costs what the last hour does): the gaps inside them are asked for,
and the span from the last fix of each rover to the first one it now receives by GNSS time
(`after=..;before=..`: every fix of it, of whichever process run of the rover). A rover
first heard at seq 5 lost seqs 0-4 to the recording (the recorder started after it, or it had
no link at first): they are asked for. Across a restart of the rover (its seq starts again at
0) the fixes between the last one of its previous process run and the first of the new one in
GNSS time are asked for: the previous run's tail as an open-ended span (seqs after its last,
as many as the rover has in that time: `on_restart`) and the new run's head. Every fix
of a reply is written on the rover's fix key as an individual `fix` message, as a live one
(log time = when it came, publish time = its `t_pub_ns`; a fix already recorded in this run is
not written again), so re-evaluation reads them like any other. Per rover it counts the gaps
(`seq_gaps`, `gap_fixes` missing in them), the requests (`backfill_requested`), the fixes that
came (`backfill_fixes`, `backfill_written`) and those it could not get (`backfill_failed` gaps,
`backfill_missing` fixes); logged every `status_s` and at the end.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

from evaluator.backfill import (
    MAX_FIX_RATE_HZ,
    MISSING,
    BackfillConfig,
    BackfillManager,
    Requester,
    RoverBackfill,
    no_requests,
    zenoh_get,
)
from evaluator.live_runs import RunSlice, dedupe_sorted, forward_gaps
from evaluator.ordering import DUPLICATE, RoverOrder
from navtest import keys, schema
from navtest.errors import NavtestError, SchemaError
from navtest.ratelog import RateLog
from navtest.recording import (
    DEFAULT_CHUNK_SIZE,
    RecordingWriter,
    last_log_time_ns,
    peek_type,
    read_recording,
)
from navtest.trial import ID_RE
from navtest.zconf import ZenohOptions, open_session

log = logging.getLogger("navtest.record")


@dataclass
class RecorderConfig:
    """Options of `navtest record`."""

    trial: str
    output: Path
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    compression: str = "zstd"
    chunk_size: int = DEFAULT_CHUNK_SIZE
    flush_s: float = 1.0
    rotate_bytes: int | None = None
    rotate_s: float | None = None
    location_fix: bool = True
    #: journal backfill of missing fixes (see module doc); None: none asked for
    backfill: BackfillConfig | None = field(default_factory=lambda: recorder_backfill())
    #: how long a fix out of seq order waits for the ones before it (s)
    reorder_s: float = 1.0
    #: rovers followed for gaps (ids come from the network: the rest are only recorded)
    max_rovers: int = 1000
    #: a line of backfill counters per rover that changed, at most this often (s)
    status_s: float = 10.0
    #: started again, it reads this much of its earlier files (s of log time before their
    #: last chunk; chunks before it are passed over unread), so a restart after days of
    #: recording costs what the last hour does: its gaps inside and each rover's last fix
    resume_window_s: float = 3600.0


def recorder_backfill() -> BackfillConfig:
    """The recorder's backfill options: the evaluator's, without republication (it writes
    the replies itself), no revisions, at most 20 requests a second, and 8 tries (the waits
    between them double: about 2 minutes): a rover out of reach for a while (its link cut,
    killed and starting again) answers a later try."""
    return BackfillConfig(republish=False, rate_hz=20.0, revise_window_s=0.0)


#: per-rover counters of RecordGaps (its status and log lines)
GAP_COUNTERS = (
    "seq_gaps", "gap_fixes", "backfill_requested", "backfill_fixes", "backfill_written",
    "backfill_closed", "backfill_failed", MISSING, "backfill_errors", "backfill_rejected",
    "seq_restarts", "restart_spans",
)  # fmt: skip


class _Rover:
    """One rover followed by RecordGaps: its arrival order and gaps."""

    def __init__(self, rover_id: str, reorder_s: float) -> None:
        self.counts: Counter[str] = Counter()
        self.backfill = RoverBackfill(rover_id, self.counts, log)
        self.order = RoverOrder(
            self.counts,
            reorder_s=reorder_s,
            on_gap=self.on_gap,
            on_late=self.on_late,
            on_span=self.backfill.on_span,
        )
        self.logged: dict[str, int] = {}
        # seqs are counted from 0: a rover first heard at seq 5 lost 0-4 to the recorder
        # (started after it, or the rover had no link at first); `resume` says otherwise
        self.order.expect(0, 0)

    def on_gap(self, prev_seq: int, prev_t_ns: int, seq: int, t_ns: int, now: float) -> None:
        self.counts["gap_fixes"] += seq - prev_seq - 1
        self.backfill.on_gap(prev_seq, prev_t_ns, seq, t_ns, now)

    def on_late(self, f: schema.Fix, _now: float) -> None:
        if self.backfill.gaps:
            self.backfill.on_late(f)


class RecordGaps:
    """Seq gaps per rover and their backfill into the recording (see module doc); no network
    of its own: requests go through `requester`, fixes out through `write(key, payload, map,
    log_time_ns)`. Called from the recorder's loop only (reply callbacks only queue)."""

    def __init__(
        self,
        trial: str,
        cfg: BackfillConfig,
        write: Callable[[str, bytes, dict[str, Any], int], None],
        requester: Requester = no_requests,
        *,
        reorder_s: float = 1.0,
        max_rovers: int = 1000,
    ) -> None:
        self.trial = trial
        self.write = write
        self.reorder_s = reorder_s
        self.max_rovers = max_rovers
        self.rovers: dict[str, _Rover] = {}
        #: fixes not followed, by reason (a bad fix, a rover beyond max_rovers)
        self.untracked: Counter[str] = Counter()
        self._held: dict[str, _Rover] = {}
        self.manager = BackfillManager(self, cfg, trial, requester)
        self._fix_key_prefix = f"{keys.trial_root(trial)}/rover/"

    # ------------------------------------------------------------------ rovers
    def _rover(self, rover_id: str) -> _Rover | None:
        r = self.rovers.get(rover_id)
        if r is None:
            if len(self.rovers) >= self.max_rovers or not ID_RE.match(rover_id):
                return None
            r = self.rovers[rover_id] = _Rover(rover_id, self.reorder_s)
            self.manager.adopt(r.backfill)
        return r

    def resume(self, fixes_by_rover: dict[str, tuple[Any, Any]], now: float) -> None:
        """The fixes of the earlier files (rover -> (FixArray, publish times)): the gaps inside
        them are asked for, and every fix after each rover's last one up to the first received
        now is asked for by GNSS time (whatever its seq: the rover may have restarted too)."""
        for rid, (fx, tp) in fixes_by_rover.items():
            r = self._rover(rid)
            if r is None or len(fx) == 0:
                continue
            fx, _tp, _dups = dedupe_sorted(fx, tp)
            seq, t = fx.seq, fx.t_ns
            for i in forward_gaps(seq).tolist():
                r.on_gap(int(seq[i]), int(t[i]), int(seq[i + 1]), int(t[i + 1]), now)
            # (by time: the rover may have restarted meanwhile, its seqs counting from 0)
            r.order.expect_after(int(t[-1]))

    # ------------------------------------------------------------------ fixes
    def _arrive(self, r: _Rover, f: schema.Fix, now: float) -> str:
        o = r.order  # (f's values fit the engine's columns: schema.Fix bounds them)
        prev_seq, prev_t, restarts = o.last_seq, o.last_t, r.counts["seq_restarts"]
        what = o.arrive(f, now, time.time_ns())
        o.take()  # released fixes are only followed here, not kept
        if r.counts["seq_restarts"] > restarts and prev_t > 0:
            # a new process run of the rover: the end of the previous one, and the start of
            # this one, may have passed while the recorder was down or the link was
            n = -(-(f.t_gnss_ns - prev_t) * MAX_FIX_RATE_HZ // 10**9)
            r.backfill.on_restart(prev_seq, prev_t, f.seq, f.t_gnss_ns, now, n)
        if o.heap:
            self._held[f.rover] = r
        return what

    def on_sample(self, key: str, d: dict[str, Any], mtype: str, now: float) -> None:
        """A recorded `fix` or `fix_batch` map on `key`: followed when on its rover's fix key."""
        if not (key.startswith(self._fix_key_prefix) and key.endswith("/fix")):
            return
        rid = key[len(self._fix_key_prefix) : -len("/fix")]
        items = [d] if mtype == "fix" else d.get("fixes")
        if not isinstance(items, list):
            return
        r = self._rover(rid)
        if r is None:
            self.untracked["rover_not_followed"] += len(items)
            return
        for item in items:
            try:
                f = schema.from_dict(item, schema.Fix)
            except SchemaError as e:
                self.untracked[e.reason] += 1
                continue
            if f.rover != rid:
                self.untracked["rover_mismatch"] += 1
                continue
            self._arrive(r, f, now)

    def backfill_reply(self, rover_id: str, payload: bytes, now: float) -> None:
        """A journal reply (evaluator.backfill.BackfillHost): its fixes into the recording."""
        r = self.rovers.get(rover_id)
        if r is None:
            return
        try:
            batch = schema.decode(payload, schema.FixBatch)
        except SchemaError as e:
            r.backfill.count("backfill_rejected")
            r.backfill.log_limited("bad_reply", logging.WARNING, "bad journal reply: %s", e)
            return
        key = keys.rover_fix(self.trial, rover_id)
        for item in batch.fixes:
            try:
                f = schema.from_dict(item, schema.Fix)
                if f.rover != rover_id:
                    raise SchemaError("rover_mismatch", f"a fix of {f.rover!r}")
            except SchemaError as e:
                r.backfill.count("backfill_rejected")
                r.backfill.log_limited("bad_item", logging.WARNING, "bad journal fix: %s", e)
                continue
            if self._arrive(r, f, now) == DUPLICATE:
                continue
            self.write(key, msgpack.packb(item), item, time.time_ns())
            r.counts["backfill_written"] += 1

    def revise(self, rover_id: str, sl: RunSlice, revision: int) -> None:
        """(BackfillHost) The recorder evaluates no runs: nothing to revise."""

    # ------------------------------------------------------------------ the loop
    def tick(self, now: float) -> None:
        """Release fixes whose reorder window passed (gaps are found then), feed replies,
        send due requests."""
        for rid, r in list(self._held.items()):
            r.order.release(now)
            r.order.take()
            if not r.order.heap:
                del self._held[rid]
        self.manager.tick(now)

    def status(self) -> dict[str, dict[str, int]]:
        """rover -> its GAP_COUNTERS (rovers with any gap)."""
        return {
            rid: {k: int(r.counts.get(k, 0)) for k in GAP_COUNTERS}
            for rid, r in sorted(self.rovers.items())
            if r.counts.get("seq_gaps") or r.counts.get("restart_spans")
        }

    def changed(self) -> dict[str, dict[str, int]]:
        """status() of the rovers whose counters changed since the last call."""
        out = {}
        for rid, st in self.status().items():
            r = self.rovers[rid]
            if st != r.logged:
                r.logged = st
                out[rid] = st
        return out


class Recorder:
    """The recording loop; `run()` blocks until `stop()`."""

    def __init__(self, cfg: RecorderConfig) -> None:
        self.cfg = cfg
        self.files: list[Path] = []
        self.messages = 0
        self.counts: Counter[str] = Counter()
        self.rejects: Counter[str] = Counter()
        self._stop = threading.Event()
        self.ready = threading.Event()
        self._w: RecordingWriter | None = None
        self._opened = 0.0
        self._session: Any = None
        self._error_log = RateLog(log, 10.0)
        bf = cfg.backfill
        self.gaps: RecordGaps | None = None
        if bf is not None and bf.enabled:
            self.gaps = RecordGaps(
                cfg.trial, bf, self._write, self._request,
                reorder_s=cfg.reorder_s, max_rovers=cfg.max_rovers,
            )  # fmt: skip

    def _request(
        self,
        selector: str,
        on_reply: Callable[[bytes | None, str | None], None],
        on_done: Callable[[], None],
    ) -> bool:
        """A journal backfill request (evaluator.backfill.zenoh_get)."""
        assert self.cfg.backfill is not None
        return zenoh_get(self._session, selector, on_reply, on_done, self.cfg.backfill.timeout_s)

    def _name(self, k: int) -> Path:
        """The k-th file name of this output: `OUT.mcap`, `OUT.1.mcap`, ... (k = 0, 1, ...), or
        with rotation `OUT-000.mcap`, `OUT-001.mcap`, ..."""
        out = self.cfg.output
        suffix = out.suffix or ".mcap"
        if self._rotating():
            return out.with_name(f"{out.stem}-{k:03d}{suffix}")
        return out if k == 0 else out.with_name(f"{out.stem}.{k}{suffix}")

    def _rotating(self) -> bool:
        return self.cfg.rotate_bytes is not None or self.cfg.rotate_s is not None

    def earlier_files(self) -> list[Path]:
        """The files of this output name that exist already (an earlier run of the same
        command line): `OUT.mcap`, `OUT.1.mcap`, ... up to the first free name, or every
        rotated `OUT-NNN.mcap`."""
        out = self.cfg.output
        if not self._rotating():
            found, k = [], 0
            while (p := self._name(k)).exists():
                found.append(p)
                k += 1
            return found
        suffix = out.suffix or ".mcap"
        pat = re.compile(re.escape(out.stem) + r"-[0-9]{3,}" + re.escape(suffix))
        return sorted(p for p in out.parent.glob(f"{out.stem}-*{suffix}") if pat.fullmatch(p.name))

    def resume(self, now: float) -> None:
        """Follow on from the earlier files of this output name (see module doc): the last
        fix of each rover and the gaps inside them are where the backfill starts."""
        files = self.earlier_files()
        if self.gaps is None or not files:
            return
        try:
            t_last = last_log_time_ns(files)
            since = None if t_last is None else t_last - int(self.cfg.resume_window_s * 1e9)
            rec = read_recording(files, since_log_ns=since)
        except NavtestError as e:  # unreadable: recorded anew, nothing asked for
            log.warning("earlier recording not read (%s): no backfill from it", e)
            return
        self.gaps.resume({rid: (fx, rec.fix_t_pub_ns[rid]) for rid, fx in rec.fixes.items()}, now)
        log.info(
            "following on from %s: %d rovers, %d fixes of their last %g s%s%s",
            ", ".join(str(p) for p in files),
            len(rec.fixes),
            sum(len(fx) for fx in rec.fixes.values()),
            self.cfg.resume_window_s,
            f" ({rec.chunks_skipped} older chunks passed over)" if rec.chunks_skipped else "",
            " (cut short: a crash)" if rec.truncated else "",
        )

    def stop(self) -> None:
        """Finish the recording (the file is closed properly)."""
        self._stop.set()

    def _path(self) -> Path:
        """The next file to write. An existing file is never overwritten (a recorder started
        again with the same command line after a crash keeps the crashed file): the name
        takes the next free number instead, `OUT.1.mcap`, `OUT.2.mcap`, ... (rotated files:
        the next free `OUT-NNN.mcap`)."""
        k0 = k = len(self.files) if self._rotating() else 0
        while (p := self._name(k)).exists():
            k += 1
        if k > k0:
            log.warning(
                "%s exists (an earlier recording, kept): recording to %s", self._name(k0), p
            )
        return p

    def _open(self) -> RecordingWriter:
        p = self._path()
        p.parent.mkdir(parents=True, exist_ok=True)
        w = RecordingWriter(p, compression=self.cfg.compression, chunk_size=self.cfg.chunk_size)
        self.files.append(p)
        self._opened = time.monotonic()
        log.info("recording %s to %s", keys.trial_all(self.cfg.trial), p)
        return w

    def _maybe_rotate(self, now: float) -> None:
        w = self._w
        assert w is not None
        rb, rs = self.cfg.rotate_bytes, self.cfg.rotate_s
        if (rb is not None and w.bytes_written >= rb) or (
            rs is not None and now - self._opened >= rs
        ):
            w.close()
            self._w = self._open()

    def write_sample(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Record one sample (public for tests)."""
        try:
            d = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        except Exception:
            d = None
        mtype = peek_type(d)
        self._write(key, payload, d, log_time_ns)
        if self.gaps is not None and mtype in ("fix", "fix_batch"):
            assert isinstance(d, dict)
            try:
                self.gaps.on_sample(key, d, mtype, time.monotonic())
            except Exception as e:  # following gaps must never cost the recording
                self._gap_failed("on_sample", e)

    def _gap_failed(self, where: str, e: Exception) -> None:
        assert self.gaps is not None
        self.gaps.untracked[f"internal_{where}"] += 1
        self._error_log.hit(where, logging.ERROR, "backfill %s failed: %r", where, e)

    def _write(self, key: str, payload: bytes, d: Any, log_time_ns: int) -> None:
        """Write one payload (`d`: its decoded map, or None when it is not msgpack)."""
        w = self._w
        assert w is not None
        mtype = peek_type(d)
        if mtype is None:
            self.rejects["not_a_navtest_message"] += 1
            w.write(key, payload, msg_type=None, log_time_ns=log_time_ns)
            self.messages += 1
            return
        assert isinstance(d, dict)
        t_pub = d.get("t_pub_ns")
        seq = d.get("seq")
        w.write(
            key,
            payload,
            msg_type=mtype,
            log_time_ns=log_time_ns,
            publish_time_ns=t_pub if isinstance(t_pub, int) and t_pub >= 0 else None,
            sequence=seq if isinstance(seq, int) and seq >= 0 else None,
        )
        self.messages += 1
        self.counts[mtype] += 1
        if self.cfg.location_fix:
            if mtype == "fix":
                w.write_location_fix(self.cfg.trial, d, log_time_ns)
            elif mtype == "fix_batch" and isinstance(d.get("fixes"), list):
                for item in d["fixes"]:
                    if isinstance(item, dict):
                        w.write_location_fix(self.cfg.trial, item, log_time_ns)

    def _log_gaps(self, final: bool = False) -> None:
        """One line per rover whose backfill counters changed (at the end: every rover's)."""
        if self.gaps is None:
            return
        st = self.gaps.status() if final else self.gaps.changed()
        for rid, c in st.items():
            log.info(
                "%s%s: %d gaps (%d fixes missing), %d requests, %d fixes came (%d written), "
                "%d gaps given up (%d fixes not got); %d rover restarts, %d spans asked for by "
                "time or across a restart",
                "backfill totals " if final else "backfill ", rid, c["seq_gaps"],
                c["gap_fixes"], c["backfill_requested"], c["backfill_fixes"],
                c["backfill_written"], c["backfill_failed"], c[MISSING], c["seq_restarts"],
                c["restart_spans"],
            )  # fmt: skip

    def run(self) -> int:
        """Record until stop(); returns an exit code."""
        import zenoh

        self.resume(time.monotonic())
        self._w = self._open()
        session = self._session = open_session(self.cfg.zenoh)
        try:
            sub = session.declare_subscriber(
                keys.trial_all(self.cfg.trial), zenoh.handlers.FifoChannel(1 << 16)
            )
            self.ready.set()
            last_flush = next_status = time.monotonic()
            while not self._stop.is_set():
                n = 0
                while n < 4096:
                    s = sub.try_recv()
                    if s is None:
                        break
                    self.write_sample(str(s.key_expr), s.payload.to_bytes(), time.time_ns())
                    n += 1
                now = time.monotonic()
                if self.gaps is not None:
                    try:
                        self.gaps.tick(now)
                    except Exception as e:  # (as above)
                        self._gap_failed("tick", e)
                if now - last_flush >= self.cfg.flush_s:
                    self._w.flush()
                    last_flush = now
                    self._maybe_rotate(now)
                if now >= next_status:
                    next_status = now + self.cfg.status_s
                    self._log_gaps()
                if n == 0:
                    time.sleep(0.005)
            # drain what already arrived
            while True:
                s = sub.try_recv()
                if s is None:
                    break
                self.write_sample(str(s.key_expr), s.payload.to_bytes(), time.time_ns())
            if self.gaps is not None:
                self.gaps.tick(time.monotonic())  # replies already in
            with contextlib.suppress(Exception):
                sub.undeclare()
        finally:
            self._session = None
            with contextlib.suppress(Exception):
                session.close()
            self._w.close()
        if self.rejects:
            log.warning(
                "recorded %d payloads that are not navtest messages", sum(self.rejects.values())
            )
        self._log_gaps(final=True)
        return 0
