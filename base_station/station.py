"""The base station service: bytes from a source -> RTCM3 frames (CRC-checked) -> one
`schema.RtcmCorrection` per epoch on `keys.base_rtcm` (lossy, express), and a
`schema.BaseStatus` about once a second on `keys.base_status`.

Batching: frames are collected while an epoch is in progress and published when it is
complete, which is when an observation message arrives with its multiple-message bit clear
(the receiver says "last of this epoch"), or when the source goes quiet for `quiet_s` after
frames arrived (non-observation traffic such as 1005 alone), or when the batch is older than
`max_batch_s`. So a rover gets a whole epoch in one sample, at most a few ms after its last byte.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

from base_station.rtcmgen import frame_epoch, parse_station
from navtest import keys, schema
from navtest.frame import Origin
from navtest.rtcm import RtcmFrame, RtcmFramer, frame_payload
from navtest.sources import ByteSource
from navtest.zlink import LinkWatch

log = logging.getLogger("navtest.base")


@dataclass
class RateWindow:
    """Counts events per key over a sliding window (for message rates and bytes/s)."""

    window_s: float = 10.0
    start: float = field(default_factory=time.monotonic)
    _events: deque[tuple[float, str, int]] = field(default_factory=deque)

    def add(self, t: float, key: str, n: int = 1) -> None:
        """Record n events of `key` at monotonic time t."""
        self._events.append((t, key, n))

    def rates(self, now: float) -> dict[str, float]:
        """Events per second per key over the window ending at `now`."""
        while self._events and self._events[0][0] < now - self.window_s:
            self._events.popleft()
        c: Counter[str] = Counter()
        first: dict[str, float] = {}
        last: dict[str, float] = {}
        for t, k, n in self._events:
            c[k] += n
            first.setdefault(k, t)
            last[k] = t
        if now - self.start >= self.window_s:
            return {k: v / self.window_s for k, v in sorted(c.items())}
        # window not yet full: rate over the span between the first and the last event
        out = {}
        for k, v in sorted(c.items()):
            span = last[k] - first[k]
            out[k] = (v - 1) / span if v >= 2 and span > 0.5 else v / max(1.0, now - self.start)
        return out


class BaseStation:
    """Frames a source's bytes and publishes corrections and status on Zenoh."""

    def __init__(
        self,
        session: Any,
        trial: str,
        base_id: str,
        source: ByteSource,
        *,
        status_period_s: float = 1.0,
        quiet_s: float = 0.02,
        max_batch_s: float = 0.5,
        rate_window_s: float = 10.0,
        outage: tuple[float, float] | None = None,
        links: LinkWatch | None = None,
    ) -> None:
        self.session = session
        self.trial = trial
        self.base_id = base_id
        self.source = source
        self.status_period_s = status_period_s
        self.quiet_s = quiet_s
        self.max_batch_s = max_batch_s
        #: the Zenoh link state of the session, for the status
        self.links = links
        self.framer = RtcmFramer(source.name)
        self.key_rtcm = keys.base_rtcm(trial, base_id)
        self.key_status = keys.base_status(trial, base_id)
        self._pub_rtcm: Any = None
        self._online_mx = threading.Lock()
        self._pub_status: Any = None
        self.seq = 0
        self.frames_published = 0
        self.antenna: Origin | None = None
        self.station_id: int | None = None
        self.errors: Counter[str] = Counter()
        self._rates = RateWindow(rate_window_s)
        self._bytes = RateWindow(rate_window_s)
        self._batch: list[RtcmFrame] = []
        self._batch_t0 = 0.0
        self._last_byte_t = 0.0
        self._last_err_logged: str | None = None
        self._started = time.monotonic()
        #: scripted outage (start s after start, length s): corrections are held back
        self.outage = outage
        self.epochs_held_back = 0

    # ------------------------------------------------------------------ pure-ish steps

    def _note_frame(self, fr: RtcmFrame, now: float) -> bool:
        """Update statistics for a good frame; True when it ends an epoch."""
        self._rates.add(now, str(fr.msg_type))
        if fr.msg_type in (1005, 1006):
            try:
                st = parse_station(frame_payload(fr))
            except ValueError as e:
                self.errors["bad_1005"] += 1
                log.warning("%s: undecodable %d: %s", self.source.name, fr.msg_type, e)
                st = None
            if st is not None:
                pos = st.geodetic()
                if self.antenna is None or abs(pos.lat_deg - self.antenna.lat_deg) > 1e-8:
                    log.info(
                        "antenna position from %d (station %d): lat %.9f lon %.9f h %.4f m",
                        fr.msg_type,
                        st.station_id,
                        pos.lat_deg,
                        pos.lon_deg,
                        pos.h_m,
                    )
                self.antenna = pos
                self.station_id = st.station_id
        ep = frame_epoch(fr.data)
        return ep is not None and not ep[1]

    def handle_bytes(self, data: bytes, now: float) -> list[list[RtcmFrame]]:
        """Feed source bytes; returns the epochs (lists of frames) completed by them."""
        out: list[list[RtcmFrame]] = []
        if data:
            self._bytes.add(now, "b", len(data))
            self._last_byte_t = now
        before = sum(self.framer.errors.values())
        for fr in self.framer.feed(data):
            if not self._batch:
                self._batch_t0 = now
            self._batch.append(fr)
            if self._note_frame(fr, now):
                out.append(self._batch)
                self._batch = []
        # one line per burst of bad input, not per byte
        if (
            sum(self.framer.errors.values()) != before
            and self.framer.last_error
            and self.framer.last_error != self._last_err_logged
        ):
            log.warning("%s", self.framer.last_error)
            self._last_err_logged = self.framer.last_error
        if self._batch and (
            (not data and now - self._last_byte_t >= self.quiet_s)
            or now - self._batch_t0 >= self.max_batch_s
        ):
            out.append(self._batch)
            self._batch = []
        return out

    def correction(self, frames: list[RtcmFrame]) -> schema.RtcmCorrection:
        """The wire message for one epoch's frames (seq increments)."""
        msg = schema.RtcmCorrection(
            base=self.base_id,
            seq=self.seq,
            t_pub_ns=time.time_ns(),
            frames=[f.data for f in frames],
            msg_types=[f.msg_type for f in frames],
        )
        self.seq += 1
        return msg

    def status(self, now: float) -> schema.BaseStatus:
        """The current BaseStatus."""
        src = self.source
        state = src.state
        if src.kind == "sim" and state == "connected":
            state = "sim"
        elif state == "eof":
            state = "stopped"
        elif state not in ("connected", "reconnecting", "stopped", "sim", "starting"):
            state = "reconnecting"
        errs: Counter[str] = Counter()
        errs.update(self.framer.errors)
        errs.update(src.errors)
        errs.update(self.errors)
        detail = src.detail
        if src.state == "eof":
            detail = (detail + "; " if detail else "") + "end of file"
        return schema.BaseStatus(
            base=self.base_id,
            t_pub_ns=time.time_ns(),
            source=src.name,
            state=state,
            antenna_lat_deg=self.antenna.lat_deg if self.antenna else None,
            antenna_lon_deg=self.antenna.lon_deg if self.antenna else None,
            antenna_h_m=self.antenna.h_m if self.antenna else None,
            msg_rates_hz=self._rates.rates(now),
            bytes_per_s=self._bytes.rates(now).get("b", 0.0),
            frames_ok=self.framer.frames,
            frames_dropped=self.framer.errors.get("bad_crc", 0)
            + self.framer.errors.get("truncated", 0),
            errors=dict(errs),
            detail=detail,
            outage=self.in_outage(now),
            source_reconnects=src.reconnects,
            source_error=src.last_error,
            zenoh_state=self.links.state if self.links is not None else "",
            zenoh_reconnects=self.links.reconnects if self.links is not None else 0,
            zenoh_error=self.links.last_error if self.links is not None else "",
        )

    def in_outage(self, now: float) -> bool:
        """True while the scripted outage holds corrections back."""
        if self.outage is None:
            return False
        t = now - self._started
        return self.outage[0] <= t < self.outage[0] + self.outage[1]

    # ------------------------------------------------------------------ the loop

    def publish(self, frames: list[RtcmFrame]) -> None:
        """Publish one epoch (counted as "no_session" before the Zenoh session is open)."""
        pub = self._pub_rtcm
        if pub is None:
            self.errors["no_session"] += 1
            return
        pub.put(self.correction(frames).encode())
        self.frames_published += len(frames)

    def start(self) -> None:
        """Declare the publishers on `self.session`."""
        from navtest import zconf

        self._pub_status = zconf.publisher_lossy(self.session, self.key_status, express=False)
        self._pub_rtcm = zconf.publisher_lossy(self.session, self.key_rtcm)

    def go_online(self, session: Any) -> None:
        """Start publishing on `session`, opened while `run` was already reading (a Zenoh
        client waits for its router at open)."""
        with self._online_mx:
            if self._pub_rtcm is None:
                self.session = session
                self.start()

    def run(
        self, stop: threading.Event, *, exit_on_eof: bool = False, wait_subscriber_s: float = 0.0
    ) -> None:
        """Read, frame, publish until `stop` is set (or the file ends, with exit_on_eof).
        With wait_subscriber_s > 0 the source is not read until a subscriber of the
        corrections key is matched (or that many seconds passed): a file replay then starts
        when someone listens. With no session yet (None) nothing is published until
        `go_online`."""
        if self.session is not None:
            self.go_online(self.session)
        deadline = time.monotonic() + wait_subscriber_s
        while (
            wait_subscriber_s > 0
            and not stop.is_set()
            and time.monotonic() < deadline
            and (self._pub_rtcm is None or not self._pub_rtcm.matching_status.matching)
        ):
            time.sleep(0.02)
        next_status = time.monotonic()
        eof_seen_at: float | None = None
        try:
            while not stop.is_set():
                data = self.source.read(timeout_s=min(0.05, self.quiet_s * 2 or 0.05))
                now = time.monotonic()
                for epoch in self.handle_bytes(data, now):
                    if self.in_outage(now):
                        self.epochs_held_back += 1
                    else:
                        self.publish(epoch)
                if now >= next_status and self._pub_status is not None:
                    self._pub_status.put(self.status(now).encode())
                    next_status = now + self.status_period_s
                if self.source.eof:
                    if self._batch:
                        self.publish(self._batch)
                        self._batch = []
                    if eof_seen_at is None:
                        self.framer.flush()
                        eof_seen_at = now
                        log.info(
                            "%s: end of file: %d frames published, errors %s",
                            self.source.name,
                            self.frames_published,
                            dict(self.framer.errors) or "none",
                        )
                    if exit_on_eof:
                        break
        finally:
            if self._batch:
                self.publish(self._batch)
                self._batch = []
            self.source.close()
            # a last status so subscribers see "stopped"
            if self._pub_status is not None:
                self._pub_status.put(self.status(time.monotonic()).encode())


def rtcm_schedule(data: bytes) -> list[tuple[int, float]]:
    """The replay schedule of an RTCM3 capture: (byte offset where an epoch's bytes start,
    its epoch time in s), from the observation messages' epoch times (GPS-like systems when
    present, else GLONASS). Non-observation frames go with the epoch that follows them."""
    from navtest.rtcm import iter_frames

    frames, _f = iter_frames(data)
    obs = [(fr, frame_epoch(fr.data)) for fr in frames]
    has_gps_like = any(ep is not None and not 1081 <= fr.msg_type <= 1087 and not
                       1009 <= fr.msg_type <= 1012 for fr, ep in obs)  # fmt: skip
    sched: list[tuple[int, float]] = []
    last_t: float | None = None
    wrap = 0.0
    boundary = 0
    for fr, ep in obs:
        if ep is None:
            continue
        glo = 1081 <= fr.msg_type <= 1087 or 1009 <= fr.msg_type <= 1012
        if glo == has_gps_like:
            boundary = fr.offset + len(fr.data)
            continue
        period = 86400.0 if glo else 604800.0
        # BeiDou epochs are BDT, 14 s behind GPS time
        t = ep[0] / 1000.0 + (14.0 if 1121 <= fr.msg_type <= 1127 else 0.0) + wrap
        if last_t is not None and t < last_t - period / 2:
            wrap += period
            t += period
        if last_t is None or abs(t - last_t) > 1e-3:
            sched.append((boundary if sched else 0, t))
            last_t = t
        boundary = fr.offset + len(fr.data)
    return sched
