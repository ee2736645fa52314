"""The rover agent service: receiver bytes -> navtest.logio.StreamDecoder -> one
`schema.Fix` per epoch on `keys.rover_fix` (reliable, congestion control BLOCK) and into the
local MCAP journal; `schema.RoverStatus` about once a second on `keys.rover_status`; RTCM
corrections from the base (`keys.base_rtcm`) written unchanged to the receiver; backfill
requests for fixes the network lost answered on `keys.rover_journal` (rover_agent.backfill).

The same code runs for real receivers (serial, TCP, file) and the simulated one (which is a
ByteSource speaking NMEA too), so the simulator exercises the real parsing path.

Base selection: `--base ID` takes only that base; by default ("any") the rover follows the
first base it hears and switches only after that base has been silent for `switch_after_s`
(mixing two bases' observations would break a receiver's RTK).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack

from navtest import keys, schema
from navtest.errors import SchemaError
from navtest.journal import Journal
from navtest.quality import name_of
from navtest.sources import ByteSource
from navtest.zlink import LinkWatch

log = logging.getLogger("navtest.rover")

#: corrections older than this are "stale" in the status
STALE_AFTER_S = 5.0
#: report name per GGA quality code (navtest.quality.name_of goes through numpy: per fix,
#: that cost more than the rest of the bookkeeping)
_QUALITY_NAME = {q: name_of(q) for q in range(10)}
_FIX_FIELDS = tuple(f.name for f in dataclasses.fields(schema.Fix))
_FIX_HEAD = {"type": schema.Fix.TYPE, "v": schema.Fix.VERSION}


def encode_fix(fix: schema.Fix) -> bytes:
    """`fix.encode()`, byte for byte (same map, same order), without the per-call
    dataclasses.fields() walk."""
    d = dict(_FIX_HEAD)
    for name in _FIX_FIELDS:
        d[name] = getattr(fix, name)
    return msgpack.packb(d, use_bin_type=True)


def fix_from_record(
    rec: dict[str, Any],
    rover: str,
    seq: int,
    t_pub_ns: int,
    base: str | None,
    agent_age_s: float | None,
) -> schema.Fix:
    """The wire fix of one decoded epoch (StreamDecoder record with FixArray column names).
    Raises SchemaError("no_position"/"no_time") when the epoch has no usable position/time.
    The correction age is the receiver's own (GGA) when it reports one, else the agent's."""

    def num(k: str) -> float | None:
        v = rec.get(k)
        if v is None:
            return None
        f = float(v)
        return f if math.isfinite(f) else None

    lat, lon = num("lat_deg"), num("lon_deg")
    if lat is None or lon is None:
        raise SchemaError("no_position", "epoch without latitude/longitude")
    t = rec.get("t_ns")
    if not isinstance(t, int) or t <= 0:
        raise SchemaError("no_time", f"epoch without a GNSS time (t_ns={t!r})")
    sats = rec.get("sats")
    age = num("corr_age_s")
    q = int(rec.get("quality") or 0)
    return schema.Fix(
        rover=rover,
        seq=seq,
        t_gnss_ns=int(t),
        t_pub_ns=t_pub_ns,
        lat_deg=lat,
        lon_deg=lon,
        h_m=num("h_m") or 0.0,
        quality=q if 0 <= q <= 9 else 0,
        sats=int(sats) if isinstance(sats, int) and sats >= 0 else None,
        hdop=num("hdop"),
        h_acc_m=num("h_acc_m"),
        speed_mps=num("speed_mps"),
        course_deg=num("course_deg"),
        corr_age_s=age if age is not None else agent_age_s,
        base=base,
    )


def guarded_callback(
    handle: Callable[[str, bytes], None], reject: Callable[[str, str, str], None]
) -> Callable[[Any], None]:
    """A Zenoh subscriber callback calling handle(key, payload bytes); an exception in it is
    counted and logged as reason "internal" through `reject` (a Zenoh callback must never die
    on bad input)."""

    def cb(sample: Any) -> None:
        try:
            handle(str(sample.key_expr), sample.payload.to_bytes())
        except Exception as e:
            reject("internal", str(sample.key_expr), repr(e))

    return cb


def decode_correction(
    payload: bytes, key: str, reject: Callable[[str, str, str], None]
) -> schema.RtcmCorrection | None:
    """The validated correction of one rtcm sample, or None after `reject(reason, key,
    message)` when it is not msgpack, not an "rtcm" message, or holds a frame whose RTCM3
    header (preamble 0xD3, 10-bit length) does not match its size."""
    try:
        msg = schema.decode(payload, schema.RtcmCorrection)
    except SchemaError as e:
        reject(e.reason, key, str(e))
        return None
    for fr in msg.frames:
        n = len(fr)
        if n < 6 or fr[0] != 0xD3 or (((fr[1] & 0x03) << 8) | fr[2]) + 6 != n:
            reject("bad_frame", key, f"frame of {n} bytes is not one RTCM3 frame")
            return None
    return msg


class CorrectionHub:
    """One corrections subscriber for every rover of a process (`navtest rover --also`):
    each sample is decoded and validated once and handed to each rover that takes its base,
    instead of one subscriber per rover each decoding the same bytes. A reject is counted
    by every rover it was meant for, as separate subscribers would have."""

    def __init__(self, session: Any, agents: list[RoverAgent]) -> None:
        self.session = session
        self.agents = agents
        bases = {a.base_filter for a in agents}
        # one key for all: the common --base, or every base of the trial
        self.key = agents[0].key_rtcm if len(bases) == 1 else keys.base_rtcm(agents[0].trial)
        self._sub: Any = None
        for a in agents:
            a.shared_corrections = True

    def _reject(self, reason: str, key: str, message: str) -> None:
        for a in self.agents:
            a._reject(reason, key, message)

    def on_sample(self, key: str, payload: bytes) -> None:
        """Decode one sample once; give it to every rover that takes its base."""
        msg = decode_correction(payload, key, self._reject)
        if msg is None:
            return
        for a in self.agents:
            if a.corr_key_matches(msg.base):
                a.take_correction(msg)

    def start(self) -> None:
        """Declare the shared subscriber."""
        self._sub = self.session.declare_subscriber(
            self.key, guarded_callback(self.on_sample, self._reject)
        )

    def close(self) -> None:
        """Undeclare the subscriber."""
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


class RoverAgent:
    """One rover: publishes its receiver's fixes, forwards corrections to it."""

    def __init__(
        self,
        session: Any,
        trial: str,
        rover_id: str,
        source: ByteSource,
        *,
        base: str | None = None,
        journal: Journal | None = None,
        status_period_s: float = 1.0,
        switch_after_s: float = 10.0,
        epoch_gap_s: float = 0.0,
        links: LinkWatch | None = None,
    ) -> None:
        from navtest.logio import StreamDecoder

        self.session = session
        self.trial = trial
        self.rover_id = rover_id
        self.source = source
        self.base_filter = base
        self.journal = journal
        self.status_period_s = status_period_s
        self.switch_after_s = switch_after_s
        self.epoch_gap_s = epoch_gap_s
        #: the Zenoh link state of the session, for the status (shared by a process's rovers)
        self.links = links
        self.decoder = StreamDecoder(source.name)
        self.key_fix = keys.rover_fix(trial, rover_id)
        self.key_status = keys.rover_status(trial, rover_id)
        self.key_rtcm = keys.base_rtcm(trial, base or "*")
        self.seq = 0
        self.published = 0
        self.counts: Counter[str] = Counter()
        self.rejects: Counter[str] = Counter()
        self.corrections_in = 0
        self.active_base: str | None = base
        self._last_corr_t: float | None = None  # monotonic
        self._mx = threading.Lock()
        self._pub_fix: Any = None
        self._online_mx = threading.Lock()
        self._pub_status: Any = None
        self._sub: Any = None
        self._last_reject_log: dict[str, float] = {}
        #: corrections come from a CorrectionHub (one subscriber for every rover of a process)
        self.shared_corrections = False
        #: journal backfill (rover_agent.backfill.BackfillServer; set by backfill.attach)
        self.backfill: Any = None
        #: fault injection for tests (--drop-seq): seq -> withhold from publication
        self.drop_seq: Callable[[int], bool] | None = None
        #: the journal of this rover's previous run (its undelivered tail is published once
        #: the session is open; the journal opens its own file at the first write)
        self._previous_journal: Path | None = None
        if journal is not None:
            from rover_agent.backfill import journal_files

            files = journal_files(journal.dir)
            self._previous_journal = files[0] if files else None
        #: fixes of the previous run published again at start (see `republish_previous`)
        self.republished = 0

    # ------------------------------------------------------------------ corrections in

    def _reject(self, reason: str, key: str, message: str) -> None:
        with self._mx:
            self.rejects[reason] += 1
        now = time.monotonic()
        if now - self._last_reject_log.get(reason, -1e9) >= 5.0:
            # one line per reason every 5 s at most: a flood of junk must not flood the log
            self._last_reject_log[reason] = now
            log.warning("rejected sample on %s (%s): %s", key, reason, message)

    def on_correction(self, key: str, payload: bytes) -> None:
        """Handle one sample from the rtcm key: validate, pick the base, write to receiver."""
        msg = decode_correction(payload, key, self._reject)
        if msg is not None:
            self.take_correction(msg)

    def take_correction(self, msg: schema.RtcmCorrection) -> None:
        """One validated correction (decoded once per process when several rovers share
        it): pick the base, write its frames to the receiver."""
        now = time.monotonic()
        with self._mx:
            if self.base_filter is None:
                silent = self._last_corr_t is None or now - self._last_corr_t > self.switch_after_s
                if self.active_base != msg.base:
                    if self.active_base is not None and not silent:
                        self.rejects["other_base"] += 1
                        return
                    log.info("following corrections of base %s", msg.base)
                    self.active_base = msg.base
            self._last_corr_t = now
            self.corrections_in += 1
        data = b"".join(msg.frames)
        self.source.write(data)

    def corr_key_matches(self, base: str) -> bool:
        """Whether this rover takes corrections of `base` (its --base filter)."""
        return self.base_filter is None or self.base_filter == base

    def corr_age_s(self) -> float | None:
        """Seconds since the last accepted correction (None if none yet)."""
        with self._mx:
            last = self._last_corr_t
        return None if last is None else time.monotonic() - last

    # ------------------------------------------------------------------ fixes out

    def publish_record(self, rec: dict[str, Any]) -> schema.Fix | None:
        """Publish one decoded epoch (and journal it); None when it was rejected."""
        t_pub = time.time_ns()
        try:
            fix = fix_from_record(
                rec, self.rover_id, self.seq, t_pub, self.active_base, self.corr_age_s()
            )
        except (SchemaError, ValueError, TypeError) as e:
            self._reject(getattr(e, "reason", "bad_fix"), self.source.name, str(e))
            return None
        payload = encode_fix(fix)
        pub = self._pub_fix  # None until the Zenoh session is open (journaled all the same)
        if pub is not None and (self.drop_seq is None or not self.drop_seq(fix.seq)):
            pub.put(payload)
        if self.backfill is not None:
            self.backfill.keep(fix.seq, fix.t_gnss_ns, payload)
        if self.journal is not None:
            self.journal.write(
                self.key_fix,
                schema.Fix,
                payload,
                log_time_ns=t_pub,
                publish_time_ns=t_pub,
                sequence=fix.seq,
            )
        self.seq += 1
        self.published += 1
        self.counts[_QUALITY_NAME[fix.quality]] += 1
        return fix

    def status(self) -> schema.RoverStatus:
        """The current RoverStatus."""
        age = self.corr_age_s()
        corr = "none" if age is None else ("fresh" if age <= STALE_AFTER_S else "stale")
        state = self.source.state
        link = {"eof": "stopped", "starting": "reconnecting"}.get(state, state)
        if self.source.kind == "sim" and state == "connected":
            link = "sim"
        rej: Counter[str] = Counter()
        with self._mx:
            rej.update(self.rejects)
        rej.update(self.decoder.errors)
        rej.update({f"source_{k}": v for k, v in self.source.errors.items()})
        return schema.RoverStatus(
            rover=self.rover_id,
            t_pub_ns=time.time_ns(),
            source=self.source.name,
            link_state=link,
            corrections=corr,
            corr_age_s=age,
            base=self.active_base,
            counts=dict(self.counts),
            rejects=dict(rej),
            fixes_published=self.published,
            last_seq=self.seq - 1,
            journal=str(self.journal.path) if self.journal and self.journal.path else None,
            backfill={
                **(self.backfill.counts if self.backfill is not None else {}),
                **({"republished_at_start": self.republished} if self.republished else {}),
            },
            source_reconnects=self.source.reconnects,
            source_error=self.source.last_error,
            zenoh_state=self.links.state if self.links is not None else "",
            zenoh_reconnects=self.links.reconnects if self.links is not None else 0,
            zenoh_error=self.links.last_error if self.links is not None else "",
        )

    def _put_status(self) -> None:
        """Publish the status and journal it (the journal's statuses say when the rover had a
        Zenoh link: `republish_previous` of the next run reads them)."""
        st = self.status()
        payload = st.encode()
        if self._pub_status is not None:
            self._pub_status.put(payload)
        if self.journal is not None:
            self.journal.write(
                self.key_status,
                schema.RoverStatus,
                payload,
                log_time_ns=st.t_pub_ns,
                publish_time_ns=st.t_pub_ns,
            )

    def start(self) -> None:
        """Declare on `self.session`: the publishers, the corrections subscriber (unless a
        CorrectionHub feeds this rover) and the backfill queryable."""
        from navtest import zconf

        pub_fix = zconf.publisher_fix(self.session, self.key_fix)
        self._pub_status = zconf.publisher_lossy(self.session, self.key_status, express=False)
        if not self.shared_corrections:
            self._sub = self.session.declare_subscriber(
                self.key_rtcm, guarded_callback(self.on_correction, self._reject)
            )
        if self.backfill is not None:
            self.backfill.start(self.session, pub_fix.put)
        self._pub_fix = pub_fix

    def go_online(self, session: Any) -> None:
        """Start publishing on `session`, opened while `run` was already reading (a Zenoh
        client waits for its router at open): the fixes before were journaled only, and the
        backfill serves them."""
        with self._online_mx:
            if self._pub_fix is not None:
                return
            self.session = session
            self.start()
        if self._previous_journal is not None:
            threading.Thread(
                target=self.republish_previous, name=f"republish-{self.rover_id}", daemon=True
            ).start()

    def republish_previous(self, wait_match_s: float = 10.0) -> int:
        """Publish (as fix batches on the fix key, like a backfill with publish=1) the fixes
        of the previous run's journal that may never have reached anyone: those made after
        its last status that saw a Zenoh link, e.g. a rover killed while its router was
        down, whose restart begins a new seq count that no backfill request would cover.
        Waits up to `wait_match_s` for a subscriber first. Returns how many fixes."""
        from rover_agent.backfill import encode_batches, undelivered

        path = self._previous_journal
        pub = self._pub_fix
        if path is None or pub is None:
            return 0
        payloads = undelivered(path, self.key_fix, self.key_status)
        if not payloads:
            return 0
        deadline = time.monotonic() + wait_match_s
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.1)
        for batch in encode_batches(self.rover_id, payloads):
            pub.put(batch)
        self.republished = len(payloads)
        log.info(
            "%s: %d fixes of the previous run (%s) made after its last Zenoh link, published",
            self.rover_id,
            len(payloads),
            path.name,
        )
        return len(payloads)

    def run(self, stop: threading.Event, *, exit_on_eof: bool = False) -> None:
        """Read, decode, publish until `stop` (or the end of a file with exit_on_eof). With
        no session yet (None) fixes are journaled until `go_online`."""
        if self.session is not None:
            self.go_online(self.session)
        next_status = time.monotonic()
        # The decoder completes an epoch when the next one starts (one epoch late). Most
        # receivers send an epoch's sentences in one burst, so with epoch_gap_s > 0 a line
        # quiet that long after a complete line ends the epoch at once (lower latency; off by
        # default because a receiver that spaces GGA and RMC apart would get split epochs).
        quiet_flush = self.epoch_gap_s > 0
        pending_line_end = False
        last_data_t = 0.0
        try:
            while not stop.is_set():
                data = self.source.read(timeout_s=min(0.1, self.epoch_gap_s or 0.1))
                now = time.monotonic()
                if data:
                    for rec in self.decoder.feed(data):
                        self.publish_record(rec)
                    pending_line_end = data.endswith(b"\n")
                    last_data_t = now
                    if self.source.kind == "sim" and pending_line_end:
                        # the simulator delivers whole epochs per read
                        for rec in self.decoder.flush():
                            self.publish_record(rec)
                        pending_line_end = False
                elif quiet_flush and pending_line_end and now - last_data_t >= self.epoch_gap_s:
                    for rec in self.decoder.flush():
                        self.publish_record(rec)
                    pending_line_end = False
                if not data and self.source.eof:
                    for rec in self.decoder.flush():
                        self.publish_record(rec)
                    if exit_on_eof:
                        break
                now = time.monotonic()
                if now >= next_status:
                    self._put_status()
                    next_status = now + self.status_period_s
                if self.journal is not None:
                    self.journal.maybe_flush()
        finally:
            if self.backfill is not None:
                self.backfill.close()
            if self._sub is not None:
                self._sub.undeclare()
            for rec in self.decoder.flush():
                self.publish_record(rec)
            self.source.close()
            self._put_status()
            if self.journal is not None:
                self.journal.close()
