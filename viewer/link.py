"""The viewer's Zenoh edge: what it subscribes to, the history it asks for when it starts, and
the publisher of its run controls. Each hands raw samples to an app's `push`."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

from navtest import keys, schema

log = logging.getLogger("navtest.viewer")


class Pushes(Protocol):
    """Anything that takes raw samples (viewer.app.ViewerApp): `offer` for live ones (bounded),
    `push` for the history query's."""

    def push(self, key: str, payload: bytes, rx_ns: int | None = None) -> None: ...

    def offer(self, key: str, payload: bytes) -> bool: ...


def subscribe(app: Pushes, session: Any, trial: str) -> list[Any]:
    """Subscribe the app to everything it shows of a trial (not the corrections: bulky and
    not drawn). Returns the subscribers (keep them alive)."""
    subs = []
    for key in (
        keys.rover_fix(trial),
        keys.rover_status(trial),
        keys.base_status(trial),
        keys.eval_live(trial),
        keys.eval_final(trial),
        keys.evaluator_status(trial),
    ):
        subs.append(
            session.declare_subscriber(
                key, lambda s: app.offer(str(s.key_expr), s.payload.to_bytes())
            )
        )
    return subs


def query_history(app: Pushes, session: Any, trial: str, timeout_s: float = 3.0) -> int:
    """Ask the evaluator's queryable for every finished run's report and the live metrics
    (a viewer started late still lists earlier runs). Returns how many replies arrived."""
    n = 0
    for key in (keys.eval_final_run(trial, "*", "*"), keys.eval_live(trial)):
        try:
            for reply in session.get(key, timeout=timeout_s):
                ok = getattr(reply, "ok", None)
                if ok is not None:
                    app.push(str(ok.key_expr), ok.payload.to_bytes())
                    n += 1
        except Exception as e:  # no evaluator yet is normal
            log.info("query %s: %s", key, e)
    return n


def control_sender(session: Any, trial: str, sender: str) -> Callable[[str, str], None]:
    """A function that publishes a Control message (start/stop) for a rover."""

    def send(rover: str, action: str) -> None:
        msg = schema.Control(rover=rover, action=action, t_pub_ns=time.time_ns(), sender=sender)
        session.put(keys.control(trial, rover), msg.encode())

    return send
