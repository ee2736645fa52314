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
from collections.abc import Callable
from typing import Any

from navtest.zconf import ZenohOptions, open_session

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


class SessionOpener:
    """Opens a Zenoh session on a thread, so that a process can work before its router is up:
    a client's open waits for the router, and a rover must go on reading its receiver and
    journaling its fixes meanwhile. `on_open(session, links)` runs on that thread once the
    session is open; a failure to open (or in `on_open`) is kept in `error` and sets `stop`."""

    def __init__(
        self,
        opts: ZenohOptions,
        on_open: Callable[[Any, LinkWatch], None],
        stop: threading.Event,
    ) -> None:
        self.opts = opts
        self.on_open = on_open
        self.stop = stop
        self.session: Any = None
        self.links: LinkWatch | None = None
        self.error: Exception | None = None
        self._mx = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._open, name="zenoh-open", daemon=True)

    def start(self) -> SessionOpener:
        """Start opening; returns self."""
        self._thread.start()
        return self

    def _open(self) -> None:
        t0 = time.monotonic()
        try:
            session = open_session(self.opts)
        except Exception as e:
            self.error = e
            self.stop.set()
            return
        with self._mx:
            if self._closed:  # stopped while waiting for the router
                session.close()
                return
            self.session = session
            self.links = LinkWatch(session)
        if time.monotonic() - t0 > 1.0:
            log.info("Zenoh session open after %.1f s", time.monotonic() - t0)
        try:
            self.on_open(session, self.links)
        except Exception as e:
            log.error("cannot declare on the Zenoh session: %s", e)
            self.error = e
            self.stop.set()

    def wait(self, timeout_s: float) -> bool:
        """True once the session is open (False after `timeout_s`, or when opening failed)."""
        self._thread.join(timeout_s)
        return self.session is not None

    def close(self) -> None:
        """Close the session (if it opened; one still opening is closed when it does)."""
        with self._mx:
            self._closed = True
            session, links = self.session, self.links
        if links is not None:
            links.close()
        if session is not None:
            session.close()
