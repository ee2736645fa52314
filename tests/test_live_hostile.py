"""Hostile and broken input on Zenoh: what a peer without access control can publish to the
live evaluator, on real peers over 127.0.0.1. Each message is refused and counted with its
reason, the state stays bounded, and the good rover's final equals that of an undisturbed
run of the same fixes.

Zenoh ports 18410-18419 (this module)."""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import msgpack
from test_live import demo, sim_fixes, strip, zopts
from test_live_badfix import ROLLOVER_NS, drive, evaluator, fix_msg

from evaluator.live import EvaluatorConfig, LiveEvaluator
from navtest import keys, schema
from navtest.zconf import open_session, publisher_fix

PORT = 18411


def _fix_map(**over: Any) -> dict[str, Any]:
    d = schema.Fix(rover="r1", seq=7, t_gnss_ns=time.time_ns() - 10**11, t_pub_ns=time.time_ns(),
                   lat_deg=41.76, lon_deg=123.42, h_m=40.0, quality=4).to_dict()  # fmt: skip
    d.update(over)
    return d


def test_hostile_input_on_zenoh_is_refused_counted_and_costs_the_good_rover_nothing() -> None:
    trial = demo("whole")
    t0 = time.time_ns() - 600_000_000_000
    fx = sim_fixes(trial, "r1", t0_ns=t0, loops=2.0, speed_mps=1.5)
    n = min(len(fx), 300)
    good = [fix_msg("r1", fx, i) for i in range(n)]
    t_mid = int(fx.t_ns[150])

    # what arrives on r1's own key between its fixes, with the reason each is refused for
    hostile: list[tuple[str, bytes, str]] = [
        ("r1", b"\xc1\xff\x00 not msgpack at all", "not_msgpack"),
        ("r1", msgpack.packb([1, 2, 3]), "not_a_map"),
        ("r1", msgpack.packb({"type": "fix", "v": 1, "rover": "r1"}), "missing_field"),
        ("r1", msgpack.packb({"hello": "world"}), "unknown_type"),
        ("r1", msgpack.packb(_fix_map(v=99)), "bad_version"),
        ("r1", msgpack.packb(_fix_map(lat_deg=math.nan)), "bad_field"),
        ("r1", msgpack.packb(_fix_map(lon_deg=math.inf)), "bad_field"),
        ("r1", msgpack.packb(_fix_map(lat_deg=91.0)), "bad_field"),
        ("r1", msgpack.packb(_fix_map(t_gnss_ns=-5)), "bad_field"),
        ("r1", fix_msg("r1", fx, 150, t_gnss_ns=t_mid + ROLLOVER_NS), "time_future"),
        ("r1", fix_msg("r1", fx, 150, t_gnss_ns=t_mid - ROLLOVER_NS), "time_past"),
        # a payload of 10 MB, refused before it is decoded
        ("r1", msgpack.packb({"type": "fix", "pad": b"\0" * (10 << 20)}), "payload_too_large"),
    ]
    # rovers the trial does not list: one is tracked (--max-unknown-rovers 1), the rest not
    unknown = [
        (rid, schema.Fix(rover=rid, seq=0, t_gnss_ns=t0, t_pub_ns=t0, lat_deg=41.76, lon_deg=1.0))
        for rid in ("zz1", "zz2", "zz3")
    ]

    ev = LiveEvaluator(
        EvaluatorConfig(trial=trial, zenoh=zopts(listen=PORT), reorder_s=0.3, max_unknown_rovers=1)
    )
    finals: list[dict[str, Any]] = []
    ev.on_final = finals.append
    th = threading.Thread(target=ev.run)
    th.start()
    pub_s = None
    try:
        assert ev.ready.wait(15)
        pub_s = open_session(zopts(connect=PORT))
        pubs = {
            rid: publisher_fix(pub_s, keys.rover_fix("demo", rid))
            for rid in ("r1", "r2", "zz1", "zz2", "zz3")
        }
        # the route settles first: r1's first fix until the evaluator has it (repeats of it
        # are duplicates, the undisturbed run below gets them too)
        repeats = 0
        deadline = time.monotonic() + 15
        while ev.fixes_total < 1 and time.monotonic() < deadline:
            pubs["r1"].put(good[0])
            repeats += 1
            time.sleep(0.05)
        assert ev.fixes_total >= 1
        expected: dict[str, int] = {}
        for i in range(1, n):
            pubs["r1"].put(good[i])
            if i % 20 == 0:
                rid, payload, reason = hostile[(i // 20 - 1) % len(hostile)]
                pubs[rid].put(payload)
                expected[reason] = expected.get(reason, 0) + 1
            if i == 200:
                for rid, payload in unknown:
                    pubs[rid].put(payload.encode())
            if i % 10 == 0:
                time.sleep(0.005)
        # a flood on one key (another trial rover's): 50,000 a second at most, for 1 s at
        # most (loopback only)
        flood = msgpack.packb({"type": "fix", "v": 1, "rover": "r2", "seq": "x"})
        sent_flood = 0
        t_end = time.monotonic() + 1.0
        while sent_flood < 50_000 and time.monotonic() < t_end:
            pubs["r2"].put(flood)
            sent_flood += 1
        expected["bad_field"] = expected.get("bad_field", 0) + sent_flood
        expected["unknown_rover_cap"] = 2
        deadline = time.monotonic() + 30
        while dict(ev.rejects) != expected and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        if pub_s is not None:
            pub_s.close()
        ev.stop()
        th.join(60)
    assert not th.is_alive()
    assert dict(ev.rejects) == expected
    assert {r for _i, _p, r in hostile} <= set(expected)  # every kind was sent
    assert sent_flood >= 5_000
    st = schema.decode(ev._cache[keys.evaluator_status("demo", ev.cfg.evaluator_id)])
    assert isinstance(st, schema.EvaluatorStatus)
    assert st.rejects == expected and st.unknown_rovers == ["zz1"] and st.errors == {}
    # bounded: the trial's rovers and one unknown, nothing for the refused ones
    assert sorted(ev.rovers) == sorted([s.id for s in trial.rovers] + ["zz1"])
    assert ev.rovers["r2"].counts["received"] == 0
    r1 = ev.rovers["r1"]
    assert r1.counts["time_future"] == expected["time_future"]
    assert r1.counts["time_past"] == expected["time_past"] and r1.counts["late"] == 0

    # the undisturbed run: the same fixes of r1 (the route's repeats of the first too)
    ev0, finals0, _sent = evaluator(trial)
    drive(ev0, [(keys.rover_fix("demo", "r1"), good[0])] * repeats
          + [(keys.rover_fix("demo", "r1"), g) for g in good[1:]])  # fmt: skip
    (mine,) = [f for f in finals if f["rover"] == "r1"]
    (undisturbed,) = finals0
    assert mine["fixes"]["total"] == n
    assert strip(mine) == strip(undisturbed)
