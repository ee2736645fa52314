"""One simulated base feeding N rover agents (real `navtest rover` processes) at R Hz, measured
from outside the product: each rover reads a receiver that the benchmark plays (a TCP server,
`--tcp`, sending one GGA epoch per 1/R s) and writes the base's corrections to it, as it
would to a real receiver.

Measures, over a window after every rover is up:
- correction latency base publish -> receiver: the time the corrections' bytes reach the
  benchmark's receiver minus `t_pub_ns` of the `rtcm` message that carried them (the
  benchmark's own subscriber reads it; same host clock): p50, p99, max, in ms (target
  p99 < 10 ms); beside it, the same corrections' latency at that subscriber;
- fix publish rate held and loss: a subscriber counts each rover's fixes and gaps in its
  sequence numbers (target: N x R fixes/s, 0 lost), and the fixes' latency from `t_pub_ns`;
- CPU per rover process from /proc/PID/stat (utime + stime), % of one core.

Topology: `--topology router` (default; the field layout: a Zenoh router, every process a
client of it) or `peer` (every process a peer connected to the base's listener, as the demo).
`--floor` first measures the same fan-out with N do-nothing subscriber processes (bare
zenoh-python, no navtest code): the latency floor of N processes on this machine.
Usage: .venv/bin/python bench/bench_corrections.py [--rovers 100] [--rate 10] [--duration 30]
       [--floor]
Exits 1 when p99 >= 10 ms or any fix was lost. On a shared 2-core machine numbers are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pauses import PauseProbe, describe

from navtest.logio.nmea_write import nmea_checksum
from navtest.pacing import Pacer
from navtest.rtcm import RtcmFramer

ROOT = Path(__file__).resolve().parent.parent
PORT = 17480
CLK_TCK = os.sysconf("SC_CLK_TCK")

ROUTER = """
import json, signal, sys, threading, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
ev = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: ev.set())
ev.wait()
s.close()
"""


FLOOR_SUB = """
import json, signal, sys, threading, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"client"')
c.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
lat = []
def cb(sample):
    t = time.time_ns()
    lat.append((t, (t - int.from_bytes(sample.payload.to_bytes()[:8], "little")) / 1e6))
sub = s.declare_subscriber("navtest/floor/x", cb)
ev = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: ev.set())
ev.wait()
open(sys.argv[2], "w").write(json.dumps(lat))
sub.undeclare()
s.close()
"""


def stop_all(procs: list[subprocess.Popen[bytes]]) -> None:
    """SIGTERM every process still running, then wait for each (SIGKILL after 15 s)."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()


def floor(n: int, duration_s: float, tmp: Path, topology: str) -> dict[str, float]:
    """Fan-out latency of one 1 Hz publication (650 bytes, as a correction) to n subscriber
    processes that do nothing but timestamp it (ms): through a router (topology "router"), or
    straight from the publisher's own session, which they connect to (as the rovers connect
    to the base in the "peer" topology)."""
    import zenoh

    ep = f"tcp/127.0.0.1:{PORT + 1}"
    procs: list[subprocess.Popen[bytes]] = []
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    if topology == "router":
        procs.append(subprocess.Popen([sys.executable, "-c", ROUTER, ep]))
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([ep]))
    else:
        c.insert_json5("mode", '"peer"')
        c.insert_json5("listen/endpoints", json.dumps([ep]))
    z: Any = None
    try:
        if topology == "router":
            time.sleep(1.0)
        else:
            z = zenoh.open(c)
        subs = []
        for i in range(n):
            subs.append(
                subprocess.Popen([sys.executable, "-c", FLOOR_SUB, ep, str(tmp / f"floor{i}")])
            )
            time.sleep(0.02)
        procs += subs
        if z is None:
            z = zenoh.open(c)
        pub = z.declare_publisher(
            "navtest/floor/x", congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        time.sleep(3.0 + n * 0.02)
        w0 = time.time_ns()
        for _ in range(int(duration_s)):
            time.sleep(1.0 - time.time() % 1.0)
            pub.put(time.time_ns().to_bytes(8, "little") + bytes(642))
        time.sleep(0.5)
        for p in subs:
            p.send_signal(signal.SIGTERM)
        for p in subs:
            p.wait(30)
        z.close()
        z = None
        lat = [
            x
            for i in range(n)
            if (tmp / f"floor{i}").exists()
            for t, x in json.loads((tmp / f"floor{i}").read_text())
            if t >= w0
        ]
        a = np.array(lat)
        return {
            "n": int(a.size),
            "p50": float(np.percentile(a, 50)),
            "p99": float(np.percentile(a, 99)),
            "max": float(a.max()),
        }
    finally:
        stop_all(procs)
        if z is not None:
            z.close()


def cpu_s(pid: int) -> float:
    """utime + stime of a process (s)."""
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / CLK_TCK


def write_trial(path: Path, n: int, rate_hz: float) -> None:
    lines = [
        'name = "bench"',
        "origin = { lat_deg = 41.76, lon_deg = 123.42, h_m = 40.0 }",
        "[base]",
        'id = "b1"',
    ]
    for i in range(n):
        cx, cy = (i % 10) * 25.0, (i // 10) * 25.0
        lines += [
            "[[rover]]",
            f'id = "r{i}"',
            f'path = {{ kind = "circle", center_m = [{cx}, {cy}], radius_m = 10.0 }}',
            f"sim = {{ speed_mps = 1.5, rate_hz = {rate_hz}, tracking_error_m = 0.05 }}",
        ]
    path.write_text("\n".join(lines) + "\n")


def gga(t_utc_s: float, lat_deg: float, lon_deg: float) -> bytes:
    """One GGA sentence (RTK fixed) at a UTC time; position in degrees north and east."""
    tod = t_utc_s % 86400.0
    hh, rem = divmod(tod, 3600.0)
    mm, ss = divmod(rem, 60.0)
    la_d, la_m = divmod(lat_deg * 60.0, 60.0)
    lo_d, lo_m = divmod(lon_deg * 60.0, 60.0)
    body = (
        f"GNGGA,{int(hh):02d}{int(mm):02d}{ss:05.2f},{int(la_d):02d}{la_m:010.7f},N,"
        f"{int(lo_d):03d}{lo_m:010.7f},E,4,20,0.6,40.000,M,0.000,M,1.0,0000"
    )
    return f"${body}*{nmea_checksum(body)}\r\n".encode()


#: output latency of the played receivers after each epoch (s), one of these per connection
OUTPUT_DELAYS_S = (0.02, 0.03, 0.04, 0.05, 0.06)


class ReceiverHub:
    """The rovers' receivers, played by the benchmark: a TCP server on 127.0.0.1 that each
    rover reaches with `--tcp`. Every connection gets one GGA epoch per period (on the UTC
    grid, 20-60 ms late as receivers output them) and its received bytes are framed (RTCM3)
    and timed: `arrivals` holds (receipt time ns, frame bytes) of every frame a rover wrote
    to its receiver."""

    def __init__(self, port: int, rate_hz: float) -> None:
        self.srv = socket.create_server(("127.0.0.1", port), backlog=1024)
        self.srv.setblocking(False)
        self.rate_hz = rate_hz
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.srv, selectors.EVENT_READ)
        self.mx = threading.Lock()
        self.conns: list[socket.socket] = []
        self.framers: dict[int, RtcmFramer] = {}
        self.arrivals: list[tuple[int, bytes]] = []
        self.send_blocked = 0
        self.stop_ev = threading.Event()
        self.threads = [
            threading.Thread(target=self._io, daemon=True),
            threading.Thread(target=self._send, daemon=True),
        ]
        for t in self.threads:
            t.start()

    def _io(self) -> None:
        while not self.stop_ev.is_set():
            for key, _ev in self.sel.select(0.2):
                sock = key.fileobj
                assert isinstance(sock, socket.socket)
                if sock is self.srv:
                    try:
                        c, _ = self.srv.accept()
                    except BlockingIOError:
                        continue
                    c.setblocking(False)
                    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    self.framers[c.fileno()] = RtcmFramer("rover")
                    self.sel.register(c, selectors.EVENT_READ)
                    with self.mx:
                        self.conns.append(c)
                    continue
                try:
                    data = sock.recv(65536)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                t_rx = time.time_ns()
                if not data:
                    self.sel.unregister(sock)
                    with self.mx:
                        self.conns.remove(sock)
                    sock.close()
                    continue
                frames = self.framers[sock.fileno()].feed(data)
                with self.mx:
                    self.arrivals += [(t_rx, fr.data) for fr in frames]

    def _send(self) -> None:
        # A receiver outputs an epoch some tens of ms after its time (the simulated one too):
        # connection i gets it OUTPUT_DELAYS_S[i % 5] late.
        pace = Pacer(1.0 / self.rate_hz, delay_s=OUTPUT_DELAYS_S[0], sleep=self.stop_ev.wait)
        while not self.stop_ev.is_set():
            t = pace.wait(0.5)
            if t is None:
                continue
            with self.mx:
                conns = list(self.conns)
            for g, delay_s in enumerate(OUTPUT_DELAYS_S):
                self.stop_ev.wait(max(0.0, t + delay_s - time.time()))
                for i in range(g, len(conns), len(OUTPUT_DELAYS_S)):
                    try:
                        conns[i].send(gga(t, 41.76 + i * 1e-5, 123.42))
                    except (BlockingIOError, InterruptedError):
                        self.send_blocked += 1
                    except OSError:
                        pass

    def close(self) -> None:
        """Stop both threads, close every socket."""
        self.stop_ev.set()
        for t in self.threads:
            t.join(5)
        with self.mx:
            for c in self.conns:
                c.close()
        self.srv.close()


class CorrectionTimes:
    """`t_pub_ns` of every correction the base published, by the bytes of its last frame (an
    MSM carrying the epoch time: unique per epoch)."""

    def __init__(self) -> None:
        self.mx = threading.Lock()
        self.t_pub_ns: dict[bytes, int] = {}
        #: the benchmark's own receipt of each correction (ms after t_pub_ns)
        self.own_ms: list[float] = []

    def on(self, sample: Any) -> None:
        t_rx = time.time_ns()
        d = msgpack.unpackb(sample.payload.to_bytes())
        with self.mx:
            self.t_pub_ns[bytes(d["frames"][-1])] = int(d["t_pub_ns"])
            self.own_ms.append((t_rx - int(d["t_pub_ns"])) / 1e6)

    def latencies_ms(
        self, arrivals: list[tuple[int, bytes]], w0_ns: int, w1_ns: int
    ) -> tuple[list[float], list[int]]:
        """(latency ms, receipt time ns) of each correction's arrival at a receiver within
        [w0_ns, w1_ns]."""
        lat: list[float] = []
        t_rx: list[int] = []
        with self.mx:
            for t, fr in arrivals:
                t_pub = self.t_pub_ns.get(fr)
                if t_pub is not None and w0_ns <= t <= w1_ns:
                    lat.append((t - t_pub) / 1e6)
                    t_rx.append(t)
        return lat, t_rx


class FixCounter:
    """Counts fixes and sequence gaps per rover."""

    def __init__(self) -> None:
        self.mx = threading.Lock()
        self.count: dict[str, int] = {}
        self.last: dict[str, int] = {}
        self.gaps: dict[str, int] = {}
        self.dups = 0
        self.latency_ms: list[float] = []

    def on(self, sample: Any) -> None:
        t_rx = time.time_ns()
        d = msgpack.unpackb(sample.payload.to_bytes())
        r, seq = d["rover"], d["seq"]
        with self.mx:
            self.count[r] = self.count.get(r, 0) + 1
            last = self.last.get(r)
            if last is not None:
                if seq > last + 1:
                    self.gaps[r] = self.gaps.get(r, 0) + seq - last - 1
                elif seq <= last:
                    self.dups += 1
            self.last[r] = max(seq, last if last is not None else seq)
            self.latency_ms.append((t_rx - d["t_pub_ns"]) / 1e6)

    def snapshot(self) -> tuple[dict[str, int], dict[str, int]]:
        with self.mx:
            return dict(self.count), dict(self.gaps)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rovers", type=int, default=100)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--topology", choices=("router", "peer"), default="router")
    ap.add_argument(
        "--floor",
        action="store_true",
        help="first measure bare zenoh-python fan-out to as many do-nothing processes",
    )
    ap.add_argument("--json", default=None, help="also write the figures as JSON here")
    a = ap.parse_args()
    import zenoh

    tmp = Path(tempfile.mkdtemp(prefix="navtest-bench-"))
    floor_fig = None
    if a.floor:
        nproc = a.rovers
        floor_fig = floor(nproc, min(a.duration, 20.0), tmp, a.topology)
        via = "through a router" if a.topology == "router" else "from a peer's session"
        print(
            f"floor: one 1 Hz publication {via} to {nproc} do-nothing zenoh-python "
            f"subscriber processes: p50 {floor_fig['p50']:.2f} ms, p99 {floor_fig['p99']:.2f} ms, "
            f"max {floor_fig['max']:.1f} ms ({floor_fig['n']} samples)"
        )
    trial = tmp / "bench.toml"
    write_trial(trial, a.rovers, a.rate)
    ep = f"tcp/127.0.0.1:{PORT}"
    procs: list[subprocess.Popen[bytes]] = []
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    navtest = [sys.executable, "-m", "navtest_cli.main", "-q"]
    if a.topology == "router":
        zflags = ["--mode", "client", "--no-default-endpoint", "--connect", ep]
        base_flags = zflags
    else:
        zflags = ["--no-default-endpoint", "--connect", ep]
        base_flags = ["--no-default-endpoint", "--listen", ep]
    log = open(tmp / "procs.log", "wb")  # noqa: SIM115
    try:
        if a.topology == "router":
            procs.append(subprocess.Popen([sys.executable, "-c", ROUTER, ep], stderr=log))
            time.sleep(1.0)
        base = subprocess.Popen(
            [*navtest, "base", "--sim", "--trial", str(trial), *base_flags],
            cwd=ROOT,
            stdout=log,
            stderr=log,
            env=env,
        )
        procs.append(base)
        time.sleep(1.5)
        c = zenoh.Config()
        c.insert_json5("mode", '"client"' if a.topology == "router" else '"peer"')
        c.insert_json5("connect/endpoints", json.dumps([ep]))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/delay", "0")
        if a.topology == "peer":
            c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        z: Any = zenoh.open(c)
        counter = FixCounter()
        sub = z.declare_subscriber("navtest/bench/rover/*/fix", counter.on)
        corr = CorrectionTimes()
        sub_corr = z.declare_subscriber("navtest/bench/base/*/rtcm", corr.on)
        hub = ReceiverHub(PORT + 2, a.rate)
        rovers: list[subprocess.Popen[bytes]] = []
        t_start = time.monotonic()
        for i in range(a.rovers):
            rovers.append(
                subprocess.Popen(
                    [
                        *navtest,
                        "rover",
                        "--tcp",
                        f"127.0.0.1:{PORT + 2}",
                        "--id",
                        f"r{i}",
                        "--trial",
                        str(trial),
                        "--no-journal",
                        # a receiver sends an epoch in one burst: end it when the line is quiet
                        "--epoch-gap",
                        "0.01",
                        *zflags,
                    ],
                    cwd=ROOT,
                    stdout=log,
                    stderr=log,
                    env=env,
                )
            )
            time.sleep(0.05)
        procs += rovers
        deadline = time.monotonic() + 60 + a.rovers * 1.5
        while time.monotonic() < deadline:
            counts, _ = counter.snapshot()
            if len(counts) == a.rovers:
                break
            time.sleep(0.5)
        counts, _ = counter.snapshot()
        if len(counts) < a.rovers:
            print(f"only {len(counts)} of {a.rovers} rovers came up", file=sys.stderr)
            return 1
        up_s = time.monotonic() - t_start
        time.sleep(3.0)  # let start-up CPU settle
        c0, g0 = counter.snapshot()
        cpu0 = {p.pid: cpu_s(p.pid) for p in rovers}
        base_cpu0 = cpu_s(base.pid)
        n_lat0 = len(counter.latency_ms)
        with PauseProbe() as probe:
            t0 = time.monotonic()
            w0_ns = time.time_ns()
            time.sleep(a.duration)
            dt = time.monotonic() - t0
            w1_ns = time.time_ns()
        c1, g1 = counter.snapshot()
        cpu1 = {p.pid: cpu_s(p.pid) for p in rovers}
        base_cpu1 = cpu_s(base.pid)
        fix_lat = np.array(counter.latency_ms[n_lat0:])
        for p in rovers:
            p.send_signal(signal.SIGTERM)
        for p in rovers:
            p.wait(30)
        hub.close()
        sub.undeclare()
        sub_corr.undeclare()
        z.close()
        z = None
        lat, t_rx = corr.latencies_ms(hub.arrivals, w0_ns, w1_ns)
        lat_a = np.array(lat)
        own = np.array(corr.own_ms)
        # which receipts had the whole VM stand still between publication and receipt
        mach = probe.attribute(lat_a, t_rx, w0_ns, w1_ns, 10.0)
        rates = np.array([(c1.get(r, 0) - c0.get(r, 0)) / dt for r in c1])
        lost = sum(g1.values()) - sum(g0.values())
        lost_total = sum(g1.values())
        cpu = np.array([(cpu1[p] - cpu0[p]) / dt * 100.0 for p in cpu0])
        fig = {
            "rovers": a.rovers,
            "rate_hz": a.rate,
            "topology": a.topology,
            "window_s": round(dt, 1),
            "startup_s": round(up_s, 1),
            "corr_latency_ms": {
                "n": int(lat_a.size),
                "p50": float(np.percentile(lat_a, 50)),
                "p99": float(np.percentile(lat_a, 99)),
                "max": float(lat_a.max()),
            },
            "corr_own_receipt_ms": {
                "p50": float(np.percentile(own, 50)),
                "p99": float(np.percentile(own, 99)),
            },
            "fix_latency_ms": {
                "p50": float(np.percentile(fix_lat, 50)),
                "p99": float(np.percentile(fix_lat, 99)),
            },
            "fix_rate_hz_per_rover": {
                "mean": float(rates.mean()),
                "min": float(rates.min()),
                "max": float(rates.max()),
            },
            "fixes_per_s_total": float(rates.sum()),
            "fixes_lost_in_window": int(lost),
            "fixes_lost_total": int(lost_total),
            "duplicates": counter.dups,
            "cpu_per_rover_pct": {
                "mean": float(cpu.mean()),
                "median": float(np.median(cpu)),
                "max": float(cpu.max()),
            },
            "cpu_base_pct": (base_cpu1 - base_cpu0) / dt * 100.0,
            "load_avg": os.getloadavg(),
            "floor_ms": floor_fig,
            "machine": mach,
        }
        print(
            f"{a.rovers} rover processes x {a.rate:g} Hz, {a.topology} "
            f"topology, window {dt:.0f} s "
            f"(all up after {up_s:.0f} s; machine shared, 2 cores, loadavg {os.getloadavg()[0]:.1f})"
        )
        cl = fig["corr_latency_ms"]
        print(
            f"correction latency base publish -> receiver: p50 {cl['p50']:.2f} ms, "
            f"p99 {cl['p99']:.2f} ms, max {cl['max']:.1f} ms ({cl['n']} samples)"
        )
        co = fig["corr_own_receipt_ms"]
        print(
            f"(the same corrections at the benchmark's own subscriber: p50 {co['p50']:.2f} ms, "
            f"p99 {co['p99']:.2f} ms)"
        )
        fr = fig["fix_rate_hz_per_rover"]
        print(
            f"fix rate per rover: mean {fr['mean']:.2f} Hz (min {fr['min']:.2f}, max {fr['max']:.2f}); "
            f"total {fig['fixes_per_s_total']:.0f} fixes/s; lost {lost} in window "
            f"({lost_total} since start), duplicates {counter.dups}"
        )
        fl = fig["fix_latency_ms"]
        print(
            f"fix latency rover publish -> subscriber: p50 {fl['p50']:.2f} ms, p99 {fl['p99']:.2f} ms"
        )
        cp = fig["cpu_per_rover_pct"]
        print(
            f"CPU per rover process: mean {cp['mean']:.2f} % of a core (median {cp['median']:.2f}, "
            f"max {cp['max']:.2f}); base {fig['cpu_base_pct']:.2f} %"
        )
        print(describe(mach, 10.0))
        nh = mach["p99_no_vm_pause_ms"]
        print(
            f"receipts >= 10 ms: {mach['late_events']}, of which "
            f"{mach['late_events_with_vm_pause']} had the whole VM stand still between "
            f"publication and receipt; p99 of the receipts with no such pause: "
            + ("n/a" if nh is None else f"{nh:.2f} ms")
        )
        if a.json:
            Path(a.json).write_text(json.dumps(fig, indent=1))
        ok = cl["p99"] < 10.0 and lost_total == 0
        print("PASS" if ok else "FAIL: target p99 < 10 ms and 0 lost fixes")
        return 0 if ok else 1
    finally:
        stop_all(procs)
        log.close()


if __name__ == "__main__":
    sys.exit(main())
