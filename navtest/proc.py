"""Process plumbing shared by every long-running subcommand."""

from __future__ import annotations

import logging
import signal
import threading
from typing import Any

log = logging.getLogger(__name__)


def stop_event() -> threading.Event:
    """An Event that SIGINT or SIGTERM sets (clean shutdown, exit 0). Call from the main thread."""
    ev = threading.Event()

    def handler(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        ev.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return ev
