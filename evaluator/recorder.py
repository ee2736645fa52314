"""`navtest record`: every sample on a trial's keys into MCAP (navtest.recording convention).

One FifoChannel subscription on `navtest/<trial>/**`; each sample is written with its exact
payload, receipt time as log time and the sender's `t_pub_ns` as publish time. Fixes also go
to a per-rover Foxglove LocationFix channel. The chunk in progress is closed at least every
`flush_s` seconds, so a crash or `kill -9` loses at most that much; files rotate by size or
time (`<stem>-NNN.mcap`). Payloads that are not valid msgpack maps are still recorded (on a
schema-less channel of their key) and counted: a recorder never drops data it cannot read.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from navtest import keys
from navtest.recording import DEFAULT_CHUNK_SIZE, RecordingWriter, peek_type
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

    def stop(self) -> None:
        """Finish the recording (the file is closed properly)."""
        self._stop.set()

    def _path(self) -> Path:
        """The next file to write. An existing file is never overwritten (a recorder started
        again with the same command line after a crash keeps the crashed file): the name
        takes the next free number instead, `OUT.1.mcap`, `OUT.2.mcap`, ... (rotated files:
        the next free `OUT-NNN.mcap`)."""
        out = self.cfg.output
        suffix = out.suffix or ".mcap"
        if self.cfg.rotate_bytes is None and self.cfg.rotate_s is None:
            p, k = out, 0
            while p.exists():
                k += 1
                p = out.with_name(f"{out.stem}.{k}{suffix}")
        else:
            k = len(self.files)
            while (p := out.with_name(f"{out.stem}-{k:03d}{suffix}")).exists():
                k += 1
        if p != out and not self.files:
            log.warning("%s exists (an earlier recording, kept): recording to %s", out, p)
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
        w = self._w
        assert w is not None
        try:
            d = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        except Exception:
            d = None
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

    def run(self) -> int:
        """Record until stop(); returns an exit code."""
        import zenoh

        self._w = self._open()
        session = open_session(self.cfg.zenoh)
        try:
            sub = session.declare_subscriber(
                keys.trial_all(self.cfg.trial), zenoh.handlers.FifoChannel(1 << 16)
            )
            self.ready.set()
            last_flush = time.monotonic()
            while not self._stop.is_set():
                n = 0
                while n < 4096:
                    s = sub.try_recv()
                    if s is None:
                        break
                    self.write_sample(str(s.key_expr), s.payload.to_bytes(), time.time_ns())
                    n += 1
                now = time.monotonic()
                if now - last_flush >= self.cfg.flush_s:
                    self._w.flush()
                    last_flush = now
                    self._maybe_rotate(now)
                if n == 0:
                    time.sleep(0.005)
            # drain what already arrived
            while True:
                s = sub.try_recv()
                if s is None:
                    break
                self.write_sample(str(s.key_expr), s.payload.to_bytes(), time.time_ns())
            with contextlib.suppress(Exception):
                sub.undeclare()
        finally:
            with contextlib.suppress(Exception):
                session.close()
            self._w.close()
        if self.rejects:
            log.warning(
                "recorded %d payloads that are not navtest messages", sum(self.rejects.values())
            )
        return 0
