"""What a live evaluator needs to resume its open runs after a crash: a small state file.

Per rover with a run so far: how many runs it finished, and of its open run the number, how
it started, its GNSS-time start and the seq of its first fix. The fixes are not in it: a
restarted evaluator (the same command line) marks every fix of the open run as missing, so
the first fix it then receives opens a span from the run's GNSS-time start, which the journal
backfill (evaluator.backfill) asks of the rover by time, whatever the seqs (the rover may have
restarted within the run, counting from 0 again; the first seq is kept for the log); those
fixes arrive as late fixes and join the open run, and its final equals that of an evaluator
that never stopped. Finished runs were
reported already and are not resumed; controls sent while the evaluator was down are not seen
(`navtest run` repeats a control only for seconds). A run of the auto mode resumes as a run
that ends by a control or at the end of the data (its segmenter's state is not kept).

The file is JSON, rewritten atomically (a temporary file, fsync, rename) when the runs change
(checked once a second), and removed at a clean shutdown (the open runs ended there).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evaluator.live_rover import RoverLive
from navtest.trial import ID_RE

log = logging.getLogger("navtest.evaluator")

SCHEMA = "navtest.evaluator-state/1"


@dataclass(frozen=True, slots=True)
class OpenRun:
    """An open run: its number, how it started, its start (GNSS ns) and first seq."""

    run: int
    started_by: str
    t_start_ns: int
    first_seq: int


@dataclass(frozen=True, slots=True)
class RoverState:
    """One rover's runs: finished so far, and the open one."""

    runs_done: int
    open: OpenRun | None


def rover_state(r: RoverLive, known: tuple[int, int] | None = None) -> RoverState | None:
    """The rover's state to keep (None: nothing to resume); `known`: (run, first seq) found
    before, so a run's fixes are looked at once."""
    tr = r.tracker
    if tr is None or (tr.open is None and tr.runs_done == 0):
        return None
    o = tr.open
    if o is None or o.t_start_ns is None:
        return RoverState(tr.runs_done, None)
    if known is not None and known[0] == o.run and o.fixes.n:
        first_seq = known[1]
    elif o.fixes.n:
        first_seq = int(o.fixes.parts()[0][0].seq[0])
    else:  # no fix in the run yet: from the next one after the last released
        first_seq = max(r.order.last_seq + 1, 0)
    return RoverState(tr.runs_done, OpenRun(o.run, o.started_by, int(o.t_start_ns), first_seq))


def resume(r: RoverLive, st: RoverState) -> None:
    """Put a new rover's runs where the state says; its open run's fixes are then missing
    from the run's first seq on (see module doc)."""
    tr = r.tracker
    if tr is None:
        return
    if st.open is None:
        tr.runs_done = st.runs_done
        return
    o = st.open
    tr.runs_done = o.run - 1
    tr.control("start", o.t_start_ns)
    if tr.open is not None:
        tr.open.started_by = o.started_by
    # by time: the rover may have restarted within the run, counting its seqs from 0 again
    r.order.expect_after(o.t_start_ns - 1)


def to_json(trial: str, evaluator: str, rovers: dict[str, RoverState]) -> dict[str, Any]:
    """The state file's content."""
    return {
        "schema": SCHEMA,
        "trial": trial,
        "evaluator": evaluator,
        "rovers": {
            rid: {
                "runs_done": st.runs_done,
                "open": None
                if st.open is None
                else {
                    "run": st.open.run,
                    "started_by": st.open.started_by,
                    "t_start_ns": st.open.t_start_ns,
                    "first_seq": st.open.first_seq,
                },
            }
            for rid, st in sorted(rovers.items())
        },
    }


def from_json(d: Any, trial: str) -> dict[str, RoverState]:
    """Rover states from a state file's content; ValueError when it is not one of this
    trial's (or malformed)."""
    if not isinstance(d, dict) or d.get("schema") != SCHEMA:
        raise ValueError(f"expected a map with schema {SCHEMA!r}")
    if d.get("trial") != trial:
        raise ValueError(f"written for trial {d.get('trial')!r}, expected {trial!r}")
    out: dict[str, RoverState] = {}
    rovers = d.get("rovers")
    if not isinstance(rovers, dict):
        raise ValueError("expected a map 'rovers'")
    for rid, v in rovers.items():
        if not isinstance(rid, str) or not ID_RE.match(rid):
            raise ValueError(f"rover id {rid!r} is not a valid id")
        try:
            o = v["open"]
            op = None
            if o is not None:
                op = OpenRun(
                    _int(o["run"]), str(o["started_by"]), _int(o["t_start_ns"]),
                    _int(o["first_seq"]),
                )  # fmt: skip
            out[str(rid)] = RoverState(_int(v["runs_done"]), op)
        except (KeyError, TypeError) as e:
            raise ValueError(f"rover {rid!r}: {type(e).__name__}: {e}") from e
    return out


def _int(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise TypeError(f"got {v!r}, expected an integer >= 0")
    return v


class StateFile:
    """The state file at `path`: `load` at start, `save` when the runs change, `remove` at a
    clean shutdown."""

    def __init__(self, path: Path, trial: str, evaluator: str) -> None:
        self.path = path
        self.trial = trial
        self.evaluator = evaluator
        self._last: dict[str, Any] | None = None

    def load(self) -> dict[str, RoverState]:
        """The rovers' states written by an evaluator that did not stop cleanly ({} when
        there is none; a file that cannot be read is logged and ignored)."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return {}
        except OSError as e:
            log.warning("state file %s: cannot read: %s: starting afresh", self.path, e)
            return {}
        try:
            states = from_json(json.loads(text), self.trial)
        except ValueError as e:  # (json.JSONDecodeError is one)
            log.warning("state file %s: not a state of this trial: %s: ignored", self.path, e)
            return {}
        self._last = to_json(self.trial, self.evaluator, states)
        return states

    def save(self, rovers: dict[str, RoverState]) -> bool:
        """Write the state if it changed (atomically); returns whether it wrote."""
        d = to_json(self.trial, self.evaluator, rovers)
        if d == self._last:
            return False
        tmp = self.path.with_name(self.path.name + ".tmp")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "w") as f:
            json.dump(d, f, separators=(",", ":"))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self._last = d
        return True

    def remove(self) -> None:
        """A clean end: nothing to resume."""
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._last = None
