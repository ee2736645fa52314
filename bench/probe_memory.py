"""Memory probe (issue 21, "each process's memory must stay flat"): a router, a simulated
base, N simulated rovers at 10 Hz and one consumer (or the soak's three), all clients of the router, as in the soak
(tests/test_soak_faults.py) but without faults; the RSS of every process is sampled every
`--every-s` seconds and printed as a curve.

    PYTHONPATH=$PWD python bench/probe_memory.py --consumer record --rovers 20 --seconds 180
    PYTHONPATH=$PWD python bench/probe_memory.py --consumer evaluator --env MALLOC_ARENA_MAX=2

`--consumer`: record | evaluator | viewer (read-only) | none. `--env K=V` (repeatable) goes
into every child's environment (e.g. MALLOC_ARENA_MAX=2, or NAVTEST_MEMDUMP=DIR for the
consumer's tracemalloc/gc dumps: see navtest.proc.memory_dump_from_env). `--json FILE` keeps
the samples. Only processes this script started are stopped, by PID.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "tests"))
from test_reconnect import free_port, listening  # noqa: E402
from test_soak_faults import write_trial  # noqa: E402  (the soak's trial: the probe reproduces it)

from navtest.proc import child_env, wait_until  # noqa: E402


def _rss_kb(pid: int, field: str = "VmRSS") -> int | None:
    """The process's resident set (VmRSS; RssAnon: private, RssShmem: shared memory) in kB."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _kill9(p: subprocess.Popen[bytes]) -> None:
    os.kill(p.pid, signal.SIGKILL)
    p.wait(10)


#: the soak's faults; router_kill9 happens once, midway
FAULTS = ("rover_kill9", "rover_stall", "garbage", "base_kill9", "consumer_kill9", "router_kill9")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--consumer",
        default="record",
        help="record | evaluator | viewer | none, or several joined by commas (the soak's mix: "
        "evaluator,record,viewer)",
    )
    ap.add_argument("--rovers", type=int, default=20)
    ap.add_argument("--per-process", type=int, default=1, help="rovers per rover process (--also)")
    ap.add_argument("--seconds", type=float, default=180.0)
    ap.add_argument("--every-s", type=float, default=2.0)
    ap.add_argument("--env", action="append", default=[], metavar="K=V")
    ap.add_argument("--consumer-env", action="append", default=[], metavar="K=V",
                    help="only in the consumer's environment")  # fmt: skip
    ap.add_argument("--router-cmd", default=None, help="run this instead of `navtest router`"
                    " ({port} is replaced)")  # fmt: skip
    ap.add_argument("--faults", default="", help="comma-separated fault kinds, one every "
                    "--fault-every-s drawn at random (seed 21): " + ",".join(FAULTS))  # fmt: skip
    ap.add_argument("--fault-every-s", type=float, default=5.0)
    ap.add_argument("--json", default=None, metavar="FILE")
    ap.add_argument("--workdir", default=None)
    a = ap.parse_args()

    extra = dict(kv.split("=", 1) for kv in a.env)
    cextra = dict(kv.split("=", 1) for kv in a.consumer_env)
    work = Path(a.workdir or tempfile.mkdtemp(prefix="navtest-probe-"))
    work.mkdir(parents=True, exist_ok=True)
    trial = work / "probe.toml"
    ids = write_trial(trial, a.rovers)
    port = free_port()
    zc = ["--mode", "client", "--no-default-endpoint", "--connect", f"tcp/127.0.0.1:{port}"]
    procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(name: str, argv: list[str], more: dict[str, str] | None = None) -> None:
        env = child_env({**os.environ, "PYTHONUNBUFFERED": "1", **extra, **(more or {})})
        env["XDG_DATA_HOME"] = str(work / "xdg")
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        argvs[name] = (argv, more)
        out = (work / f"{name}.log").open("ab")
        procs[name] = subprocess.Popen(
            argv, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=env
        )

    nav = [sys.executable, "-m", "navtest_cli.main"]
    t = str(trial)
    argvs: dict[str, tuple[list[str], dict[str, str] | None]] = {}

    def start_router() -> bool:
        if a.router_cmd:
            start("router", a.router_cmd.format(port=port).split())
        else:
            start("router", [*nav, "router", "--no-acl-log", "--listen", f"tcp/127.0.0.1:{port}"])
        return wait_until(lambda: listening(port), 20)

    if not start_router():
        print("router did not listen", file=sys.stderr)
        procs["router"].kill()
        return 1
    consumers = [c for c in a.consumer.split(",") if c != "none"]
    if set(consumers) - {"record", "evaluator", "viewer"}:
        ap.error(f"--consumer {a.consumer!r}: expected record, evaluator, viewer or none")
    if "record" in consumers:
        start("record", [*nav, "record", "--trial", t, "-o", str(work / "probe.mcap"), *zc], cextra)
    if "evaluator" in consumers:
        start("evaluator", [*nav, "evaluator", "--trial", t, "--out", str(work / "reports"),
                            "--state", str(work / "evaluator.state"), *zc], cextra)  # fmt: skip
    if "viewer" in consumers:
        start("viewer", [*nav, "viewer", "--trial", t, "--port", str(free_port()),
                         "--read-only", *zc], cextra)  # fmt: skip
    start("base", [*nav, "base", "--trial", t, *zc])
    for i in range(0, len(ids), a.per_process):
        group = ids[i : i + a.per_process]
        also = [x for r in group[1:] for x in ("--also", r)]
        start(group[0], [*nav, "rover", "--sim", "--id", group[0], *also, "--trial", t,
                         "--journal", str(work / "journal"), *zc])  # fmt: skip

    series: dict[str, list[tuple[float, int]]] = {k: [] for k in procs}
    split: dict[str, tuple[int, int]] = {}  # latest (RssAnon, RssShmem) kB
    kinds = [k for k in a.faults.split(",") if k]
    bad = set(kinds) - set(FAULTS)
    if bad:
        ap.error(f"--faults: unknown {sorted(bad)}")
    rng = random.Random(21)
    faults: dict[str, int] = {}
    router_done = "router_kill9" not in kinds
    every = [k for k in kinds if k != "router_kill9"]
    # consumer_kill9 kills the evaluator when there is one (as the soak does), else the first
    consumer = "evaluator" if "evaluator" in consumers else (consumers or [None])[0]
    z = None
    if "garbage" in kinds:
        import zenoh

        zcfg = zenoh.Config()
        zcfg.insert_json5("mode", '"client"')
        zcfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        zcfg.insert_json5("scouting/multicast/enabled", "false")
        z = zenoh.open(zcfg)
    t0 = time.monotonic()
    next_fault = t0 + a.fault_every_s
    try:
        while (now := time.monotonic() - t0) < a.seconds:
            if not router_done and now >= a.seconds / 2:
                router_done = True
                _kill9(procs["router"])
                time.sleep(2.0)
                start_router()
                faults["router_kill9"] = 1
            elif every and time.monotonic() >= next_fault:
                next_fault = time.monotonic() + a.fault_every_s
                kind = rng.choice(every)
                r = rng.choice([n for n in procs if n in ids])
                victim = {"rover_kill9": r, "base_kill9": "base", "consumer_kill9": consumer}
                if kind in victim and victim[kind] is not None:
                    name = str(victim[kind])
                    argv, more = argvs[name]
                    _kill9(procs[name])
                    start(name, argv, more)
                elif kind == "rover_stall":
                    os.kill(procs[r].pid, signal.SIGSTOP)
                    time.sleep(2.0)
                    os.kill(procs[r].pid, signal.SIGCONT)
                elif kind == "garbage" and z is not None:
                    z.put(f"navtest/soak/rover/{r}/fix", b"\xc1 not msgpack")
                    z.put(f"navtest/soak/rover/{r}/fix", msgpack.packb({"type": "fix", "v": 1}))
                    z.put("navtest/soak/base/b1/rtcm", b"\xd3\x00\x05garbage")
                faults[kind] = faults.get(kind, 0) + 1
            for name, p in procs.items():
                kb = _rss_kb(p.pid) if p.poll() is None else None
                if kb is not None:
                    series[name].append((round(now, 1), kb))
                    split[name] = (_rss_kb(p.pid, "RssAnon") or 0, _rss_kb(p.pid, "RssShmem") or 0)
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                print(f"died: {dead} (logs in {work})", file=sys.stderr)
                break
            time.sleep(max(0.0, a.every_s - (time.monotonic() - t0 - now)))
    finally:
        if z is not None:
            z.close()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)

    def mb(kb: int) -> float:
        return round(kb / 1024, 1)

    print(f"faults: {faults}")
    print(f"probe: consumer={a.consumer} rovers={a.rovers} per_process={a.per_process} "
          f"seconds={a.seconds:.0f} env={extra} consumer_env={cextra} work={work}")  # fmt: skip
    rov = [n for n in series if n in ids]
    shown = [n for n in series if n not in ids] + rov[:2]
    print(
        f"{'process':>10} {'first':>7} {'mid':>7} {'last':>7} {'peak':>7}  (MB; last = anon + shmem)"
    )
    for name in shown:
        v = [kb for _t, kb in series[name]]
        if v:
            anon, shm = split.get(name, (0, 0))
            print(f"{name:>10} {mb(v[0]):7.1f} {mb(v[len(v) // 2]):7.1f} {mb(v[-1]):7.1f} "
                  f"{mb(max(v)):7.1f}  ({mb(anon)} + {mb(shm)})")  # fmt: skip
    if rov:
        lasts = sorted(mb(series[n][-1][1]) for n in rov if series[n])
        med = lasts[len(lasts) // 2]
        print(f"{'rovers':>10} last MB min/median/max {lasts[0]}/{med}/{lasts[-1]}")
    step = max(1, round(20.0 / a.every_s))
    for name in (n for n in series if n not in ids):
        curve = " ".join(f"{mb(kb):.0f}" for _t, kb in series[name][::step])
        print(f"curve {name} (MB every {step * a.every_s:.0f} s): {curve}")
    if a.json:
        Path(a.json).write_text(json.dumps({"args": vars(a), "series": series}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
