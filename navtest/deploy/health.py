"""`navtest health`: the container healthcheck. Healthy means the service's output is really
flowing: a sample on a key arrives through the router within a timeout (so the process runs,
its credentials work and the router delivers), or an HTTP URL answers (the viewer)."""

from __future__ import annotations

import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

from navtest.errors import ConfigError
from navtest.zconf import ZenohOptions, open_session


def wait_for_sample(opts: ZenohOptions, key: str, timeout_s: float) -> bool:
    """True when a sample on `key` arrives within `timeout_s` seconds (Zenoh session `opts`)."""
    got = threading.Event()
    session = open_session(opts)
    try:
        sub = session.declare_subscriber(key, lambda _s: got.set())
        try:
            return got.wait(timeout_s)
        finally:
            sub.undeclare()
    finally:
        session.close()


def url_ok(url: str, timeout_s: float) -> bool:
    """True when `url` answers with an HTTP status below 500 within `timeout_s` seconds."""
    if not url.startswith(("http://", "https://")):
        raise ConfigError(f"--url {url!r}: expected http://HOST:PORT/...")
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:
            return int(r.status) < 500
    except urllib.error.HTTPError as e:
        return e.code < 500
    except (urllib.error.URLError, OSError, TimeoutError):
        return False


def newest_age_s(path: str | Path, now_s: float | None = None) -> float | None:
    """Seconds since the newest file under `path` (recursively) was modified, or None when
    there is no file (a recorder that has written nothing yet)."""
    root = Path(path)
    newest: float | None = None
    files = [root] if root.is_file() else (p for p in root.rglob("*") if p.is_file())
    for f in files:
        try:
            m = f.stat().st_mtime
        except OSError:
            continue
        newest = m if newest is None else max(newest, m)
    if newest is None:
        return None
    return (time.time() if now_s is None else now_s) - newest
