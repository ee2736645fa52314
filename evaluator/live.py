"""The live evaluator service: one wildcard subscription to every rover's fixes, one to the
run controls, a queryable for everything it publishes, publishers, a status, and the loop.

Rooms (each without the network but this one):
- evaluator.ordering: the order of one rover's fixes (duplicates, reorder window, gaps, late
  fixes, GNSS-time bounds);
- evaluator.schedule: when each rover's live metrics are due;
- evaluator.live_rover: one rover's state (its fixes' order, runs, controls, backfill);
- evaluator.live_core: decoding, routing, feeding the engine, live metrics, finals, status;
- evaluator.backfill: journal requests for seq gaps and revisions of finals.

Threading: one main loop owns all state. It polls the fix and control FifoChannels, takes what
arrived, steps every 10 ms (held fixes, controls, backfill, the 2 Hz floor) and publishes the
live metrics that fell due. The queryable's callback only reads the dict of ready-encoded
payloads (`_cache`), so it never touches the state. Report files are written by a child
process (evaluator.report_writer), so figures never hold the interpreter lock against the loop.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from evaluator.backfill import zenoh_get
from evaluator.live_core import (
    ARRIVAL_COUNTERS,
    MAX_AHEAD_S,
    MAX_BEHIND_S,
    MAX_PAYLOAD_BYTES,
    MAX_UNKNOWN_ROVERS,
    EvaluatorConfig,
    LiveCore,
    _jsonable,
)
from evaluator.live_rover import RoverLive
from evaluator.schedule import PUBLISH_SLICE
from navtest import keys
from navtest.zconf import open_session, publisher_fix, publisher_lossy

__all__ = [
    "ARRIVAL_COUNTERS",
    "MAX_AHEAD_S",
    "MAX_BEHIND_S",
    "MAX_PAYLOAD_BYTES",
    "MAX_UNKNOWN_ROVERS",
    "EvaluatorConfig",
    "LiveEvaluator",
    "RoverLive",
    "_jsonable",
]

log = logging.getLogger("navtest.evaluator")

#: fix samples taken per pass of the main loop at most (~25 ms of reception): after a stall
#: the backlog is read before the live metrics it made due go out, so they carry the newest
PASS_SAMPLES = 2048


class LiveEvaluator(LiveCore):
    """The service (see module doc). `run()` blocks until `stop()`; tests call both."""

    def __init__(self, cfg: EvaluatorConfig) -> None:
        super().__init__(cfg)
        self.session: Any = None
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._pubs: dict[str, Any] = {}

    # ------------------------------------------------------------------ Zenoh edges
    def _pub(self, key: str, reliable: bool = False) -> Any:
        p = self._pubs.get(key)
        if p is None:
            p = (
                publisher_fix(self.session, key)
                if reliable
                else publisher_lossy(self.session, key, express=False)
            )
            self._pubs[key] = p
        return p

    def _request(
        self,
        selector: str,
        on_reply: Callable[[bytes | None, str | None], None],
        on_done: Callable[[], None],
    ) -> bool:
        """A backfill request as a Zenoh `get` (evaluator.backfill.zenoh_get)."""
        return zenoh_get(self.session, selector, on_reply, on_done, self.cfg.backfill.timeout_s)

    def _on_query(self, q: Any) -> None:
        import zenoh

        try:
            qk = zenoh.KeyExpr(str(q.key_expr))
            for k, payload in list(self._cache.items()):
                if qk.intersects(k):
                    q.reply(k, payload, encoding=zenoh.Encoding("application/msgpack"))
        except Exception as e:  # never let a query kill the Zenoh thread
            log.warning("query %s failed: %s", q.key_expr, e)

    # ------------------------------------------------------------------ main
    def stop(self) -> None:
        """Ask the main loop to finish (open runs end and are reported)."""
        self._stop.set()

    def run(self) -> int:
        """Run until stop(); returns an exit code."""
        import zenoh

        if self._reports is not None:
            self._reports.start()
        self.session = open_session(self.cfg.zenoh)
        try:
            # Zenoh caches a sample's route on its key's resource, which only a declared key
            # has: the trial's fix keys declared here halve Zenoh's receive CPU per fix
            known = [
                self.session.declare_keyexpr(keys.rover_fix(self.name, r)) for r in self.rovers
            ]
            sub = self.session.declare_subscriber(self.fix_key, zenoh.handlers.FifoChannel(1 << 16))
            csub = self.session.declare_subscriber(
                self.control_key, zenoh.handlers.FifoChannel(1024)
            )
            qbl = self.session.declare_queryable(keys.eval_all(self.name), self._on_query)
            qst = self.session.declare_queryable(
                keys.evaluator_status(self.name, self.cfg.evaluator_id), self._on_query
            )
            log.info(
                "evaluator %s: trial %s, fixes on %s, controls on %s, queryable %s, runs %s",
                self.cfg.evaluator_id, self.name, self.fix_key, self.control_key,
                keys.eval_all(self.name), self.trial.runs.mode,
            )  # fmt: skip
            self.ready.set()
            self._loop(sub, csub)
            self._shutdown()
            time.sleep(0.2)  # let the last finals leave before the session closes
            for x in (sub, csub, qbl, qst):
                with contextlib.suppress(Exception):
                    x.undeclare()
            for k in known:
                with contextlib.suppress(Exception):
                    self.session.undeclare(k)
        finally:
            with contextlib.suppress(Exception):
                self.session.close()
            if self._reports is not None:
                self._reports.close()
        return 0

    def _loop(self, sub: Any, csub: Any) -> None:
        next_status = time.monotonic()
        next_step = 0.0
        while not self._stop.is_set():
            now = t_pass = time.monotonic()
            n = 0
            # a pass takes what has arrived (at most PASS_SAMPLES), then publishes the live
            # metrics that fell due in it, at most PUBLISH_SLICE before reading again
            while n < PASS_SAMPLES:
                s = sub.try_recv()
                if s is None:
                    break
                try:
                    self.on_fix_sample(str(s.key_expr), s.payload.to_bytes(), now)
                except Exception as e:  # a bug on one sample must not stop the service
                    self._reject("internal_error", f"{s.key_expr}: {type(e).__name__}: {e}")
                n += 1
            if n:
                self._lag_max_ns = max(self._lag_max_ns, time.time_ns() - self._last_tpub_ns)
            while (c := csub.try_recv()) is not None:
                try:
                    self.on_control_sample(str(c.key_expr), c.payload.to_bytes(), now)
                except Exception as e:
                    self._reject("internal_error", f"{c.key_expr}: {type(e).__name__}: {e}")
            now = time.monotonic()
            backlog = False  # live metrics left due by a full slice: no sleep this pass
            if now >= next_step:
                try:
                    self.step(now, limit=PUBLISH_SLICE)
                except Exception as e:
                    self._reject("internal_error", f"step: {type(e).__name__}: {e}")
                next_step = now + 0.01
            if self.schedule.ready(now):
                # live metrics that fell due leave within milliseconds, not at the next step;
                # a backlog (after a stall) goes out in slices with reception in between
                try:
                    backlog = self.publish_due(now, limit=PUBLISH_SLICE) == PUBLISH_SLICE
                except Exception as e:
                    self._reject("internal_error", f"live: {type(e).__name__}: {e}")
            self._passes += 1
            self._pass_max_s = max(self._pass_max_s, time.monotonic() - t_pass)
            if now >= next_status:
                self._publish_status()
                self._save_state()
                next_status = now + self.cfg.status_period_s
            if backlog and self.schedule.due:
                continue  # (a backlog drains without pauses, whatever the fixes do)
            if n == 0:
                time.sleep(0.002)
            elif n < 64:
                # a trickle: let ~1 ms of fixes gather so each pass takes them in a batch
                # (polling one sample at a time costs more CPU than the fixes themselves)
                time.sleep(0.001)
