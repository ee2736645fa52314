"""RTCM 3 framing: find, check and build frames in a byte stream (no field decoding).

A frame is ``0xD3``, 6 reserved zero bits + a 10-bit payload length (0..1023), the payload
(its first 12 bits are the message number), then a 24-bit CRC-24Q over header + payload.
The CRC of a whole good frame, CRC bytes included, is 0.

`RtcmFramer` takes bytes in any chunking (serial reads, TCP segments, file blocks) and returns
the good frames byte-exact. It resynchronises on garbage: after a bad frame it restarts the
search one byte after the bad preamble, so a false ``0xD3`` inside garbage or a corrupted
length never swallows a real frame that follows. Every rejected byte is counted per reason.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

PREAMBLE = 0xD3
HEADER_LEN = 3
CRC_LEN = 3
MAX_PAYLOAD = 1023
#: the largest possible frame in bytes (header + 1023 payload bytes + CRC)
MAX_FRAME = HEADER_LEN + MAX_PAYLOAD + CRC_LEN

_CRC24Q_POLY = 0x1864CFB


def _make_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 16
        for _ in range(8):
            crc <<= 1
            if crc & 0x1000000:
                crc ^= _CRC24Q_POLY
        table.append(crc & 0xFFFFFF)
    return tuple(table)


_CRC_TABLE = _make_table()


def crc24q(data: bytes | bytearray | memoryview) -> int:
    """CRC-24Q (Qualcomm, as used by RTCM 3) of `data`, as an int in 0..0xFFFFFF.

    Over a whole frame including its CRC the result is 0.
    """
    crc = 0
    table = _CRC_TABLE
    for b in bytes(data):
        crc = ((crc << 8) & 0xFFFFFF) ^ table[(crc >> 16) ^ b]
    return crc


@dataclass(frozen=True, slots=True)
class RtcmFrame:
    """One good RTCM 3 frame.

    `data` is the whole frame (0xD3 .. CRC), byte-exact as received; `offset` is the byte
    offset of its preamble in the stream fed to the framer (counting from 0).
    """

    msg_type: int
    data: bytes
    offset: int

    @property
    def payload_len(self) -> int:
        """Payload length in bytes (from the header)."""
        return ((self.data[1] & 0x03) << 8) | self.data[2]


def frame_payload(frame: RtcmFrame | bytes) -> bytes:
    """The payload bytes of a frame (header and CRC removed)."""
    data = frame.data if isinstance(frame, RtcmFrame) else frame
    n = ((data[1] & 0x03) << 8) | data[2]
    return bytes(data[HEADER_LEN : HEADER_LEN + n])


def message_type(payload: bytes) -> int:
    """The 12-bit RTCM message number at the start of a payload (0 if it is too short)."""
    if len(payload) < 2:
        return 0
    return (payload[0] << 4) | (payload[1] >> 4)


def build_frame(payload: bytes) -> bytes:
    """A complete RTCM 3 frame (preamble, length, payload, CRC-24Q) around `payload`.

    Raises ValueError if the payload is longer than 1023 bytes.
    """
    n = len(payload)
    if n > MAX_PAYLOAD:
        raise ValueError(f"RTCM3 payload of {n} bytes; at most {MAX_PAYLOAD} fit in a frame")
    body = bytes((PREAMBLE, (n >> 8) & 0x03, n & 0xFF)) + bytes(payload)
    return body + crc24q(body).to_bytes(3, "big")


class RtcmFramer:
    """Incremental RTCM 3 framer. Feed it bytes, get complete good frames.

    Attributes:
        errors: rejects per reason: "garbage_bytes" (bytes outside any frame, counted per
            byte), "bad_length" (reserved header bits set), "bad_crc" (CRC mismatch),
            "truncated" (a frame cut off by `flush()` at end of stream).
        frames: number of good frames returned so far.
        messages: good frames per message number.
        bytes_total: bytes fed so far.
        last_error: description of the most recent reject, with its byte offset.
        keep_garbage: when True, the bytes that were not part of a good frame are kept in
            `garbage` (list of (offset, bytes)) for callers that parse other protocols from
            the same stream; off by default.
    """

    def __init__(self, source: str = "stream", *, keep_garbage: bool = False) -> None:
        self.source = source
        self.errors: Counter[str] = Counter()
        self.messages: Counter[int] = Counter()
        self.frames = 0
        self.bytes_total = 0
        self.last_error: str | None = None
        self.keep_garbage = keep_garbage
        self.garbage: list[tuple[int, bytes]] = []
        self._buf = bytearray()
        self._base = 0  # stream offset of self._buf[0]
        self._garbage_run = 0  # length of the current run of garbage bytes, for one message
        self._garbage_start = 0

    def _reject(self, reason: str, offset: int, what: str) -> None:
        self.errors[reason] += 1
        self.last_error = f"{self.source}@byte {offset}: {what}"

    def _garbage(self, start: int, end: int) -> None:
        """Bytes buf[start:end] belong to no frame."""
        n = end - start
        if n <= 0:
            return
        self.errors["garbage_bytes"] += n
        if self.keep_garbage:
            self.garbage.append((self._base + start, bytes(self._buf[start:end])))
        if self._garbage_run == 0:
            self._garbage_start = self._base + start
        self._garbage_run += n

    def _end_garbage_run(self) -> None:
        if self._garbage_run:
            self.last_error = (
                f"{self.source}@byte {self._garbage_start}: {self._garbage_run} byte(s) "
                "outside any RTCM3 frame skipped"
            )
            self._garbage_run = 0

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[RtcmFrame]:
        """Add bytes; return the frames completed by them, in stream order."""
        self.bytes_total += len(chunk)
        self._buf += chunk
        return self._scan(final=False)

    def _scan(self, final: bool) -> list[RtcmFrame]:
        buf = self._buf
        out: list[RtcmFrame] = []
        pos = 0
        n = len(buf)
        while pos < n:
            start = buf.find(PREAMBLE, pos)
            if start < 0:
                self._garbage(pos, n)
                pos = n
                break
            if start > pos:
                self._garbage(pos, start)
            pos = start
            if n - pos < HEADER_LEN:
                break  # wait for the header
            if buf[pos + 1] & 0xFC:
                # Reserved bits set: not a frame start (or a corrupted header). Skip the 0xD3.
                self._end_garbage_run()
                self._reject(
                    "bad_length",
                    self._base + pos,
                    f"0xD3 followed by reserved bits 0x{buf[pos + 1] & 0xFC:02x} "
                    "(expected 6 zero bits before the 10-bit length); skipped 1 byte",
                )
                self._garbage(pos, pos + 1)
                pos += 1
                continue
            length = ((buf[pos + 1] & 0x03) << 8) | buf[pos + 2]
            total = HEADER_LEN + length + CRC_LEN
            if n - pos < total:
                break  # wait for the rest of the frame
            frame = bytes(buf[pos : pos + total])
            if crc24q(frame) != 0:
                # Whole frame dropped when the next one starts right after it (the length was
                # right, the payload corrupted); else resynchronise one byte on. Needs the
                # byte after the frame, so wait for it unless the stream has ended.
                if n - pos < total + 1 and not final:
                    break
                whole = n - pos == total or buf[pos + total] == PREAMBLE
                self._end_garbage_run()
                got = int.from_bytes(frame[-3:], "big")
                want = crc24q(frame[:-3])
                mt = message_type(frame[HEADER_LEN : HEADER_LEN + length])
                self._reject(
                    "bad_crc",
                    self._base + pos,
                    f"RTCM3 frame (type {mt}, {length}-byte payload) CRC 0x{got:06x}, "
                    f"computed 0x{want:06x}; dropped "
                    + ("the frame" if whole else "1 byte, resynchronising"),
                )
                if whole:
                    pos += total
                else:
                    # the 0xD3 may have been garbage and a real frame may start inside
                    # what the bad header claimed as its payload
                    self._garbage(pos, pos + 1)
                    pos += 1
                continue
            self._end_garbage_run()
            mt = message_type(frame[HEADER_LEN : HEADER_LEN + length])
            out.append(RtcmFrame(mt, frame, self._base + pos))
            self.messages[mt] += 1
            self.frames += 1
            pos += total
        if pos:
            del buf[:pos]
            self._base += pos
        return out

    def flush(self) -> list[RtcmFrame]:
        """End of stream: count what is left in the buffer as a truncated frame or garbage.

        Returns the frames that were waiting only for end-of-stream decisions (normally
        none); the framer is reset to empty.
        """
        out = self._scan(final=True)
        buf = self._buf
        if buf:
            if buf[0] == PREAMBLE:
                self._end_garbage_run()
                self._reject(
                    "truncated",
                    self._base,
                    f"stream ended inside an RTCM3 frame ({len(buf)} byte(s) of it received)",
                )
                if self.keep_garbage:
                    self.garbage.append((self._base, bytes(buf)))
            else:
                self._garbage(0, len(buf))
            self._base += len(buf)
            buf.clear()
        self._end_garbage_run()
        return out

    @property
    def pending(self) -> int:
        """Bytes buffered while waiting for the rest of a frame."""
        return len(self._buf)


def iter_frames(data: bytes, source: str = "<bytes>") -> tuple[list[RtcmFrame], RtcmFramer]:
    """Frame a whole byte string: (good frames, the framer with its error counts)."""
    f = RtcmFramer(source)
    frames = f.feed(data)
    frames += f.flush()
    return frames, f
