"""Replay of an MCAP recording in the viewer: a timeline slider, play/pause and speed.

The recording is read once (every msgpack channel on the trial's keys; the Foxglove JSON
channels are skipped) into time-ordered arrays; the replay clock feeds the same ViewerModel
the live path feeds, with the recording's log time as the receipt time. A recording cut short
by a crash is read up to its last complete chunk.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from navtest.errors import NavtestError, SourceError

log = logging.getLogger("navtest.viewer.replay")

#: channels the viewer draws (corrections are skipped: bulky and not shown)
_WANTED = ("/fix", "/status", "/live", "/final")


@dataclass
class Recording:
    """Messages of a recording in log-time order: log_t_ns[i] is when payloads[i] arrived on
    keys[i]."""

    log_t_ns: npt.NDArray[np.int64]
    keys: list[str]
    payloads: list[bytes]
    truncated: bool = False
    skipped: int = 0

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def t0_ns(self) -> int:
        """First log time (ns)."""
        return int(self.log_t_ns[0]) if len(self) else 0

    @property
    def duration_s(self) -> float:
        """Span of log time (s)."""
        return float(self.log_t_ns[-1] - self.log_t_ns[0]) / 1e9 if len(self) else 0.0


def load_recording(path: str | Path, trial: str | None = None) -> Recording:
    """Read a recording's msgpack messages for a trial (all trials when None): a file, or a
    folder of rotated files. Raises SourceError when nothing can be read; a truncated tail
    (a crash) is tolerated and flagged."""
    from navtest import recording

    p = Path(path)
    if not p.exists():
        raise SourceError(f"--recording {p}: no such file or folder")
    prefix = None if trial is None else f"navtest/{trial}/"
    ts: list[int] = []
    ks: list[str] = []
    ps: list[bytes] = []
    skipped = 0
    info = recording.Recording()
    try:
        for m in recording.iter_messages(p, info):
            topic = m.topic
            if m.encoding != "msgpack" or (prefix is not None and not topic.startswith(prefix)):
                skipped += 1
                continue
            if not topic.endswith(_WANTED) and "/final/" not in topic:
                skipped += 1
                continue
            ts.append(int(m.log_time_ns))
            ks.append(topic)
            ps.append(bytes(m.data))
    except NavtestError as e:
        raise SourceError(f"--recording {p}: {e}") from e
    if not ks and info.errors:
        raise SourceError(
            f"--recording {p}: no readable messages ({', '.join(f'{k}: {v}' for k, v in info.errors.items())})"
        )
    truncated = bool(info.truncated or info.errors)
    if info.errors:
        log.warning(
            "%s: read with problems %s; replaying the %d good messages",
            p,
            dict(info.errors),
            len(ks),
        )
    t = np.asarray(ts, dtype=np.int64)
    order = np.argsort(t, kind="stable")
    return Recording(t[order], [ks[i] for i in order], [ps[i] for i in order], truncated, skipped)


class Replayer:
    """Drives a ViewerApp from a Recording: a slider (s since the start), play/pause, speed."""

    SPEEDS = ("0.5x", "1x", "2x", "5x", "10x", "50x")

    def __init__(self, app: Any, rec: Recording, *, start_playing: bool = True) -> None:
        self.app = app
        self.rec = rec
        self.cursor_ns = rec.t0_ns
        self.next_i = 0
        self.playing = start_playing
        self.speed = 1.0
        self._last_wall = time.monotonic()
        gui = app.server.gui
        with app.replay_folder:
            gui.add_html(
                f'<div style="font-size:0.8em">{len(rec)} messages · {rec.duration_s:.0f} s'
                + (" · <b>recording cut short</b>" if rec.truncated else "")
                + "</div>"
            )
            self.slider = gui.add_slider(
                "Time (s)",
                min=0.0,
                max=max(math.ceil(rec.duration_s * 10.0) / 10.0, 0.1),
                step=0.1,
                initial_value=0.0,
            )
            self.play = gui.add_button("Pause" if start_playing else "Play")
            self.speed_dd = gui.add_dropdown("Speed", self.SPEEDS, initial_value="1x")
        self.slider.on_update(self._on_slider)
        self.play.on_click(lambda _e: self._toggle())
        self.speed_dd.on_update(lambda _e: self._set_speed())

    def _toggle(self) -> None:
        if not self.playing and len(self.rec) and self.cursor_ns >= int(self.rec.log_t_ns[-1]):
            self.seek(self.rec.t0_ns)  # Play at the end starts over
        self.playing = not self.playing
        self.play.label = "Pause" if self.playing else "Play"
        self._last_wall = time.monotonic()

    def _set_speed(self) -> None:
        self.speed = float(str(self.speed_dd.value).rstrip("x"))

    def _on_slider(self, event: Any) -> None:
        if event.client is None:
            return  # our own update while playing
        self.seek(self.rec.t0_ns + int(float(self.slider.value) * 1e9))

    def _feed_upto(self, t_ns: int) -> None:
        rec = self.rec
        j = int(np.searchsorted(rec.log_t_ns, t_ns, side="right"))
        for i in range(self.next_i, j):
            self.app.push(rec.keys[i], rec.payloads[i], int(rec.log_t_ns[i]))
        self.next_i = max(self.next_i, j)

    def seek(self, t_ns: int) -> None:
        """Jump the replay to t_ns (log time): backwards resets the view and re-feeds from the
        start; either way the tracks are redrawn as one decimated node per rover."""
        t_ns = max(self.rec.t0_ns, min(t_ns, int(self.rec.log_t_ns[-1]) if len(self.rec) else t_ns))
        if t_ns < self.cursor_ns:
            self.app.reset_model()
            self.next_i = 0
        self.cursor_ns = t_ns
        self._feed_upto(t_ns)
        self.app.set_clock(t_ns)
        self.app.drain()
        self.app.rebuild_tracks()
        self._last_wall = time.monotonic()

    def step(self) -> None:
        """Advance the replay clock by the wall time since the last step times the speed."""
        now = time.monotonic()
        dt = now - self._last_wall
        self._last_wall = now
        if not self.playing or not len(self.rec):
            self.app.set_clock(self.cursor_ns)
            return
        end = int(self.rec.log_t_ns[-1])
        self.cursor_ns = min(end, self.cursor_ns + int(dt * self.speed * 1e9))
        self._feed_upto(self.cursor_ns)
        self.app.set_clock(self.cursor_ns)
        self.slider.value = round((self.cursor_ns - self.rec.t0_ns) / 1e9, 1)
        if self.cursor_ns >= end:
            self.playing = False
            self.play.label = "Play"
