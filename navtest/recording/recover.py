"""Recovering a recording cut short (a crash, `kill -9`, a full disk): every message of every
readable chunk is rewritten into a valid, indexed MCAP file (summary, statistics, chunk and
message indexes), with its schema and channel as recorded and its payload bytes unchanged.
What could not be read (the chunk in progress at the crash, a corrupt chunk, a short record)
is counted, not guessed at.
"""

from __future__ import annotations

import contextlib
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from navtest.errors import NavtestError
from navtest.recording.convention import DEFAULT_CHUNK_SIZE, LIBRARY, PROFILE
from navtest.recording.reader import McapReader, ReadLog

#: the reader keeps times as int64; MCAP's are unsigned 64-bit
_U64 = (1 << 64) - 1


@dataclass
class RecoverResult:
    """What `recover` kept and dropped."""

    source: Path
    output: Path
    #: messages, chunks and channels written to `output`
    messages: int = 0
    chunks: int = 0
    channels: int = 0
    #: what was left out, by reason (truncated, bad_chunk, bad_crc, bad_record, ...)
    dropped: Counter[str] = field(default_factory=Counter)
    #: bytes after the last complete record of the source (the part cut by the crash)
    tail_bytes: int = 0
    #: a few of the problems, with their byte offsets
    examples: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line: what was kept and what was dropped."""
        drops = ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())) or "nothing"
        return (
            f"{self.source} -> {self.output}: kept {self.messages} messages "
            f"({self.chunks} chunks read, {self.channels} channels); dropped: {drops}; "
            f"{self.tail_bytes} bytes after the last complete record"
        )


def default_output(path: Path) -> Path:
    """`<stem>.recovered.mcap` beside the source."""
    return path.with_name(f"{path.stem}.recovered.mcap")


def recover(
    path: str | Path, output: str | Path | None = None, *, chunk_size: int = DEFAULT_CHUNK_SIZE
) -> RecoverResult:
    """Rewrite the readable part of the MCAP file `path` as a valid, indexed MCAP file
    (`output`, default `<stem>.recovered.mcap`; written beside it and renamed when complete).

    Returns a RecoverResult (messages kept, what was dropped by reason). Raises NavtestError
    when the file cannot be read or is not MCAP, or when the output cannot be written."""
    from mcap.writer import CompressionType, Writer

    src = Path(path)
    out = Path(output) if output is not None else default_output(src)
    if out.resolve() == src.resolve():
        raise NavtestError(f"{src}: the output must be another file than the recording")
    log = ReadLog()
    reader = McapReader(src, log)
    res = RecoverResult(src, out)
    tmp = out.with_name(f".{out.name}.part")
    try:
        f = open(tmp, "wb")  # noqa: SIM115 (closed below)
    except OSError as e:
        raise NavtestError(f"{out}: cannot write: {e.strerror or e}") from e
    try:
        with f:
            w: Any = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            started = False
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for m in reader.regions():
                if not started:
                    w.start(
                        profile=reader.profile if reader.profile is not None else PROFILE,
                        library=reader.library if reader.library is not None else LIBRARY,
                    )
                    started = True
                for i, cid in enumerate(m.channel.tolist()):
                    new = channel_ids.get(cid)
                    if new is None:
                        ch = reader.channels.get(cid)
                        if ch is None:
                            log.error("unknown_channel", f"{src}@byte {m.offset}: channel {cid}")
                            continue
                        sid = 0
                        sch = reader.schemas.get(ch.schema_id)
                        if sch is not None:
                            sid = schema_ids.get(sch.id, 0)
                            if not sid:
                                sid = w.register_schema(sch.name, sch.encoding, sch.data)
                                schema_ids[sch.id] = sid
                        new = w.register_channel(ch.topic, ch.encoding, sid, ch.metadata)
                        channel_ids[cid] = new
                    a, b = int(m.start[i]), int(m.end[i])
                    w.add_message(
                        channel_id=new,
                        log_time=int(m.log_time_ns[i]) & _U64,
                        data=m.data[a:b],
                        publish_time=int(m.publish_time_ns[i]) & _U64,
                        sequence=int(m.sequence[i]),
                    )
                    res.messages += 1
            if not started:
                w.start(profile=PROFILE, library=LIBRARY)
            w.finish()
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    res.chunks = log.chunks
    res.channels = len(channel_ids)
    res.dropped = log.errors
    res.examples = log.error_examples
    res.tail_bytes = max(src.stat().st_size - reader.good_end, 0)
    return res
