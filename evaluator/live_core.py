"""The live evaluator without its network: wire payloads in, publications out.

`LiveCore` takes fix and control payloads as the service reads them (`on_fix_sample`,
`on_control_sample`), keeps each rover's state (evaluator.live_rover: the order of its fixes,
its runs, its controls), and on `step` and `publish_due` releases held fixes, applies
controls, feeds the engine and builds live metrics, finals and the status. It publishes
through `_pub(key, reliable)`, which the Zenoh service (evaluator.live) implements; tests and
benchmarks drive a LiveCore's subclass by hand with `_pub` replaced.

Bad input is counted by reason (`rejects`), never raised: a payload too large, a rover id
that cannot name a key, a payload `navtest.schema` refuses (its SchemaError's reason), a fix
on another rover's key, a GNSS time out of bounds (evaluator.ordering), rovers the trial does
not list beyond a cap, controls beyond a rate. A failure of one rover's computation (its live
metrics, its final, its shutdown) is counted in `errors` and logged with the rover and run;
the other rovers go on.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from evaluator import live_engine
from evaluator.backfill import BACKFILL_COUNTERS, BackfillConfig, BackfillManager
from evaluator.live_rover import ACCEPTED, RATE_LIMITED, RoverLive
from evaluator.live_runs import Located, RunSlice, run_item
from evaluator.live_state import RoverState, StateFile, resume, rover_state
from evaluator.ordering import TIME_FUTURE, TIME_PAST, fix_columns
from evaluator.paths import match_many, path_model
from evaluator.report_writer import ReportWriter
from evaluator.schedule import LiveSchedule
from navtest import keys, schema
from navtest.errors import NavtestError, SchemaError
from navtest.ratelog import RateLog, TokenBucket
from navtest.trial import ID_RE, Trial
from navtest.zconf import ZenohOptions

log = logging.getLogger("navtest.evaluator")

#: per-rover arrival counters reported in a live final report's "live" section
ARRIVAL_COUNTERS = (
    "received", "duplicates", "reordered", "late", "late_outside_run", "control_repeats",
    "seq_restarts", TIME_FUTURE, TIME_PAST, "controls_rate_limited", *BACKFILL_COUNTERS,
)  # fmt: skip

#: defaults of the bounds on what the network may send (EvaluatorConfig): without the
#: router's access control any peer may publish on any key, so nothing a message says may
#: grow the state or the work without limit. One day either way of GNSS time: a week-number
#: rollover or a bad first fix is off by years, an unsynchronised clock by minutes
MAX_AHEAD_S = 86_400.0
MAX_BEHIND_S = 86_400.0
MAX_UNKNOWN_ROVERS = 256
#: a fix is ~200 bytes, a backfill FixBatch of 500 fixes ~80 KB
MAX_PAYLOAD_BYTES = 1 << 20
#: controls handled per second (all rovers) and in a burst; per rover a tenth of each
CONTROL_RATE_HZ = 50.0
CONTROL_BURST = 200


@dataclass
class EvaluatorConfig:
    """Options of the live evaluator."""

    trial: Trial
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    evaluator_id: str = "eval1"
    #: rover id chunk (zenoh key-expression syntax: `*`, `a$*`) or a whole key expression
    rovers: str = "*"
    out_dir: Path | None = None
    live_hz: float = 2.5
    reorder_s: float = 1.0
    #: how long a control waits for the rover's fixes to pass its time
    grace_s: float = 2.0
    #: evaluate rovers the trial does not list (against no path) instead of only listing them
    evaluate_unknown: bool = True
    status_period_s: float = 1.0
    #: per-fix errors in LiveMetrics (recent_seq / recent_error_m) for viewers
    recent_errors: bool = True
    #: journal backfill of seq gaps and revisions of finals by late fixes (evaluator.backfill)
    backfill: BackfillConfig = field(default_factory=BackfillConfig)
    #: a fix whose GNSS time is more than this ahead of the evaluator's clock is rejected
    #: (`time_future`), one more than `max_behind_s` older than the rover's newest released
    #: fix too (`time_past`); s
    max_ahead_s: float = MAX_AHEAD_S
    max_behind_s: float = MAX_BEHIND_S
    #: rovers the trial does not list tracked at most; fixes and controls of more are
    #: rejected (`unknown_rover_cap`)
    max_unknown_rovers: int = MAX_UNKNOWN_ROVERS
    #: a fix or control payload larger than this (bytes) is rejected before it is decoded
    #: (`payload_too_large`)
    max_payload_bytes: int = MAX_PAYLOAD_BYTES
    #: controls handled per second on average and in a burst (all rovers, the burst at least
    #: two per trial rover; each rover a tenth of both, at least 2/s and 10); more are
    #: rejected (`control_rate`) before decoding
    control_rate_hz: float = CONTROL_RATE_HZ
    control_burst: int = CONTROL_BURST
    #: where the open runs are kept to resume them after a crash (evaluator.live_state);
    #: None: not kept
    state_path: Path | None = None


def key_intersects(key_expr: str, key: str) -> bool:
    """Whether Zenoh key expression `key_expr` matches `key` (False for an invalid one)."""
    import zenoh

    try:
        return bool(zenoh.KeyExpr(key_expr).intersects(key))
    except Exception:
        return False


class LiveCore:
    """The evaluator's state and work (see module doc). Times `now`: monotonic s."""

    def __init__(self, cfg: EvaluatorConfig) -> None:
        self.cfg = cfg
        self.trial = cfg.trial
        self.name = cfg.trial.name
        self.rovers: dict[str, RoverLive] = {}
        self.rejects: Counter[str] = Counter()
        self._reject_log = RateLog(log, 5.0)
        #: failures of one rover's or run's computation (final, live, shutdown) by where,
        #: isolated so the other rovers go on (EvaluatorStatus.errors)
        self.errors: Counter[str] = Counter()
        self._error_log = RateLog(log, 5.0)
        self._unknown_log = RateLog(log, 5.0)
        self._control_log = RateLog(log, 1.0)
        self._unknown_n = 0
        # (a burst holds a start or stop of every rover of the trial at once, and a repeat)
        self._controls = TokenBucket(
            cfg.control_rate_hz, max(cfg.control_burst, 2 * len(cfg.trial.rovers))
        )
        self.fixes_total = 0
        #: ready-encoded payloads by key: what the queryable answers
        self._cache: dict[str, bytes] = {}
        self._live_keys: dict[str, str] = {}
        #: report files of finished runs (a child process; evaluator.report_writer)
        self._reports = ReportWriter(cfg.out_dir, cfg.trial) if cfg.out_dir is not None else None
        self._rate_n = 0
        self._rate_t = time.monotonic()
        #: the main loop's figures since the last status (EvaluatorStatus.loop)
        self._last_tpub_ns = 0  # t_pub_ns of the latest fix read
        self._passes = 0
        self._pass_max_s = 0.0
        self._lag_max_ns = 0
        self.fixes_per_s = 0.0
        self.on_final: Callable[[dict[str, Any]], None] | None = None
        self._packb = msgpack.Packer(use_bin_type=True, default=_np_default).pack
        #: fix key -> its valid rover id (parsing and checking the key once per rover)
        self._key_ids: dict[str, str] = {}
        self.schedule: LiveSchedule[RoverLive] = LiveSchedule(cfg.live_hz)
        #: rovers with fixes held in their reorder buffer or controls waiting (the step
        #: looks at these, not at every rover)
        self._held: dict[str, RoverLive] = {}
        self._backfill = BackfillManager(self, cfg.backfill, self.name, self._request)
        if cfg.rovers and "/" in cfg.rovers:
            self.fix_key = cfg.rovers
            self.control_key = keys.control_all(self.name)
        else:
            chunk = cfg.rovers or "*"
            self.fix_key = f"{keys.trial_root(self.name)}/rover/{chunk}/fix"
            self.control_key = f"{keys.trial_root(self.name)}/control/{chunk}"
        self._frame = self.trial.frame()
        self._models = {s.id: path_model(s.path) for s in self.trial.rovers if s.path is not None}
        for spec in self.trial.rovers:
            if self._mine(spec.id):
                self._rover(spec.id)
        self._state: StateFile | None = None
        #: (run, seq of its first fix) of each rover's open run, for the state file
        self._first_seq: dict[str, tuple[int, int]] = {}
        if cfg.state_path is not None:
            self._state = StateFile(cfg.state_path, self.name, cfg.evaluator_id)
            self._resume(self._state.load())

    # ------------------------------------------------------------------ crash state
    def _resume(self, states: dict[str, RoverState]) -> None:
        """Open runs of an evaluator that did not stop cleanly (evaluator.live_state)."""
        for rid, st in states.items():
            r = self._rover(rid) if self._mine(rid) else None
            if r is None:
                continue
            resume(r, st)
            if st.open is not None:
                log.info(
                    "%s: run %d resumed (started by %s at GNSS %d ns); its fixes since then (from "
                    "seq %d, or of a restart) are asked of the rover's journal by time",
                    rid, st.open.run, st.open.started_by, st.open.t_start_ns, st.open.first_seq,
                )  # fmt: skip

    def _save_state(self) -> None:
        """Rewrite the state file if the runs changed (once a second from the loop)."""
        if self._state is None:
            return
        states: dict[str, RoverState] = {}
        for rid, r in self.rovers.items():
            st = rover_state(r, self._first_seq.get(rid))
            if st is None:
                continue
            if st.open is not None:
                self._first_seq[rid] = (st.open.run, st.open.first_seq)
            states[rid] = st
        try:
            self._state.save(states)
        except OSError as e:
            self._failed("state", "*", None, e)

    # ------------------------------------------------------------------ outputs
    def _pub(self, key: str, reliable: bool = False) -> Any:
        """The publisher of a key (`.put(payload)`); the service's are Zenoh publishers."""
        raise NotImplementedError("LiveCore publishes through a subclass's _pub")

    def _request(
        self,
        selector: str,
        on_reply: Callable[[bytes | None, str | None], None],
        on_done: Callable[[], None],
    ) -> bool:
        """Send a backfill request (evaluator.backfill.Requester); without a network: no."""
        return False

    def _put(self, key: str, payload: bytes, reliable: bool = False) -> None:
        try:
            self._pub(key, reliable).put(payload)
        except Exception as e:  # a closing session must not kill the loop
            log.debug("publish on %s failed: %s", key, e)

    # ------------------------------------------------------------------ helpers
    def _mine(self, rover_id: str) -> bool:
        return key_intersects(self.fix_key, keys.rover_fix(self.name, rover_id))

    def _rover(self, rover_id: str) -> RoverLive | None:
        r = self.rovers.get(rover_id)
        if r is not None:
            return r
        spec = self.trial.rover(rover_id)
        if spec is None:
            # ids come from the network: each costs tens of KB of state, so only so many
            if self._unknown_n >= self.cfg.max_unknown_rovers:
                return None
            self._unknown_n += 1
        evaluate = spec is not None or self.cfg.evaluate_unknown
        r = RoverLive(
            rover_id, spec, self.trial, evaluate, reorder_s=self.cfg.reorder_s,
            max_ahead_ns=round(self.cfg.max_ahead_s * 1e9),
            max_behind_ns=round(self.cfg.max_behind_s * 1e9),
        )  # fmt: skip
        self._backfill.adopt(r.backfill)
        self.rovers[rover_id] = r
        self.schedule.add(r, rover_id)
        if spec is None:
            self._unknown_log.hit(
                "unknown_rover", logging.WARNING, "rover %r is not in trial %s: %s (%d of %d)",
                rover_id, self.trial.source,
                "evaluated against no path" if evaluate else "listed only",
                self._unknown_n, self.cfg.max_unknown_rovers,
            )  # fmt: skip
        return r

    def _capped(self, key: str, rover_id: str) -> None:
        self._reject(
            "unknown_rover_cap",
            f"{key}: rover {rover_id!r} is not in the trial and {self._unknown_n} such rovers "
            "are tracked already (--max-unknown-rovers)",
        )

    def _reject(self, reason: str, detail: str) -> None:
        """Count a refused input by reason; one log line per reason per 5 s."""
        self.rejects[reason] += 1
        self._reject_log.hit(
            reason, logging.WARNING, "rejected (%s, %d so far): %s", reason,
            self.rejects[reason], detail,
        )  # fmt: skip

    def _failed(self, where: str, rover: str, run: int | None, e: BaseException) -> None:
        """One rover's (or run's) computation raised: counted by where, logged with the
        rover and run (rate-limited, with the traceback), and the others go on."""
        self.errors[where] += 1
        self._error_log.hit(
            f"{where}:{type(e).__name__}", logging.ERROR,
            "%s failed for rover %s run %s: %s: %s", where, rover,
            "-" if run is None else run, type(e).__name__, e, exc_info=e,
        )  # fmt: skip

    # ------------------------------------------------------------------ inputs
    def on_fix_sample(self, key: str, payload: bytes, now: float) -> None:
        """Decode (navtest.schema: a Fix, or a FixBatch of journal backfill) and route one
        sample from a rover's fix key."""
        if len(payload) > self.cfg.max_payload_bytes:
            self._reject(
                "payload_too_large",
                f"{key}: payload of {len(payload)} bytes, expected at most "
                f"{self.cfg.max_payload_bytes} (--max-payload-bytes): not decoded",
            )
            return
        key_rover = self._key_ids.get(key)
        if key_rover is None:
            parts = key.split("/")
            key_rover = parts[3] if len(parts) > 4 else ""
            if not ID_RE.match(key_rover):
                # ids that cannot name a key of ours (the live/final keys are built from them)
                self._reject("bad_rover_id", f"{key}: rover id {key_rover!r} is not a valid id")
                return
            if len(self._key_ids) < 100_000:  # bounded: keys come from the network
                self._key_ids[key] = key_rover
        try:
            msg: schema.Message = schema.decode(payload)
        except SchemaError as e:
            self._reject(e.reason, f"{key}: {e}")
            return
        if isinstance(msg, schema.Fix):
            self._take_fix(key, key_rover, msg, now)
        elif isinstance(msg, schema.FixBatch):
            for i, item in enumerate(msg.fixes):
                try:
                    f = schema.from_dict(item, schema.Fix)
                except SchemaError as e:
                    self._reject(f"batch_{e.reason}", f"{key}: item {i}: {e}")
                    continue
                if not self._take_fix(key, key_rover, f, now):
                    return
        else:
            self._reject("wrong_type", f"{key}: got a {msg.TYPE!r} message, expected 'fix'")

    def backfill_reply(self, rover_id: str, payload: bytes, now: float) -> None:
        """A journal reply (evaluator.backfill.BackfillHost): as a sample on the fix key."""
        self.on_fix_sample(keys.rover_fix(self.name, rover_id), payload, now)

    def _take_fix(self, key: str, key_rover: str, f: schema.Fix, now: float) -> bool:
        """A validated fix from `key`; False when its rover cannot be tracked."""
        if f.rover != key_rover:
            self._reject(
                "rover_mismatch", f"{key}: fix of rover {f.rover!r} on the key of {key_rover!r}"
            )
            return True
        r = self._rover(f.rover)
        if r is None:
            self._capped(key, f.rover)
            return False
        self.fixes_total += 1
        self._rate_n += 1
        self._last_tpub_ns = f.t_pub_ns
        what = r.order.arrive(f, now, time.time_ns())
        if what in (TIME_FUTURE, TIME_PAST):
            # kept, it would make every later real fix late (ahead) or stretch a run over
            # years (behind)
            bound, side = (
                (self.cfg.max_ahead_s, "ahead of this evaluator's clock")
                if what == TIME_FUTURE
                else (self.cfg.max_behind_s, "behind the rover's newest fix")
            )
            last = r.order.last_t
            self._reject(
                what,
                f"rover {r.id}: fix seq {f.seq} at GNSS time {f.t_gnss_ns} ns is more than "
                f"{bound:g} s {side} (newest released {last if last >= 0 else '-'} ns): left out",
            )
            return True
        if r.order.heap:
            self._held[r.id] = r
        self.schedule.released(r, r.order.last_t, r.order.release_mono)
        return True

    def on_control_sample(self, key: str, payload: bytes, now: float) -> None:
        """A run control request (rate-limited: a flood costs a counter per control)."""
        if len(payload) > self.cfg.max_payload_bytes:
            self._reject("control_payload_too_large", f"{key}: payload of {len(payload)} bytes")
            return
        if not self._controls.take(now):
            self._reject("control_rate", f"{key}: more than {self.cfg.control_rate_hz:g}/s")
            return
        try:
            c = schema.decode(payload, schema.Control)
        except SchemaError as e:
            self._reject(f"control_{e.reason}", f"{key}: {e}")
            return
        if not key.endswith("/" + c.rover) or not ID_RE.match(c.rover):
            self._reject("control_rover_mismatch", f"{key}: control for rover {c.rover!r}")
            return
        if c.rover not in self.rovers and not self._mine(c.rover):
            return  # another evaluator's rover (see --rovers)
        r = self._rover(c.rover)
        if r is None:
            self._capped(key, c.rover)
            return
        cfg = self.cfg
        got = r.offer_control(
            c, now, max(2.0, cfg.control_rate_hz / 10), max(10.0, cfg.control_burst / 10)
        )
        if got == RATE_LIMITED:
            self._reject("control_rate", f"{key}: too many controls for rover {c.rover!r}")
        if got != ACCEPTED:
            return
        self._control_log.hit(
            f"control:{c.rover}", logging.INFO, "control %s for %s from %r", c.action, c.rover,
            c.sender or "?",
        )  # fmt: skip
        self._held[r.id] = r

    # ------------------------------------------------------------------ periodic
    def step(self, now: float, limit: int | None = None) -> None:
        """Backfill, release held fixes, apply due controls, queue the rovers quiet for the
        floor's gap, publish what is due (at most `limit` rovers; `publish_due`)."""
        self._backfill.tick(now)  # backfill replies and requests, revised finals
        for r in list(self._held.values()):
            o = r.order
            if o.heap:
                o.release(now)
            while r.controls:
                c = r.controls[0]
                if not o.control_ready(c.t_pub_ns, c.arrived, now, self.cfg.grace_s):
                    break
                r.controls.popleft()
                self._apply_control(r, c.action, c.t_pub_ns)
            if not o.heap and not r.controls:
                del self._held[r.id]
            self.schedule.released(r, o.last_t, o.release_mono)
        self.schedule.quiet(now)
        self.publish_due(now, limit)

    def _apply_control(self, r: RoverLive, action: str, t_c: int) -> None:
        """A control at its GNSS-time boundary: the released fixes before it fed first."""
        if r.tracker is None:
            return
        b = r.order.boundary(t_c)
        self._feed([(r, r.order.take_before(b))])
        for sl in r.tracker.control(action, b):
            self._finalize(r, sl)

    def publish_due(self, now: float, limit: int | None = None) -> int:
        """Feed the new fixes of the rovers whose live metrics are due and publish them (at
        most `limit` rovers, in the schedule's order; evaluator.schedule). The main loop calls
        this after every batch of samples, so live metrics leave within milliseconds of the
        fix that made them due; fixes of rovers not due wait in their order's released list
        (feeding costs per call, not per fix). Returns the rovers published."""
        due = self.schedule.take(now, limit)
        if not due:
            return 0
        self._feed([(r, r.order.take(r.control_limit_ns())) for r in due])
        # every due rover's new fixes through the engine in one pass (numpy costs per call)
        live_engine.flush_many(
            [a for r in due if r.tracker is not None and (a := r.tracker.live_accumulator)]
        )
        # payloads first, then every put back to back: a put that finds Zenoh's transmit
        # thread idle wakes it (a syscall), the ones right behind it usually do not
        out: list[tuple[str, bytes]] = []
        for r in due:
            try:
                out.append(self._live_payload(r, now))
            except Exception as e:
                self._failed("live", r.id, r.run_no, e)
        for key, payload in out:
            self._put(key, payload)
        return len(due)

    def _feed(self, batch: list[tuple[RoverLive, list[schema.Fix]]]) -> None:
        """Released fixes of several rovers into their run trackers, with one ENU conversion
        and one path match per path kind for all of them (numpy and pyproj cost per call; the
        engine takes them as they are); finished runs are finalized."""
        batch = [(r, fs) for r, fs in batch if fs]
        if not batch:
            return
        fx, tp = fix_columns([f for _r, fs in batch for f in fs])
        e, n, _u = self._frame.to_enu(fx.lat_deg, fx.lon_deg, fx.h_m)
        e, n = np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64)
        counts = [len(fs) for _r, fs in batch]
        matches = match_many([self._models.get(r.id) for r, _fs in batch], e, n, counts)
        pos = 0
        for (r, _fs), k, mt in zip(batch, counts, matches, strict=True):
            sl = slice(pos, pos + k)
            pos += k
            try:
                slices = r.feed(fx.take(sl), tp[sl], Located(e[sl], n[sl], mt))
            except Exception as err:  # one rover's failure must not cost the others theirs
                self._failed("live", r.id, r.run_no, err)
                continue
            for s in slices:
                self._finalize(r, s)

    def _live_payload(self, r: RoverLive, now: float) -> tuple[str, bytes]:
        """A rover's LiveMetrics (cached for queries) as (key, payload); the schedule learns
        it went out."""
        o = r.order
        self.schedule.published(r, now, o.last_t, o.release_mono)
        tr = r.tracker
        metrics: dict[str, Any] = {}
        if tr is not None and tr.state == "running":
            state = "running"
            try:
                metrics = tr.snapshot() or {}
            except NavtestError as e:
                metrics = {"error": str(e)}
            except Exception as e:  # this rover's bug: its live metrics say so, others go on
                self._failed("live", r.id, tr.run_no, e)
                metrics = {"error": f"{type(e).__name__}: {e}"}
        elif tr is not None and tr.last_final is not None:
            state = "finished"
            metrics = tr.last_final
        else:
            state = "idle"
        rseq, rerr = r.take_recent()
        east, north, err = r.last_enu
        last = o.last
        # schema.LiveMetrics' own map, as its `to_dict` builds it (same keys, same order: a
        # test checks), without building the dataclass first; numpy scalars are converted
        # by the packer on the way
        d: dict[str, Any] = {
            "type": schema.LiveMetrics.TYPE,
            "v": schema.LiveMetrics.VERSION,
            "rover": r.id,
            "run": 0 if tr is None else tr.run_no,
            "state": state,
            "t_pub_ns": time.time_ns(),
            "metrics": metrics,
            "last_fix_t_ns": None if last is None else last.t_gnss_ns,
            "last_seq": None if last is None else last.seq,
            "east_m": east,
            "north_m": north,
            "error_m": err,
            "recent_seq": rseq if self.cfg.recent_errors and rerr else None,
            "recent_error_m": rerr if self.cfg.recent_errors and rerr else None,
        }
        payload = self._packb(d)
        key = self._live_keys.get(r.id)
        if key is None:  # built (and validated) once per rover, not per message
            key = self._live_keys[r.id] = keys.eval_live(self.name, r.id)
        self._cache[key] = payload
        return key, payload

    # ------------------------------------------------------------------ finals
    def _finalize(self, r: RoverLive, sl: RunSlice, revision: int = 0) -> None:
        """Evaluate a finished run and publish its final (`revision` > 0: again, recomputed
        with late fixes; evaluator.backfill), cache it, write its files. A failure other
        than ours (a bug, bad numbers) costs this run's final only: counted (`errors.final`)
        and logged with the rover and run."""
        try:
            self._finalize_run(r, sl, revision)
        except Exception as e:
            self._failed("final", r.id, sl.run, e)

    def revise(self, rover_id: str, sl: RunSlice, revision: int) -> None:
        """A revised final (evaluator.backfill.BackfillHost)."""
        r = self.rovers.get(rover_id)
        if r is not None:
            self._finalize(r, sl, revision)

    def _finalize_run(self, r: RoverLive, sl: RunSlice, revision: int) -> None:
        tr = r.tracker
        if len(sl.fixes) == 0:
            log.info("%s run %d ended (%s) with no fixes: no report", r.id, sl.run, sl.ended_by)
            return
        try:
            item = run_item(sl, r.spec, self.trial)
        except NavtestError as e:
            log.warning("%s run %d: cannot evaluate: %s", r.id, sl.run, e)
            return
        # arrival counters of the rover since the evaluator started (live only), and which
        # revision of the run's final this is
        item["live"] = {k: int(r.counts.get(k, 0)) for k in ARRIVAL_COUNTERS}
        item["live"]["revision"] = revision
        item = _jsonable(item)
        # a revision of an older run does not replace the latest run's final
        latest = revision == 0 or (
            tr is not None and tr.last_final is not None and tr.last_final.get("run") == sl.run
        )
        if tr is not None and latest:
            tr.last_final = item
        fr = schema.FinalReport(
            rover=r.id, run=sl.run, t_pub_ns=time.time_ns(), report=item, revision=revision
        )
        payload = fr.encode()
        self._cache[keys.eval_final_run(self.name, r.id, sl.run)] = payload
        if latest:
            self._cache[keys.eval_final(self.name, r.id)] = payload
        self._put(keys.eval_final(self.name, r.id), payload, reliable=True)
        if not revision:
            log.info(
                "%s run %d finished (%s -> %s): %d fixes",
                r.id, sl.run, sl.started_by, sl.ended_by, len(sl.fixes),
            )  # fmt: skip
        if self._reports is not None:
            self._reports.submit(r.spec, item, sl.fixes)
        if self.on_final is not None:
            self.on_final(item)
        self._backfill.finalized(r.backfill, sl, revision)

    # ------------------------------------------------------------------ status, end
    def _publish_status(self) -> None:
        now = time.monotonic()
        dt = now - self._rate_t
        if dt > 0:
            self.fixes_per_s = self._rate_n / dt
        self._rate_n = 0
        self._rate_t = now
        st = schema.EvaluatorStatus(
            evaluator=self.cfg.evaluator_id,
            t_pub_ns=time.time_ns(),
            rovers=sorted(self.rovers),
            unknown_rovers=sorted(k for k, r in self.rovers.items() if r.spec is None),
            rejects=dict(self.rejects),
            fixes_total=self.fixes_total,
            fixes_per_s=round(self.fixes_per_s, 1),
            backfill=self._backfill.status(),
            errors=dict(self.errors),
            loop={
                "passes": self._passes,
                "pass_max_ms": round(self._pass_max_s * 1e3, 2),
                "input_lag_max_ms": round(self._lag_max_ns / 1e6, 2),
                "due_max": self.schedule.due_max,
            },
        )
        self._passes = self._lag_max_ns = self.schedule.due_max = 0
        self._pass_max_s = 0.0
        payload = st.encode()
        key = keys.evaluator_status(self.name, self.cfg.evaluator_id)
        self._cache[key] = payload
        self._put(key, payload)

    def _shutdown_rover(self, r: RoverLive) -> None:
        """End of service for one rover: held fixes and controls applied, its open run
        finished and reported, its last live metrics published."""
        r.order.release(time.monotonic() + 1e6, 0.0)  # everything held goes
        while r.controls:
            c = r.controls.popleft()
            self._apply_control(r, c.action, c.t_pub_ns)
        self._feed([(r, r.order.take())])
        if r.tracker is not None:
            for sl in r.tracker.finish():
                self._finalize(r, sl)
        self._put(*self._live_payload(r, time.monotonic()))

    def _shutdown(self) -> None:
        """End of service: every rover's open run finished and its final published (each
        rover on its own: one's failure must not cost the others their finals)."""
        # the fixes the rovers' journals are still sending (a resumed run's history, a gap)
        # belong in the finals: wait for them, bounded; then replies that came in and
        # revisions still settling go out first
        try:
            until = time.monotonic() + self.cfg.backfill.shutdown_wait_s
            while self._backfill.answering() and time.monotonic() < until:
                self.step(time.monotonic())
                time.sleep(0.02)
            self._backfill.tick(time.monotonic(), force=True)
        except Exception as e:
            self._failed("shutdown", "*", None, e)
        for r in self.rovers.values():
            try:
                self._shutdown_rover(r)
            except Exception as e:
                self._failed("shutdown", r.id, r.run_no, e)
        try:
            self._backfill.tick(time.monotonic(), force=True)  # late fixes the release let go
        except Exception as e:
            self._failed("shutdown", "*", None, e)
        self._publish_status()
        if self._state is not None:
            self._state.remove()  # every open run ended here: nothing to resume


def _np_default(x: Any) -> Any:
    """msgpack fallback for numpy values in metrics (non-finite floats become nil)."""
    if isinstance(x, np.ndarray):
        return _jsonable(x)
    if isinstance(x, np.generic):
        v = x.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    raise TypeError(f"cannot pack {type(x).__name__}")


def _jsonable(x: Any) -> Any:
    """Plain JSON/msgpack types (numpy scalars/arrays converted, NaN/inf -> None)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [_jsonable(v) for v in x.tolist()]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
