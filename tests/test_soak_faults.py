"""Soak with random faults (slow; sized by the environment):

    NAVTEST_SOAK_S=600 NAVTEST_SOAK_ROVERS=20 pytest -m slow -s tests/test_soak_faults.py

A router, a simulated base, N simulated rovers at 10 Hz (one process each, journaling), the
live evaluator and the recorder, all clients of the router, run for NAVTEST_SOAK_S seconds
(default 60) while a fault strikes every NAVTEST_SOAK_FAULT_S seconds (default 5): each kind
once first (in an order drawn with NAVTEST_SOAK_SEED), then drawn at random: a rover, the
base, the evaluator or the recorder killed with `kill -9` and started again (same command line;
the recorder after RECORDER_DOWN_S, writing the next `soak.N.mcap`), a rover stalled (SIGSTOP
for 2 s), a rover's link cut (each rover reaches the router through its own TCP proxy,
tests/tcp_proxy.py: its connections closed and new ones refused for 3-8 s; the rover
reconnects by itself and its journal fills the gap for the evaluator and the recorder),
garbage published on a rover's fix key and on the base's corrections key; once, midway, the
router is killed with `kill -9` and restarted on its port.

At the end (after a settling time for the backfill): every fix any rover journaled is in the
recording (the union of `soak.mcap` and every `soak.N.mcap`; 0 lost) and in the final report
of its run (a run the restarted evaluator resumed included), no process died that the test
did not kill, and each process's RSS, sampled every 2 s from RSS_FROM_S after it
started (a restarted process's series goes on with the new one), ends within 1.5 x (or 50 MB
over) the sample in the middle of its series (the first half is warm-up: imports, the first
final's figure library, Zenoh's buffers), judged for a series of at least 2 minutes
(NAVTEST_SOAK_S of 300 or more; the 60 s default only reports it). The viewer (read-only, a
2-minute trail) watches too unless NAVTEST_SOAK_VIEWER=0. The figures go to stdout and to
soak.json in the test's directory. The evaluator is restarted with its `--state` file."""

from __future__ import annotations

import json
import os
import random
import re
import signal
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import pytest
from tcp_proxy import TcpProxy
from test_base import Procs, procs
from test_reconnect import Router, _client, _client_args, free_port

from navtest import keys
from navtest.proc import wait_until
from navtest.recording import Recording, iter_messages

__all__ = ["procs"]  # the fixture, imported from test_base

SOAK_S = float(os.environ.get("NAVTEST_SOAK_S", "60"))
ROVERS = int(os.environ.get("NAVTEST_SOAK_ROVERS", "4"))
FAULT_S = float(os.environ.get("NAVTEST_SOAK_FAULT_S", "5"))
SEED = int(os.environ.get("NAVTEST_SOAK_SEED", "21"))
VIEWER = os.environ.get("NAVTEST_SOAK_VIEWER", "1") != "0"
SETTLE_S = 20.0
#: RSS is compared from this long after a process started (imports and warm-up before)
RSS_FROM_S = 10.0
#: a process's RSS is judged flat or not over at least this many samples (2 s apart)
RSS_JUDGED_SAMPLES = 60
#: how long a killed recorder stays down before it is started again (s)
RECORDER_DOWN_S = 3.0
#: how long a rover's link stays cut (s), drawn between these
LINK_CUT_S = (3.0, 8.0)
KINDS = (
    "rover_kill9_restart", "rover_stall", "garbage", "base_kill9_restart",
    "evaluator_kill9_restart", "recorder_kill9_restart", "rover_link_cut",
)  # fmt: skip


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def write_trial(path: Path, n: int) -> list[str]:
    ids = [f"s{i}" for i in range(n)]
    lines = [
        'name = "soak"',
        "origin = { lat_deg = 41.76, lon_deg = 123.42, h_m = 40.0 }",
        'min_quality = "rtk_fixed"',
        "[runs]",
        'mode = "auto"',
        "[base]",
        'id = "b1"',
    ]
    for i, rid in enumerate(ids):
        cx, cy = (i % 5) * 30.0, (i // 5) * 30.0
        lines += [
            "[[rover]]",
            f'id = "{rid}"',
            f'path = {{ kind = "circle", center_m = [{cx}, {cy}], radius_m = 10.0 }}',
            "sim = { speed_mps = 1.5, rate_hz = 10.0, tracking_error_m = 0.05 }",
        ]
    path.write_text("\n".join(lines) + "\n")
    return ids


def _fix_keys(paths: list[Path], trial: str) -> tuple[set[tuple[str, int]], int]:
    """(rover, GNSS time ns) of every decodable fix (or fix batch) on a rover's fix key in
    these files, and how many payloads there were neither (the injected garbage)."""
    found: set[tuple[str, int]] = set()
    junk = 0
    prefix = f"navtest/{trial}/rover/"
    for p in paths:
        for m in iter_messages(p, Recording()):
            if not (m.topic.startswith(prefix) and m.topic.endswith("/fix")):
                continue
            try:
                d = msgpack.unpackb(m.data)
                # a backfill comes back as fix_batch messages on the same key
                items = d["fixes"] if d.get("type") == "fix_batch" else [d]
                found |= {(str(f["rover"]), int(f["t_gnss_ns"])) for f in items}
            except Exception:
                junk += 1
    return found, junk


_RESUMED = re.compile(r"(\S+): run (\d+) resumed \(started by \S+ at GNSS (\d+) ns\)")


def _report_shortfall(
    journaled: set[tuple[str, int]], reports: Path, log_dir: Path
) -> dict[str, int]:
    """Per final report (rover-runN): journaled fixes of its rover within the run that the
    report does not count. The run starts at its first fix, or, for a run an evaluator
    resumed after a crash, where the evaluator's log says it started (its history comes back
    from the rover's journal: a report that lacks it starts later and counts fewer)."""
    starts: dict[tuple[str, int], int] = {}
    for p in sorted(log_dir.glob("evaluator*.log")):
        for m in _RESUMED.finditer(p.read_text(errors="replace")):
            starts[(m[1], int(m[2]))] = int(m[3])
    times: dict[str, list[int]] = {}
    for r, t in journaled:
        times.setdefault(r, []).append(t)
    out: dict[str, int] = {}
    for f in sorted(reports.glob("*-run*/report.json")):
        for run in json.loads(f.read_text())["runs"]:
            lo = min(run["t_start_ns"], starts.get((run["rover"], run["run"]), run["t_start_ns"]))
            n = sum(lo <= t <= run["t_end_ns"] for t in times.get(run["rover"], []))
            out[f"{run['rover']}-run{run['run']}"] = n - run["fixes"]["total"]
    return out


_BACKFILL_LINE = re.compile(
    r"backfill (?:totals )?(\S+): (\d+) gaps \((\d+) fixes missing\), (\d+) requests, (\d+) "
    r"fixes came \((\d+) written\), (\d+) gaps given up \((\d+) fixes not got\)"
)


def _recorder_backfill(log_dir: Path) -> dict[str, int]:
    """The recorders' backfill figures summed over their logs (each process's latest line per
    rover: a recorder killed with `kill -9` wrote no totals, its periodic lines count)."""
    out: Counter[str] = Counter()
    for p in sorted(log_dir.glob("recorder*.log")):
        last: dict[str, tuple[str, ...]] = {}
        for m in _BACKFILL_LINE.finditer(p.read_text(errors="replace")):
            last[m.group(1)] = m.groups()[1:]
        for g in last.values():
            gaps, missing, reqs, came, written, failed, not_got = map(int, g)
            out.update(gaps=gaps, fixes_missing=missing, requests=reqs, fixes_came=came,
                       fixes_written=written, gaps_given_up=failed, fixes_not_got=not_got)  # fmt: skip
    return dict(out)


@pytest.mark.slow
@pytest.mark.timeout(int(SOAK_S + SETTLE_S + 240 + 5 * ROVERS))
def test_soak_with_random_faults(procs: Procs, tmp_path: Path) -> None:
    rng = random.Random(SEED)
    port = free_port()
    trial_file = tmp_path / "soak.toml"
    ids = write_trial(trial_file, ROVERS)
    jdir = tmp_path / "journal"
    rec_path = tmp_path / "soak.mcap"
    router = Router(port, tmp_path)
    router.start()
    zc = _client_args(port)
    t = str(trial_file)
    base_args = ("base", "--trial", t, *zc)
    # each rover through its own proxy, so that its link can be cut
    proxies = {r: TcpProxy(port) for r in ids}
    rover_args = {r: ("rover", "--sim", "--id", r, "--trial", t, "--journal", str(jdir),
                      *_client_args(proxies[r].port)) for r in ids}  # fmt: skip
    # (a 5-minute resume window: a restart late in the soak passes its earlier chunks over)
    rec_args = ("record", "--trial", t, "-o", str(rec_path), "--resume-window-min", "5", *zc)
    # the evaluator keeps its open runs in a state file: killed and restarted, it resumes them
    ev_args = ("evaluator", "--trial", t, "--out", str(tmp_path / "reports"),
               "--state", str(tmp_path / "evaluator.state"), *zc)  # fmt: skip
    live: dict[str, Any] = {
        "recorder": procs.start("recorder", *rec_args),
        "evaluator": procs.start("evaluator", *ev_args),
        "base": procs.start("base", *base_args),
    }
    if VIEWER:
        live["viewer"] = procs.start(
            # a 2-minute trail: its tracks stop growing within the soak (flat RSS is judged)
            "viewer",
            "viewer",
            "--trial",
            t,
            "--port",
            str(free_port()),
            "--read-only",
            "--trail-min",
            "2",
            *zc,
        )
    # the recorder before the rovers (as a trial should): a rover's process run that no
    # recorder ever saw is not known to any (a recorder asks only about the rovers it heard)
    assert wait_until(rec_path.exists, 60), procs.log("recorder")[-2000:]
    for r in ids:
        live[r] = procs.start(r, *rover_args[r])
    started = dict.fromkeys(live, time.monotonic())
    faults: Counter[str] = Counter()
    rss: dict[str, list[int]] = {"router": []}
    died: list[str] = []
    #: processes killed and not yet started again: name -> when to start it
    down: dict[str, float] = {}
    order = list(KINDS)
    rng.shuffle(order)
    z = _client(port)
    junk_pub = 0
    try:
        t0 = router_up = time.monotonic()
        router_done = False
        next_fault = t0 + FAULT_S
        next_rss = t0
        while time.monotonic() - t0 < SOAK_S:
            now = time.monotonic()
            if now >= next_rss:
                next_rss = now + 2.0
                assert router.proc is not None
                pids = {k: p.pid for k, p in live.items() if now - started[k] >= RSS_FROM_S}
                if now - router_up >= RSS_FROM_S:
                    pids["router"] = router.proc.pid
                for name, pid in pids.items():
                    kb = _rss_kb(pid)
                    if kb is not None:
                        rss.setdefault(name, []).append(kb)
            for name, p in live.items():
                if p.poll() is not None and name not in died and name not in down:
                    died.append(name)
            for name, at in list(down.items()):
                if now >= at:
                    del down[name]
                    live[name] = procs.start(f"{name}-{faults[name + '_kill9_restart']}", *rec_args)
                    started[name] = time.monotonic()
            if not router_done and now - t0 >= SOAK_S / 2:
                router_done = True
                router.kill()
                time.sleep(2.0)
                router.start()
                router_up = time.monotonic()
                faults["router_kill9_restart"] += 1
            elif now >= next_fault:
                next_fault = now + FAULT_S
                kind = order.pop(0) if order else rng.choice(KINDS)
                r = rng.choice(ids)
                if kind == "base_kill9_restart":
                    os.kill(live["base"].pid, signal.SIGKILL)
                    live["base"].wait(10)
                    live["base"] = procs.start(f"base-{faults[kind]}", *base_args)
                    started["base"] = time.monotonic()
                elif kind == "evaluator_kill9_restart":
                    os.kill(live["evaluator"].pid, signal.SIGKILL)
                    live["evaluator"].wait(10)
                    live["evaluator"] = procs.start(f"evaluator-{faults[kind]}", *ev_args)
                    started["evaluator"] = time.monotonic()
                elif kind == "rover_kill9_restart":
                    os.kill(live[r].pid, signal.SIGKILL)
                    live[r].wait(10)
                    live[r] = procs.start(f"{r}-{faults[kind]}", *rover_args[r])
                    started[r] = time.monotonic()
                elif kind == "recorder_kill9_restart":
                    if "recorder" in down:
                        continue  # already down: drawn again at the next fault
                    os.kill(live["recorder"].pid, signal.SIGKILL)
                    live["recorder"].wait(10)
                    down["recorder"] = time.monotonic() + RECORDER_DOWN_S
                elif kind == "rover_link_cut":
                    proxies[r].cut(rng.uniform(*LINK_CUT_S))
                elif kind == "rover_stall":
                    os.kill(live[r].pid, signal.SIGSTOP)
                    time.sleep(2.0)
                    os.kill(live[r].pid, signal.SIGCONT)
                else:
                    z.put(keys.rover_fix("soak", r), b"\xc1 not msgpack")
                    z.put(keys.rover_fix("soak", r), msgpack.packb({"type": "fix", "v": 1}))
                    z.put(keys.base_rtcm("soak", "b1"), b"\xd3\x00\x05garbage")
                    junk_pub += 2
                faults[kind] += 1
            time.sleep(0.2)
        for name in list(down):  # a recorder still down when the faults end
            del down[name]
            live[name] = procs.start(f"{name}-last", *rec_args)
        time.sleep(SETTLE_S)  # gaps found, asked for and republished
        for name, p in live.items():
            if p.poll() is not None and name not in died:
                died.append(name)
    finally:
        z.close()
        # the producers first, so that the recorder still takes their last fixes
        for name in (*ids, "base", "evaluator", "recorder"):
            if name in live:
                # the evaluator publishes and writes every open run's final on its way out
                # (about 1 s each on a loaded 2-core machine)
                procs.stop(live[name], 20 + 5 * ROVERS if name == "evaluator" else 20)
                if name == "base":
                    time.sleep(1.0)
        procs.stop_all()
        for px in proxies.values():
            px.close()
        router.stop()

    journaled, _ = _fix_keys(sorted(jdir.rglob("*.mcap")), "soak")
    # a recorder started again writes soak.1.mcap, soak.2.mcap, ...: the recording is all of them
    rec_files = [rec_path, *sorted(tmp_path.glob(f"{rec_path.stem}.*{rec_path.suffix}"))]
    recorded, junk = _fix_keys(rec_files, "soak")
    lost = journaled - recorded
    lost_by_rover = Counter(r for r, _t in lost)
    shortfall = _report_shortfall(journaled, tmp_path / "reports", tmp_path)
    report = {
        "duration_s": SOAK_S,
        "rovers": ROVERS,
        "seed": SEED,
        "faults": dict(faults),
        "recording_files": len(rec_files),
        "link_cuts_refused": sum(px.refused for px in proxies.values()),
        "fixes_journaled": len(journaled),
        "fixes_recorded": len(recorded & journaled),
        "fixes_lost": len(lost),
        "lost_by_rover": dict(lost_by_rover),
        "recorder_backfill": _recorder_backfill(tmp_path),
        "garbage_recorded_on_fix_keys": junk,
        "garbage_published_on_fix_keys": junk_pub,
        "died_unplanned": died,
        "final_reports": sorted(d.name for d in (tmp_path / "reports").glob("*-run*")),
        # journaled fixes within a final's run that it does not count (0 each: every fix is
        # in the reports too)
        "report_shortfall": {k: v for k, v in shortfall.items() if v},
        "rss_mb": {
            k: {
                "first": round(v[0] / 1024, 1),
                # the middle of the series: warm-up (imports, the first final's figure
                # library, Zenoh's buffers) is behind it; growth after it is a leak
                "mid": round(v[len(v) // 2] / 1024, 1),
                "peak": round(max(v) / 1024, 1),
                "last": round(v[-1] / 1024, 1),
                "samples": len(v),
            }
            for k, v in sorted(rss.items())
            if v
        },
    }
    (tmp_path / "soak.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))
    assert not died, f"processes died that the test did not kill: {died}"
    assert journaled, "no fix journaled"
    assert not lost, f"{len(lost)} journaled fixes not in the recording: {dict(lost_by_rover)}"
    with_final = {k.rsplit("-run", 1)[0] for k in shortfall}
    assert with_final == set(ids), f"rovers without a final report: {set(ids) - with_final}"
    # every journaled fix within a final's run is in it (a resumed run's history, a rover
    # restarted within it, included)
    short = {k: v for k, v in shortfall.items() if v}
    assert not short, f"finals lacking journaled fixes of their runs: {short}"
    # judged over at least 2 minutes of samples: a shorter series (the 60 s default run, a
    # router restarted midway) is all warm-up, and is only reported
    grew = {
        k: v
        for k, v in report["rss_mb"].items()
        if v["samples"] >= RSS_JUDGED_SAMPLES and v["last"] > max(1.5 * v["mid"], v["mid"] + 50)
    }
    assert not grew, f"RSS grew: {grew}"
