"""The state of a process's Zenoh links, for the status messages of the base and the rovers.

Zenoh re-establishes a session's links by itself (a client to its router, a peer to its
`connect` endpoints), re-declaring publishers, subscribers and queryables; what a process
publishes while it has no link goes nowhere (the rover's journal keeps its fixes for the
backfill). `LinkWatch` follows the session's link events and says whether the process is
linked to anyone, how often it lost every link and got one back, and what it lost last.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

log = logging.getLogger("navtest.zlink")


class LinkWatch:
    """Zenoh link state of one session: `state` is "connected" while at least one link (to a
    router or a peer) is up, "disconnected" before the first and after the last went down;
    `reconnects` counts the returns from "disconnected" after a first link; `last_error`
    names the last link lost ("" until then); `down_since_s` (monotonic) while disconnected."""

    def __init__(self, session: Any) -> None:
        self._mx = threading.Lock()
        self._links: set[tuple[str, str, str]] = set()
        self._ever_up = False
        self.reconnects = 0
        self.last_error = ""
        self.down_since_s: float | None = time.monotonic()
        self._listener: Any = session.info.declare_link_events_listener(self._on, history=True)

    @property
    def state(self) -> str:
        """connected | disconnected."""
        with self._mx:
            return "connected" if self._links else "disconnected"

    def _on(self, ev: Any) -> None:
        import zenoh

        link = ev.link
        ident = (str(link.zid), str(link.src), str(link.dst))
        up = ev.kind == zenoh.SampleKind.PUT
        with self._mx:
            was_up = bool(self._links)
            if up:
                self._links.add(ident)
            else:
                self._links.discard(ident)
            now_up = bool(self._links)
            if now_up and not was_up:
                if self._ever_up:
                    self.reconnects += 1
                    away = time.monotonic() - (self.down_since_s or time.monotonic())
                    log.info("Zenoh link back to %s after %.1f s", link.dst, away)
                self._ever_up = True
                self.down_since_s = None
            elif was_up and not now_up:
                self.last_error = f"Zenoh link to {link.dst} lost (zid {link.zid})"
                self.down_since_s = time.monotonic()
                log.warning(
                    "%s: what is published reaches no one until it is back", self.last_error
                )

    def close(self) -> None:
        """Stop following the link events."""
        try:
            self._listener.undeclare()
        except Exception as e:  # a closed session: nothing left to follow
            log.debug("link listener undeclare: %s", e)
