"""The compose services run as written, minus Docker: every navtest service's command line
from compose.yaml is started as a process on this machine, with only the container paths and
the router's address mapped to local ones, behind a Python router running the committed
deploy/router.json5 (TLS, client certificates, the generated ACL). Then each service's own
healthcheck command, mapped the same way, must report healthy, and fixes must reach the
evaluator's identity through the router. Ports 17750-17769."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from navtest.deploy.certs import init_certs
from navtest.deploy.harness import RouterProcess
from navtest.proc import child_env
from navtest.trial import load_trial

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "navtest" / "data" / "demo.toml"
ROUTER_EP = "tls/127.0.0.1:17750"
VIEWER_PORT = 17751
#: the services started (rover-4/5 are the same as rover-1..3; fewer processes on 2 cores)
SERVICES = ("base", "rover-1", "rover-2", "evaluator", "recorder", "viewer")


def _strip(text: str) -> str:
    return "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("//"))


class Mapper:
    """Maps container paths and the router's service name onto this machine."""

    def __init__(self, tmp: Path, certs: Path) -> None:
        self.tmp = tmp
        self.certs = certs
        (tmp / "clients").mkdir()

    def config(self, container_path: str) -> str:
        """A client config of deploy/clients, rewritten for loopback and the test's certs."""
        name = Path(container_path).name
        text = _strip((ROOT / "deploy" / "clients" / name).read_text())
        text = text.replace('"/certs/', f'"{self.certs}/').replace("tls/router:7447", ROUTER_EP)
        out = self.tmp / "clients" / name
        out.write_text(text)
        return str(out)

    def argv(self, argv: list[Any]) -> list[str]:
        out: list[str] = []
        for a in map(str, argv):
            if a.startswith("/deploy/clients/"):
                a = self.config(a)
            elif a == "/etc/navtest/trial.toml":
                a = str(DEMO)
            elif a.startswith("/data/"):
                a = str(self.tmp / a.removeprefix("/data/"))
            elif a == "tls/router:7447":
                a = ROUTER_EP
            elif a == "8080":
                a = str(VIEWER_PORT)
            elif a.startswith("http://127.0.0.1:8080/"):
                a = a.replace(":8080/", f":{VIEWER_PORT}/")
            out.append(a)
        return out


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Mapper, RouterProcess]]:
    tmp = tmp_path_factory.mktemp("compose-run")
    certs = tmp / "certs"
    init_certs(certs, load_trial(DEMO))
    router_cfg = json.loads(
        _strip((ROOT / "deploy" / "router.json5").read_text()).replace('"/certs/', f'"{certs}/')
    )
    router_cfg["listen"]["endpoints"] = [ROUTER_EP]
    m = Mapper(tmp, certs)
    (tmp / "recordings").mkdir()
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())["services"]
    procs: dict[str, subprocess.Popen[bytes]] = {}
    router = RouterProcess(router_cfg, tmp)
    try:
        router.start()
        for name in SERVICES:
            argv = m.argv(compose[name]["command"])
            log = (tmp / f"{name}.log").open("wb")
            procs[name] = subprocess.Popen(
                [sys.executable, "-m", "navtest_cli.main", *argv],
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=tmp,
                env=child_env(),
            )
        yield m, router
        dead = {n: p.returncode for n, p in procs.items() if p.poll() is not None}
        assert not dead, f"services exited early: {dead}"
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        router.stop()


def _health(m: Mapper, service: str, timeout_s: float) -> tuple[int, str]:
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())["services"]
    test = compose[service]["healthcheck"]["test"]
    assert test[:2] == ["CMD", "navtest"]
    argv = m.argv(test[2:])
    deadline = time.monotonic() + timeout_s
    while True:
        p = subprocess.run(
            [sys.executable, "-m", "navtest_cli.main", *argv],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=m.tmp,
        )
        if p.returncode == 0 or time.monotonic() > deadline:
            return p.returncode, p.stdout + p.stderr
        time.sleep(1.0)


@pytest.mark.parametrize("service", SERVICES)
def test_service_runs_and_its_healthcheck_passes(
    stack: tuple[Mapper, RouterProcess], service: str
) -> None:
    m, router = stack
    rc, out = _health(m, service, timeout_s=45)
    log = (m.tmp / f"{service}.log").read_text()[-3000:]
    assert rc == 0, (
        f"{service} unhealthy: {out}\n--- service log:\n{log}\n--- router:\n"
        + (router.log()[-3000:])
    )


def test_no_access_control_denial_for_the_services_own_traffic(
    stack: tuple[Mapper, RouterProcess],
) -> None:
    """The generated ACL lets every service do its job: no denied put/reply/declaration for
    any of them (a denial would mean a missing rule)."""
    _, router = stack
    time.sleep(1.0)
    # actual messages denied: Zenoh logs them against the cached decision ("Using cached
    # result: <zid> is unauthorized to Put (ingress) on KEY"), declarations one by one
    # ("is unauthorized to Declare Subscriber (ingress) on KEY"; the per-key decision table
    # logged when a key is first seen says "Declare/Undeclare ..." and is not a denial)
    denied = [
        ln
        for ln in router.log().splitlines()
        if "(ingress)" in ln
        and (
            ("Using cached result:" in ln and "is unauthorized" in ln)
            or "is unauthorized to Declare Subscriber (ingress)" in ln
            or "is unauthorized to Declare Queryable (ingress)" in ln
        )
    ]
    # what a service tries but is not allowed is a bug in the ACL or in the service: list it
    assert denied == [], "\n".join(denied[:20])
