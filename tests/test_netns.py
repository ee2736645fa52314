"""Multi-host trial in Linux network namespaces: the router, the base, two rovers and the
evaluator each on its own "host" (namespace, own address on 10.251.0.0/24, one veth to a
bridge that lives in a switch namespace of its own, so the host's interfaces are never
touched), all linked by TLS with client certificates through a Python router enforcing the
generated ACL. The real navtest processes run; probes (Zenoh clients with the hosts' own
credentials) time what arrives where.

Phases: baseline; rover r1's link down for 30 s then up; 10 % random packet loss on rover r2's
link (nftables `numgen random mod 100 < 10 drop`; this kernel has no netem). Each phase
reports correction latency (base publish -> rover host) and fix delivery (rover -> evaluator
host): the numbers go to test-artifacts/netns-report.json and the test output.

Needs root, `ip` (iproute2) and, for the loss phase, `nft`; skipped with the reason otherwise.
Namespaces are `ntst-<pid>-*` and are deleted in teardown, even on failure; stale ones from a
killed run (their pid gone) are removed first."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from navtest.deploy.certs import init_certs
from navtest.deploy.harness import RouterProcess
from navtest.deploy.router import client_config_dict, router_config_dict
from navtest.proc import child_env
from navtest.trial import load_trial

pytestmark = [pytest.mark.slow, pytest.mark.netns, pytest.mark.timeout(420)]

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "navtest" / "data" / "demo.toml"
ARTIFACTS = ROOT / "test-artifacts"
PREFIX = f"ntst-{os.getpid()}"
SUBNET = "10.251.0"
HOSTS = {"router": 1, "base": 2, "r1": 11, "r2": 12, "eval": 20}
ROUTER_EP = f"tls/{SUBNET}.1:7447"
BASELINE_S = 12.0
OUTAGE_S = 30.0
RECOVER_S = 15.0
LOSS_S = 25.0

PROBE = r"""
import json, sys, threading, time, signal
import msgpack, zenoh
cfg, out, *keys = sys.argv[1:]
conf = zenoh.Config.from_file(cfg)
s = zenoh.open(conf)
lock = threading.Lock()
f = open(out, "a", buffering=1)
def cb(sample):
    t_rx = time.time_ns()
    try:
        d = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
    except Exception:
        return
    rec = {"key": str(sample.key_expr), "type": d.get("type"), "t_rx": t_rx,
           "t_pub": d.get("t_pub_ns"), "seq": d.get("seq"), "q": d.get("quality"),
           "pub": d.get("fixes_published"), "last_seq": d.get("last_seq"),
           "state": d.get("state"), "run": d.get("run")}
    with lock:
        f.write(json.dumps(rec) + "\n")
subs = [s.declare_subscriber(k, cb) for k in keys]
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *a: stop.set())
signal.signal(signal.SIGTERM, lambda *a: stop.set())
print("probe ready", flush=True)
stop.wait()
s.close()
"""


def _run(*cmd: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, check=check, timeout=30)


def _ns(name: str) -> str:
    return f"{PREFIX}-{name}"


def _remove_stale_namespaces() -> None:
    """Delete `ntst-<pid>-*` namespaces left by a run that was killed (its pid is gone)."""
    out = _run("ip", "netns", "list", check=False).stdout
    for line in out.splitlines():
        name = line.split()[0] if line.split() else ""
        parts = name.split("-")
        stale = len(parts) >= 3 and parts[0] == "ntst" and parts[1].isdigit()
        if stale and not Path(f"/proc/{parts[1]}").exists():
            _run("ip", "netns", "del", name, check=False)


@dataclass
class Topology:
    tmp: Path
    namespaces: list[str] = field(default_factory=list)
    procs: dict[str, subprocess.Popen[str]] = field(default_factory=dict)
    logs: dict[str, Path] = field(default_factory=dict)
    router: RouterProcess | None = None
    marks: dict[str, int] = field(default_factory=dict)

    def addr(self, host: str) -> str:
        return f"{SUBNET}.{HOSTS[host]}"

    def build(self) -> None:
        sw = _ns("sw")
        for n in (sw, *(_ns(h) for h in HOSTS)):
            _run("ip", "netns", "add", n)
            self.namespaces.append(n)
            _run("ip", "-n", n, "link", "set", "lo", "up")
        _run("ip", "-n", sw, "link", "add", "br0", "type", "bridge")
        _run("ip", "-n", sw, "link", "set", "br0", "up")
        for i, h in enumerate(HOSTS):
            # created inside the switch namespace with its peer straight in the host's: the
            # root namespace never sees these interfaces
            port = f"p{i}"
            _run(
                "ip",
                "-n",
                sw,
                "link",
                "add",
                port,
                "type",
                "veth",
                "peer",
                "name",
                "eth0",
                "netns",
                _ns(h),
            )
            _run("ip", "-n", sw, "link", "set", port, "master", "br0")
            _run("ip", "-n", sw, "link", "set", port, "up")
            _run("ip", "-n", _ns(h), "addr", "add", f"{self.addr(h)}/24", "dev", "eth0")
            _run("ip", "-n", _ns(h), "link", "set", "eth0", "up")

    def port_of(self, host: str) -> str:
        return f"p{list(HOSTS).index(host)}"

    def spawn(self, name: str, host: str, argv: list[str]) -> subprocess.Popen[str]:
        log = self.tmp / f"{name}.log"
        self.logs[name] = log
        p = subprocess.Popen(
            ["ip", "netns", "exec", _ns(host), *argv],
            stdout=log.open("w"),
            stderr=subprocess.STDOUT,
            text=True,
            cwd=self.tmp,
            env=child_env(),
        )
        self.procs[name] = p
        return p

    def navtest(self, name: str, host: str, args: list[str]) -> None:
        self.spawn(name, host, [sys.executable, "-m", "navtest_cli.main", *args])

    def client_cfg(self, cid: str) -> Path:
        cfg = client_config_dict(cid, connect=[ROUTER_EP], cert_dir=str(self.tmp / "certs"))
        cfg["connect"]["timeout_ms"] = -1
        cfg["connect"]["exit_on_failure"] = False
        p = self.tmp / f"{cid}.json5"
        p.write_text(json.dumps(cfg))
        return p

    def probe(self, name: str, host: str, cid: str, *keys: str) -> Path:
        script = self.tmp / "probe.py"
        script.write_text(PROBE)
        out = self.tmp / f"{name}.jsonl"
        self.spawn(
            name, host, [sys.executable, str(script), str(self.client_cfg(cid)), str(out), *keys]
        )
        return out

    def teardown(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 10
        for p in self.procs.values():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        if self.router is not None:
            self.router.stop()
        for n in reversed(self.namespaces):
            _run("ip", "netns", "del", n, check=False)


def _read(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut by the probe's exit
    return out


def _pct(vals: list[float], q: float) -> float | None:
    if not vals:
        return None
    s = sorted(vals)
    return round(s[min(len(s) - 1, int(q * len(s)))], 2)


def _latency_ms(recs: list[dict[str, Any]], t0: int, t1: int) -> dict[str, Any]:
    lat = [(r["t_rx"] - r["t_pub"]) / 1e6 for r in recs if t0 <= r["t_rx"] < t1 and r["t_pub"]]
    return {
        "n": len(lat),
        "p50_ms": _pct(lat, 0.5),
        "p99_ms": _pct(lat, 0.99),
        "max_ms": _pct(lat, 1.0),
    }


def _fixes(recs: list[dict[str, Any]], rover: str) -> list[dict[str, Any]]:
    k = f"navtest/demo/rover/{rover}/fix"
    return [r for r in recs if r["key"] == k and r["type"] == "fix"]


def _delivery(recs: list[dict[str, Any]], rover: str, t0: int, t1: int) -> dict[str, Any]:
    """Fixes of `rover` published in [t0, t1) (by their publish time) that reached the
    evaluator host, judged by sequence numbers: the span between the first and last seq seen
    around the window, how many of them arrived, duplicates."""
    fx = _fixes(recs, rover)
    window = [r for r in fx if t0 <= r["t_pub"] < t1]
    if not window:
        return {"received": 0, "expected": None, "lost": None, "duplicates": 0}
    seqs = [r["seq"] for r in window]
    lo, hi = min(seqs), max(seqs)
    uniq = set(seqs)
    lat = [(r["t_rx"] - r["t_pub"]) / 1e6 for r in window]
    return {
        "received": len(uniq),
        "expected": hi - lo + 1,
        "lost": hi - lo + 1 - len(uniq),
        "duplicates": len(seqs) - len(uniq),
        "p50_ms": _pct(lat, 0.5),
        "p99_ms": _pct(lat, 0.99),
        "max_ms": _pct(lat, 1.0),
    }


@pytest.fixture(scope="module")
def topo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Topology]:
    if os.geteuid() != 0:
        pytest.skip("multi-host tests need root to create network namespaces")
    if shutil.which("ip") is None:
        pytest.skip("`ip` (iproute2) not installed: apt-get install iproute2")
    _remove_stale_namespaces()
    probe = _run("ip", "netns", "add", f"{PREFIX}-probe", check=False)
    if probe.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {probe.stderr.strip()}")
    _run("ip", "netns", "del", f"{PREFIX}-probe", check=False)

    tmp = tmp_path_factory.mktemp("netns")
    t = Topology(tmp)
    try:
        t.build()
        trial = load_trial(DEMO)
        init_certs(tmp / "certs", trial, router_ips=("127.0.0.1", t.addr("router")))
        cfg = router_config_dict(
            trial,
            listen=[f"tls/{t.addr('router')}:7447"],
            cert_dir=str(tmp / "certs"),
            rest_http_port=None,
        )
        t.router = RouterProcess(
            cfg, tmp, prefix=["ip", "netns", "exec", _ns("router")], ready_timeout_s=30
        ).start()
        common = [
            "--trial",
            str(DEMO),
            "--mode",
            "client",
            "--connect",
            ROUTER_EP,
            "--no-default-endpoint",
        ]
        t.probe(
            "probe-eval",
            "eval",
            "evaluator",
            "navtest/demo/rover/*/fix",
            "navtest/demo/rover/*/status",
            "navtest/demo/eval/*/live",
        )
        t.probe("probe-r1", "r1", "r1", "navtest/demo/base/*/rtcm")
        t.probe("probe-r2", "r2", "r2", "navtest/demo/base/*/rtcm")
        t.navtest(
            "evaluator",
            "eval",
            [
                "evaluator",
                *common,
                "--id",
                "evaluator",
                "--out",
                str(tmp / "reports"),
                "--zenoh-config",
                str(t.client_cfg("evaluator")),
            ],
        )
        t.navtest(
            "base",
            "base",
            [
                "base",
                *common,
                "--id",
                "base1",
                "--sim",
                "--zenoh-config",
                str(t.client_cfg("base1")),
            ],
        )
        for r in ("r1", "r2"):
            t.navtest(
                r,
                r,
                [
                    "rover",
                    *common,
                    "--id",
                    r,
                    "--sim",
                    "--journal",
                    str(tmp / "journal" / r),
                    "--zenoh-config",
                    str(t.client_cfg(r)),
                ],
            )
        yield t
    finally:
        logs = {n: p.read_text()[-3000:] for n, p in t.logs.items() if p.exists()}
        t.teardown()
        if t.router is not None:
            logs["router"] = t.router.log()[-6000:]
        (ARTIFACTS).mkdir(exist_ok=True)
        (ARTIFACTS / "netns-logs.json").write_text(json.dumps(logs, indent=1))
        left = [
            n
            for n in _run("ip", "netns", "list", check=False).stdout.split()
            if n.startswith(PREFIX)
        ]
        assert not left, f"namespaces left behind: {left}"


def _wait_fixes(t: Topology, rovers: tuple[str, ...], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        recs = _read(t.tmp / "probe-eval.jsonl")
        if all(_fixes(recs, r) for r in rovers):
            return
        dead = {n: p.returncode for n, p in t.procs.items() if p.poll() is not None}
        if dead:
            logs = {n: t.logs[n].read_text()[-2000:] for n in dead}
            pytest.fail(f"processes exited {dead}:\n{json.dumps(logs, indent=1)}")
        time.sleep(0.5)
    pytest.fail(
        "no fixes from every rover at the evaluator host within "
        f"{timeout_s} s; router log:\n{t.router.log()[-3000:] if t.router else ''}"
    )


REPORT: dict[str, Any] = {}


def _phase_report(t: Topology, name: str, t0: int, t1: int) -> dict[str, Any]:
    ev = _read(t.tmp / "probe-eval.jsonl")
    rep = {
        "duration_s": round((t1 - t0) / 1e9, 1),
        "correction_latency_to_r1_host": _latency_ms(_read(t.tmp / "probe-r1.jsonl"), t0, t1),
        "correction_latency_to_r2_host": _latency_ms(_read(t.tmp / "probe-r2.jsonl"), t0, t1),
        "fixes_r1_at_evaluator_host": _delivery(ev, "r1", t0, t1),
        "fixes_r2_at_evaluator_host": _delivery(ev, "r2", t0, t1),
    }
    REPORT[name] = rep
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "netns-report.json").write_text(json.dumps(REPORT, indent=2))
    print(f"\n== {name}\n{json.dumps(rep, indent=1)}")
    return rep


def test_trial_works_across_hosts(topo: Topology) -> None:
    _wait_fixes(topo, ("r1", "r2"), timeout_s=60)
    time.sleep(2)  # past start-up transients
    t0 = time.time_ns()
    time.sleep(BASELINE_S)
    t1 = time.time_ns()
    topo.marks["baseline_end"] = t1
    rep = _phase_report(topo, "baseline", t0, t1)
    for r in ("r1", "r2"):
        d = rep[f"fixes_{r}_at_evaluator_host"]
        assert d["received"] >= 0.8 * BASELINE_S * 5 * 0.9, d  # 5 Hz sim, generous
        assert d["lost"] == 0, d
        c = rep[f"correction_latency_to_{r}_host"]
        assert c["n"] >= BASELINE_S * 0.5, c
        assert c["p99_ms"] is not None and c["p99_ms"] < 200, c
    ev = _read(topo.tmp / "probe-eval.jsonl")
    live = {r["key"] for r in ev if r["type"] == "live"}
    assert {"navtest/demo/eval/r1/live", "navtest/demo/eval/r2/live"} <= live, live
    assert topo.router is not None
    for who in ("r1", "r2", "base1", "evaluator"):
        assert topo.router.wait_for_log("link up", f"as '{who}'"), who


def test_rover_link_down_30s_and_restore(topo: Topology) -> None:
    assert "baseline_end" in topo.marks, "runs after the baseline"
    sw, port = _ns("sw"), topo.port_of("r1")
    t_down = time.time_ns()
    _run("ip", "-n", sw, "link", "set", port, "down")
    try:
        time.sleep(OUTAGE_S)
    finally:
        _run("ip", "-n", sw, "link", "set", port, "up")
    t_up = time.time_ns()
    deadline = time.monotonic() + 45
    first_after: int | None = None
    while time.monotonic() < deadline:
        after = [r for r in _fixes(_read(topo.tmp / "probe-eval.jsonl"), "r1") if r["t_rx"] > t_up]
        if after:
            first_after = min(r["t_rx"] for r in after)
            break
        time.sleep(0.25)
    assert first_after is not None, "rover r1 never came back after its link was restored"
    time.sleep(RECOVER_S)
    t_end = time.time_ns()
    out = _phase_report(topo, "r1_link_down_30s", t_down, t_up)
    rec = _phase_report(topo, "r1_after_restore", t_up, t_end)
    ev = _read(topo.tmp / "probe-eval.jsonl")
    r1_during = [r for r in _fixes(ev, "r1") if t_down + 2e9 < r["t_rx"] < t_up]
    r2 = out["fixes_r2_at_evaluator_host"]
    REPORT["r1_link_down_30s"]["r1_reconnect_s"] = round((first_after - t_up) / 1e9, 2)
    REPORT["r1_link_down_30s"]["r1_fixes_received_while_down"] = len(r1_during)
    seq_before = [r["seq"] for r in _fixes(ev, "r1") if r["t_rx"] < t_down]
    seq_after = [r["seq"] for r in _fixes(ev, "r1") if r["t_rx"] > t_up]
    gap = (min(seq_after) - max(seq_before) - 1) if seq_before and seq_after else None
    REPORT["r1_link_down_30s"]["r1_seq_gap_fixes"] = gap
    (ARTIFACTS / "netns-report.json").write_text(json.dumps(REPORT, indent=2))
    print(f"r1 reconnect {REPORT['r1_link_down_30s']['r1_reconnect_s']} s, seq gap {gap}")
    assert r1_during == [], "fixes cannot cross a link that is down"
    # the other rover is not disturbed by r1's outage
    assert r2["lost"] == 0 and r2["received"] >= OUTAGE_S * 5 * 0.8, r2
    assert rec["fixes_r1_at_evaluator_host"]["received"] >= RECOVER_S * 5 * 0.6, rec
    assert topo.router is not None
    assert topo.router.wait_for_log("link down", "as 'r1'"), "router did not log r1's link loss"


def test_random_loss_10pct_on_rover_link(topo: Topology) -> None:
    if shutil.which("nft") is None:
        pytest.skip("nft (nftables) not installed: apt-get install nftables")
    ns = _ns("r2")
    rules = (
        "table inet ntst_loss {\n"
        " chain in { type filter hook input priority 0; policy accept;"
        ' iifname "eth0" numgen random mod 100 < 10 drop; }\n'
        " chain out { type filter hook output priority 0; policy accept;"
        ' oifname "eth0" numgen random mod 100 < 10 drop; }\n'
        "}\n"
    )
    p = subprocess.run(
        ["ip", "netns", "exec", ns, "nft", "-f", "-"],
        input=rules,
        capture_output=True,
        text=True,
        timeout=30,
    )
    if p.returncode != 0:
        pytest.skip(f"nftables rule refused: {p.stderr.strip()}")
    # the loss is real: ping the router through the lossy link
    ping = _run(
        "ip",
        "netns",
        "exec",
        ns,
        "ping",
        "-q",
        "-c",
        "100",
        "-i",
        "0.01",
        "-W",
        "1",
        topo.addr("router"),
        check=False,
    )
    t0 = time.time_ns()
    try:
        time.sleep(LOSS_S)
    finally:
        t1 = time.time_ns()
        _run("ip", "netns", "exec", ns, "nft", "delete", "table", "inet", "ntst_loss", check=False)
    time.sleep(3)  # let retransmissions land
    rep = _phase_report(topo, "r2_random_loss_10pct", t0, t1)
    summary = [ln for ln in ping.stdout.splitlines() if "packet loss" in ln]
    REPORT["r2_random_loss_10pct"]["ping_router_from_r2"] = summary[0] if summary else ping.stderr
    (ARTIFACTS / "netns-report.json").write_text(json.dumps(REPORT, indent=2))
    d = rep["fixes_r2_at_evaluator_host"]
    # fixes are reliable (TCP under TLS, BLOCK): loss costs latency, not data
    assert d["received"] >= LOSS_S * 5 * 0.8 and d["lost"] == 0, d
    c = rep["correction_latency_to_r2_host"]
    assert c["n"] >= LOSS_S * 0.5, c
