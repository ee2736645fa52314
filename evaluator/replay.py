"""`navtest replay`: republish a recording onto Zenoh at its recorded pace (or faster).

Messages go out in log-time order (receipt order at the recorder) with their exact payload
bytes, on their recorded keys (or under another trial name with `trial=`). Fixes use the
reliable BLOCK publisher, everything else the lossy one, as the original senders did. Foxglove
channels and, unless asked, the evaluator's own output (eval/**, evaluator/**) are left out,
so a live evaluator and a viewer can run on yesterday's trial.
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from navtest import keys
from navtest.errors import NavtestError
from navtest.recording import LOCATION_FIX_SCHEMA_NAME, Recording, iter_messages
from navtest.zconf import ZenohOptions, open_session, publisher_fix, publisher_lossy

log = logging.getLogger("navtest.replay")


@dataclass
class ReplayConfig:
    """Options of `navtest replay`."""

    paths: list[Path]
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    #: speed factor; 0 = as fast as possible
    rate: float = 1.0
    #: republish under this trial name (None: as recorded)
    trial: str | None = None
    include_eval: bool = False
    #: wait this long for a first subscriber before starting
    wait_s: float = 2.0
    #: then this long for the new session's routes to settle
    settle_s: float = 1.0


@dataclass
class ReplayStats:
    """What a replay did."""

    published: int = 0
    skipped: int = 0
    wall_s: float = 0.0
    errors: dict[str, int] = field(default_factory=dict)


def target_key(topic: str, trial: str | None, include_eval: bool) -> str | None:
    """The key a recorded topic is republished on, or None when it is left out."""
    parts = topic.split("/")
    if len(parts) < 4 or parts[0] != keys.ROOT:
        return None  # not a navtest key (e.g. a Foxglove channel)
    if parts[2] in ("eval", "evaluator") and not include_eval:
        return None
    if trial is not None:
        parts[1] = trial
    return "/".join(parts)


def replay(cfg: ReplayConfig) -> ReplayStats:
    """Republish the recording; returns counts and wall time."""
    if cfg.trial is not None:
        keys.trial_root(cfg.trial)  # validates the name
    for p in cfg.paths:
        if not p.is_file():
            raise NavtestError(f"{p}: no such recording")
    st = ReplayStats()
    rec = Recording()
    session = open_session(cfg.zenoh)
    pubs: dict[str, Any] = {}
    try:
        first_pub: Any = None
        t0_wall = 0.0
        t0_log: int | None = None
        for m in iter_messages(cfg.paths, rec):
            if m.schema_name == LOCATION_FIX_SCHEMA_NAME:
                st.skipped += 1
                continue
            key = target_key(m.topic, cfg.trial, cfg.include_eval)
            if key is None:
                st.skipped += 1
                continue
            pub = pubs.get(key)
            if pub is None:
                reliable = m.schema_name in (
                    "navtest.fix",
                    "navtest.fix_batch",
                    "navtest.control",
                    "navtest.final",
                )
                pub = publisher_fix(session, key) if reliable else publisher_lossy(session, key)
                pubs[key] = pub
                if first_pub is None:
                    first_pub = pub
                    t_end = time.monotonic() + cfg.wait_s
                    while not pub.matching_status and time.monotonic() < t_end:
                        time.sleep(0.02)
                    # a fresh session's first puts can be lost even once the publisher sees
                    # a subscriber (measured up to ~0.6 s on loopback): let routes settle
                    time.sleep(cfg.settle_s)
            if t0_log is None:
                t0_log = m.log_time_ns
                t0_wall = time.monotonic()
            if cfg.rate > 0:
                due = t0_wall + (m.log_time_ns - t0_log) / 1e9 / cfg.rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            pub.put(m.data)
            st.published += 1
        time.sleep(0.2)  # reliable messages leave before the session closes
        st.wall_s = time.monotonic() - t0_wall if t0_log is not None else 0.0
    finally:
        for p in pubs.values():
            with contextlib.suppress(Exception):
                p.undeclare()
        session.close()
    st.errors = dict(rec.errors)
    if rec.errors:
        log.warning("recording problems: %s", dict(rec.errors))
    return st
