"""CorrectionHub: several rovers of one process (`navtest rover --also`) share one
corrections subscriber; each sample is decoded once and written to every rover's receiver
that takes its base, byte-exact; bad samples are rejected (counted by each rover) and the
hub goes on."""

from __future__ import annotations

import time
from collections import Counter
from typing import Any

from base_station.rtcmgen import msg_1005
from navtest import keys, schema
from rover_agent.agent import CorrectionHub, RoverAgent


class _Receiver:
    """Stands in for a receiver: records what the agent writes to it."""

    kind = "serial"
    state = "connected"
    eof = False

    def __init__(self, name: str) -> None:
        self.name = name
        self.written: list[bytes] = []
        self.errors: Counter[str] = Counter()

    def write(self, data: bytes) -> int:
        self.written.append(data)
        return len(data)


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key

        class _P:
            def to_bytes(_self) -> bytes:
                return payload

        self.payload = _P()


class _Session:
    """Records subscriber declarations so the test can call their callbacks."""

    def __init__(self) -> None:
        self.subs: list[tuple[str, Any]] = []

    def declare_subscriber(self, key: str, cb: Any) -> Any:
        self.subs.append((key, cb))

        class _Sub:
            def undeclare(_self) -> None:
                self.subs = [s for s in self.subs if s[1] is not cb]

        return _Sub()

    def declare_publisher(self, key: str, **_kw: Any) -> Any:
        class _Pub:
            def put(_self, payload: bytes) -> None:
                pass

        return _Pub()


def _frame() -> bytes:
    return msg_1005(7, (-2_600_000.0, 4_500_000.0, 4_200_000.0))


def _corr(base: str, frames: list[bytes]) -> bytes:
    return schema.RtcmCorrection(
        base=base, seq=1, t_pub_ns=time.time_ns(), frames=frames, msg_types=[1005] * len(frames)
    ).encode()


def _agents(session: _Session, base: str | None) -> list[RoverAgent]:
    return [
        RoverAgent(session, "t1", rid, _Receiver(f"rx-{rid}"), base=base)  # type: ignore[arg-type]
        for rid in ("r1", "r2", "r3")
    ]


def test_one_subscriber_feeds_every_rover_byte_exact() -> None:
    s = _Session()
    agents = _agents(s, None)
    hub = CorrectionHub(s, agents)
    hub.start()
    assert [k for k, _ in s.subs] == [keys.base_rtcm("t1", "*")]
    fr = _frame()
    key = keys.base_rtcm("t1", "b1")
    s.subs[0][1](_Sample(key, _corr("b1", [fr, fr])))
    for a in agents:
        assert a.source.written == [fr + fr]  # type: ignore[attr-defined]
        assert a.corrections_in == 1 and a.active_base == "b1"
    # the rovers' own start() declares no second subscriber
    for a in agents:
        a.session = s
        a.start()
    assert len(s.subs) == 1
    hub.close()
    assert s.subs == []


def test_base_filter_key_and_bad_samples_are_rejected_per_rover() -> None:
    s = _Session()
    agents = _agents(s, "b2")
    hub = CorrectionHub(s, agents)
    hub.start()
    assert [k for k, _ in s.subs] == [keys.base_rtcm("t1", "b2")]
    cb = s.subs[0][1]
    key = keys.base_rtcm("t1", "b2")
    cb(_Sample(key, b"\xc1 not msgpack"))
    cb(_Sample(key, schema.Control(rover="r1", action="start", t_pub_ns=1).encode()))
    truncated = _frame()[:-1]
    cb(_Sample(key, _corr("b2", [truncated])))
    # a correction of another base on a shared key is not for these rovers
    cb(_Sample(key, _corr("b9", [_frame()])))
    cb(_Sample(key, _corr("b2", [_frame()])))  # the good one still goes through
    for a in agents:
        assert a.rejects["not_msgpack"] == 1
        assert a.rejects["wrong_type"] == 1
        assert a.rejects["bad_frame"] == 1
        assert a.source.written == [_frame()]  # type: ignore[attr-defined]
        assert a.corrections_in == 1
