"""The evaluator survives its own crash (issue 21): killed in the middle of a run and started
again with the same state file, it resumes the open run; the fixes it missed (before the
crash and while down) come back from the rover's journal through the backfill, and the final
equals that of an evaluator that never stopped, key for key (the arrival counters of the
"live" section aside). In-process here; tests/test_live_crash_e2e.py does it with real
processes and kill -9."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from test_backfill import LAT, T0, fix_payloads
from test_live import demo, sim_fixes, strip, unplugged_evaluator

from evaluator.backfill import BackfillConfig
from evaluator.live import EvaluatorConfig, LiveEvaluator
from evaluator.live_state import SCHEMA, StateFile, from_json
from navtest import keys, schema
from rover_agent.backfill import BackfillServer


def _evaluator(
    trial: Any, state: Path | None, srv: BackfillServer
) -> tuple[LiveEvaluator, list[dict[str, Any]]]:
    cfg = EvaluatorConfig(
        trial=trial, reorder_s=0.3, state_path=state,
        backfill=BackfillConfig(after_s=0.5, revise_window_s=60.0),
    )  # fmt: skip
    ev, finals = unplugged_evaluator(cfg)

    def requester(selector: str, on_reply: Any, on_done: Any) -> bool:
        _key, _, params = selector.partition("?")
        for b in srv.answer(params).batches:
            on_reply(b, None)
        on_done()
        return True

    ev._backfill.requester = requester
    return ev, finals


@pytest.mark.parametrize(
    ("mode", "rover_restart"),
    [("control", None), ("whole", None), ("control", 180), ("whole", 180)],
)
def test_a_restarted_evaluator_resumes_the_open_run_with_an_equal_final(
    tmp_path: Path, mode: str, rover_restart: int | None
) -> None:
    """`rover_restart`: the rover's agent restarts at that fix too, while the evaluator is
    down, counting seqs from 0 again (its first fix the evaluator then receives has seq 50,
    and seqs 0-49 are in the run twice: the history is asked for by time, not by seq)."""
    trial = demo(mode)
    fx = sim_fixes(trial, "r2", t0_ns=T0, speed_mps=1.0, noise_m=0.02).take(slice(0, 300))
    n = len(fx)
    cut = n if rover_restart is None else rover_restart
    payloads = fix_payloads(fx.take(slice(0, cut)), "r2") + fix_payloads(
        fx.take(slice(cut, n)), "r2"
    )
    t_pub = fx.t_ns + LAT
    srv = BackfillServer("demo", "r2", keep=10_000)  # the rover's journal: every fix
    for i, p in enumerate(payloads):
        srv.keep(i if i < cut else i - cut, int(fx.t_ns[i]), p)
    start = schema.Control(rover="r2", action="start", t_pub_ns=int(t_pub[10]) + 1, sender="t")
    stop = schema.Control(rover="r2", action="stop", t_pub_ns=int(t_pub[280]) + 1, sender="t")
    fix_key, ckey = keys.rover_fix("demo", "r2"), keys.control("demo", "r2")
    state = tmp_path / "eval.state"

    def drive(ev: LiveEvaluator, seqs: range, t_from: float) -> float:
        """Fixes `seqs` as they come (their publish times), controls among them, a step
        every 10 ms; returns the evaluator time reached."""
        now = t_from
        for i in seqs:
            arr = 1000.0 + (int(t_pub[i]) - T0) / 1e9
            while now < arr:
                ev.step(now)
                now += 0.01
            ev.on_fix_sample(fix_key, payloads[i], arr)
            if mode == "control" and i in (10, 280):
                ev.on_control_sample(ckey, (start if i == 10 else stop).encode(), arr)
        return now

    # the evaluator that never stops
    ev0, finals0 = _evaluator(trial, None, srv)
    drive(ev0, range(n), 1000.0)
    ev0._shutdown()
    # the one that crashes after fix 150 (its state written once a second, as the loop does),
    # is down for fixes 151-229, and starts again with the same state file
    ev1, finals1 = _evaluator(trial, state, srv)
    now = drive(ev1, range(0, 151), 1000.0)
    ev1._save_state()
    d = json.loads(state.read_text())
    assert d["schema"] == SCHEMA and d["trial"] == "demo"
    assert d["rovers"]["r2"]["open"]["run"] == 1
    assert d["rovers"]["r2"]["open"]["first_seq"] == (11 if mode == "control" else 0)
    assert finals1 == []
    del ev1
    ev2, finals2 = _evaluator(trial, state, srv)
    tr = ev2.rovers["r2"].tracker
    assert tr is not None and tr.state == "running" and tr.run_no == 1
    now = drive(ev2, range(230, n), now + 5.0)
    for _ in range(300):  # 3 s more: the backfill's request and its replies
        ev2.step(now)
        now += 0.01
    ev2._shutdown()
    assert not state.exists()  # a clean end: nothing to resume
    assert len(finals0) == len(finals2) == 1 and finals1 == []
    assert finals2[0]["live"]["backfill_fixes"] > 0
    assert strip(finals2[0]) == strip(finals0[0])
    assert finals0[0]["fixes"]["total"] == (270 if mode == "control" else n)


def test_a_state_file_of_another_trial_or_broken_is_ignored(tmp_path: Path) -> None:
    trial = demo("control")
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"schema": SCHEMA, "trial": "other", "rovers": {}}))
    assert StateFile(p, "demo", "e").load() == {}
    p.write_text("{ not json")
    assert StateFile(p, "demo", "e").load() == {}
    with pytest.raises(ValueError, match="rover 'r1'"):
        from_json({"schema": SCHEMA, "trial": "demo", "rovers": {"r1": {"open": None}}}, "demo")
    with pytest.raises(ValueError, match="not a valid id"):
        from_json({"schema": SCHEMA, "trial": "demo", "rovers": {"a/b": {}}}, "demo")
    ev, _finals = unplugged_evaluator(EvaluatorConfig(trial=trial, state_path=p))
    assert all(r.tracker is None or r.tracker.state == "idle" for r in ev.rovers.values())
