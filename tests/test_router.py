"""`navtest router` with the field security on: a real router subprocess configured like the
compose router (TLS + mutual TLS + the generated ACL, or username/password), certificates from
`navtest certs init` in a temporary directory, and Zenoh clients in the test standing in for
the rovers, the evaluator and the viewer. Every attack is checked on the receiving side (what
never arrives) and in the router's own log. Ports 17700-17719."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from navtest import keys, schema
from navtest.deploy.certs import init_certs
from navtest.deploy.harness import RouterProcess
from navtest.deploy.router import (
    client_config_dict,
    router_config_dict,
    router_session_config,
    write_passwords,
)
from navtest.trial import load_trial
from navtest.zconf import ZenohOptions

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "navtest" / "data" / "demo.toml"
TLS_EP = "tls/127.0.0.1:17701"
USRPWD_EP = "tcp/127.0.0.1:17702"


def _fix(rover: str, seq: int) -> bytes:
    now = time.time_ns()
    return schema.Fix(
        rover=rover,
        seq=seq,
        t_gnss_ns=now,
        t_pub_ns=now,
        lat_deg=41.76,
        lon_deg=123.42,
        h_m=40.0,
        quality=4,
    ).encode()


class Inbox:
    """A subscriber's received (key, payload) pairs, thread-safe."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, s: Any) -> None:
        with self._lock:
            self.items.append((str(s.key_expr), s.payload.to_bytes()))

    def keys(self) -> list[str]:
        with self._lock:
            return [k for k, _ in self.items]

    def wait(self, n: int, timeout_s: float = 15.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.items) >= n:
                    return True
            time.sleep(0.02)
        return False


def _zid_of(router: RouterProcess, ident: str) -> str:
    """The zid of the latest link the router logged as authenticated as `ident`."""
    assert router.wait_for_log("link up", f"as {ident!r}"), router.log()
    lines = [ln for ln in router.log().splitlines() if "link up" in ln and f"as {ident!r}" in ln]
    return lines[-1].rsplit("(zid ", 1)[1].rstrip(")")


def _denied(router: RouterProcess, zid: str, what: str) -> str | None:
    """The router's log line for an actual message of `zid` denied (`what`, e.g.
    "Put (ingress) on KEY"): Zenoh logs each denied message against its cached decision."""
    return router.wait_for_log(f"Using cached result: {zid} is unauthorized to {what}")


def _matched(*pubs: Any, timeout_s: float = 10.0) -> None:
    """Wait until the router has announced a matching subscriber to every publisher (on a
    loaded machine that takes longer than any fixed sleep); fails the test otherwise."""
    deadline = time.monotonic() + timeout_s
    while not all(p.matching_status for p in pubs):
        assert time.monotonic() < deadline, "subscriptions never reached the publishers"
        time.sleep(0.05)


def _open(cfg: dict[str, Any]) -> Any:
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    init_certs(d, load_trial(DEMO))
    return d


@pytest.fixture(scope="module")
def tls_router(pki: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[RouterProcess]:
    trial = load_trial(DEMO)
    cfg = router_config_dict(trial, listen=[TLS_EP], cert_dir=str(pki), rest_http_port=None)
    r = RouterProcess(cfg, tmp_path_factory.mktemp("router"))
    with r:
        yield r


def _client(pki: Path, cid: str) -> Any:
    return _open(client_config_dict(cid, connect=[TLS_EP], cert_dir=str(pki)))


def test_rovers_deliver_and_impostor_with_r2_cert_cannot_publish_as_r1(
    pki: Path, tls_router: RouterProcess
) -> None:
    ev = _client(pki, "evaluator")
    inbox = Inbox()
    sub = ev.declare_subscriber(keys.rover_fix("demo"), inbox)
    r1 = _client(pki, "r1")
    imp = _client(pki, "r2")  # holds r2's certificate
    try:
        p_r1 = r1.declare_publisher(keys.rover_fix("demo", "r1"))
        p_fake = imp.declare_publisher(keys.rover_fix("demo", "r1"))
        p_r2 = imp.declare_publisher(keys.rover_fix("demo", "r2"))
        # (the impostor's publisher matches too: it may learn of subscriptions, not write)
        _matched(p_r1, p_r2, p_fake)
        for i in range(20):
            p_fake.put(b"IMPOSTOR" + _fix("r1", 1000 + i))
            imp.put(keys.rover_fix("demo", "r1"), b"IMPOSTOR" + _fix("r1", 2000 + i))
            p_r1.put(_fix("r1", i))
            p_r2.put(_fix("r2", i))
        assert inbox.wait(40), f"legitimate fixes missing: got {len(inbox.items)} of 40"
        time.sleep(0.3)
        payloads = [p for _, p in inbox.items]
        assert not [p for p in payloads if p.startswith(b"IMPOSTOR")], "impostor got through"
        r1_fixes = [schema.decode(p, schema.Fix) for k, p in inbox.items if k.endswith("r1/fix")]
        assert [f.seq for f in r1_fixes] == list(range(20))
        assert inbox.keys().count(keys.rover_fix("demo", "r2")) == 20
        # the router logs each link with the identity it authenticated, then the decision
        # for that identity and key, then every denied message by the link's zid
        zid = _zid_of(tls_router, "r2")
        assert tls_router.wait_for_log(
            f"{zid} on ",
            "CertCommonName(r2)",
            "unauthorized to Put (ingress) on navtest/demo/rover/r1/fix",
        ), tls_router.log()
        line = _denied(tls_router, zid, "Put (ingress) on navtest/demo/rover/r1/fix")
        assert line, "no router log line for the impostor's denied put:\n" + tls_router.log()
        assert not _denied(tls_router, zid, "Put (ingress) on navtest/demo/rover/r2/fix")
    finally:
        sub.undeclare()
        for s in (imp, r1, ev):
            s.close()


def test_viewer_may_send_control_but_cannot_publish_fixes(
    pki: Path, tls_router: RouterProcess
) -> None:
    ev = _client(pki, "evaluator")
    fixes, controls = Inbox(), Inbox()
    s1 = ev.declare_subscriber(keys.rover_fix("demo"), fixes)
    s2 = ev.declare_subscriber(keys.control_all("demo"), controls)
    viewer = _client(pki, "viewer")
    try:
        p_fix = viewer.declare_publisher(keys.rover_fix("demo", "r3"))
        p_ctl = viewer.declare_publisher(keys.control("demo", "r3"))
        _matched(p_ctl, p_fix)
        ctl = schema.Control(rover="r3", action="stop", t_pub_ns=time.time_ns(), sender="viewer")
        for i in range(5):
            p_fix.put(_fix("r3", i))
            p_ctl.put(ctl.encode())
        assert controls.wait(5, timeout_s=15.0), (
            "the viewer's control messages must reach the evaluator"
        )
        time.sleep(0.3)
        assert fixes.items == [], "a viewer must not be able to publish fixes"
        zid = _zid_of(tls_router, "viewer")
        assert _denied(tls_router, zid, "Put (ingress) on navtest/demo/rover/r3/fix"), (
            tls_router.log()
        )
    finally:
        s1.undeclare()
        s2.undeclare()
        viewer.close()
        ev.close()


def test_client_without_certificate_cannot_connect(pki: Path, tls_router: RouterProcess) -> None:
    cfg = client_config_dict("r4", connect=[TLS_EP], cert_dir=str(pki))
    tls = cfg["transport"]["link"]["tls"]
    del tls["connect_certificate"], tls["connect_private_key"]
    tls["enable_mtls"] = False
    with pytest.raises(Exception, match="Unable to connect"):
        _open(cfg)
    assert tls_router.wait_for_log("zenoh_link_tls", "peer sent no certificates"), tls_router.log()


def test_client_with_certificate_of_another_ca_is_refused(
    pki: Path, tls_router: RouterProcess, tmp_path: Path
) -> None:
    rogue = tmp_path / "rogue"
    init_certs(rogue, load_trial(DEMO))  # same CNs, different CA
    cfg = client_config_dict("r1", connect=[TLS_EP], cert_dir=str(rogue))
    # trust the real router (so the client side completes) but present the rogue cert
    cfg["transport"]["link"]["tls"]["root_ca_certificate"] = str(pki / "ca.pem")
    with pytest.raises(Exception, match="Unable to connect"):
        _open(cfg)
    # both CAs are named "navtest private CA": rustls finds the issuer by name, then the
    # signature check fails
    assert tls_router.wait_for_log("zenoh_link_tls", "invalid peer certificate"), tls_router.log()


def test_plain_tcp_is_not_served_by_the_tls_router(pki: Path, tls_router: RouterProcess) -> None:
    cfg: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": [TLS_EP.replace("tls/", "tcp/")], "timeout_ms": 2000},
        "scouting": {"multicast": {"enabled": False}},
    }
    with pytest.raises(Exception, match="Unable to connect"):
        _open(cfg)


def test_wrong_password_is_refused(tmp_path: Path) -> None:
    trial = load_trial(DEMO)
    dictionary = tmp_path / "passwords.txt"
    pw = write_passwords(dictionary, ["r1", "evaluator"])
    assert dictionary.stat().st_mode & 0o077 == 0
    cfg = router_config_dict(
        trial,
        listen=[USRPWD_EP],
        auth="usrpwd",
        dictionary_file=str(dictionary),
        rest_http_port=None,
    )
    with RouterProcess(cfg, tmp_path) as router:
        bad = client_config_dict("r1", connect=[USRPWD_EP], auth="usrpwd", password="guess")
        with pytest.raises(Exception, match="Unable to connect"):
            _open(bad)
        assert router.wait_for_log("UsrPwd", "Invalid password"), router.log()
        # and the right password works, with the ACL applied to the username
        ev = _open(
            client_config_dict(
                "evaluator", connect=[USRPWD_EP], auth="usrpwd", password=pw["evaluator"]
            )
        )
        r1 = _open(client_config_dict("r1", connect=[USRPWD_EP], auth="usrpwd", password=pw["r1"]))
        try:
            inbox = Inbox()
            sub = ev.declare_subscriber(keys.rover_fix("demo"), inbox)
            p1 = r1.declare_publisher(keys.rover_fix("demo", "r1"))
            p2 = r1.declare_publisher(keys.rover_fix("demo", "r2"))
            _matched(p1)
            for i in range(5):
                p1.put(_fix("r1", i))
                p2.put(_fix("r2", i))
            assert inbox.wait(5, timeout_s=15.0), (
                "nothing from r1; router log:\n" + router.log()[-4000:]
            )
            time.sleep(0.3)
            assert set(inbox.keys()) == {keys.rover_fix("demo", "r1")}
            assert router.wait_for_log("Username(r1)", "unauthorized to Put (ingress)"), (
                router.log()
            )
            # a usrpwd link carries no certificate identity: the ACL's decision line ties the
            # zid to the username
            line = router.wait_for_log("+Username(r1)+", "unauthorized to Put (ingress)")
            assert line
            zid = line.split("access_control: ", 1)[1].split()[0]
            assert _denied(router, zid, "Put (ingress) on navtest/demo/rover/r2/fix"), router.log()
            sub.undeclare()
        finally:
            r1.close()
            ev.close()


def test_router_stops_cleanly_on_sigint(pki: Path, tmp_path: Path) -> None:
    trial = load_trial(DEMO)
    ep = "tls/127.0.0.1:17703"
    cfg = router_config_dict(trial, listen=[ep], cert_dir=str(pki), rest_http_port=None)
    r = RouterProcess(cfg, tmp_path).start()
    try:
        s = _open(client_config_dict("r5", connect=[ep], cert_dir=str(pki)))
        assert r.wait_for_log("link up", "as 'r5'"), r.log()
        s.close()
        assert r.wait_for_log("link down", "as 'r5'"), r.log()
    finally:
        rc = r.stop()
    assert rc == 0, r.log()
    assert "router stopped" in r.log()


def test_router_defaults_to_loopback_only() -> None:
    conf = router_session_config(ZenohOptions(mode="router"))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_router_acl_file_is_applied(pki: Path, tmp_path: Path) -> None:
    """`navtest router --acl FILE` (a file written by `navtest acl`) replaces the ACL."""
    from navtest_cli.main import main

    acl_file = tmp_path / "acl.json5"
    assert main(["acl", str(DEMO), "-o", str(acl_file)]) == 0
    conf = router_session_config(ZenohOptions(mode="router"), acl_file=str(acl_file))
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert any(r["id"] == "r1.publish-delivery" for r in acl["rules"])


def test_committed_compose_router_config_runs_in_the_python_router(
    pki: Path, tmp_path: Path
) -> None:
    """deploy/router.json5 itself (what the compose router mounts), with only its certificate
    directory and listen address moved to this machine, secures a real router."""
    text = (ROOT / "deploy" / "router.json5").read_text()
    body = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("//"))
    cfg = json.loads(body.replace('"/certs/', f'"{pki}/'))
    ep = "tls/127.0.0.1:17704"
    cfg["listen"]["endpoints"] = [ep]
    assert cfg["plugins"]["rest"]["http_port"].startswith("127.0.0.1:")  # ignored by Python
    with RouterProcess(cfg, tmp_path) as router:
        ev = _open(client_config_dict("evaluator", connect=[ep], cert_dir=str(pki)))
        r1 = _open(client_config_dict("r1", connect=[ep], cert_dir=str(pki)))
        try:
            inbox = Inbox()
            sub = ev.declare_subscriber(keys.rover_fix("demo"), inbox)
            pub = r1.declare_publisher(keys.rover_fix("demo", "r1"))
            fake = r1.declare_publisher(keys.rover_fix("demo", "r2"))
            _matched(pub)
            for i in range(5):
                pub.put(_fix("r1", i))
                fake.put(_fix("r2", i))
            assert inbox.wait(5, timeout_s=15.0)
            time.sleep(0.3)
            assert set(inbox.keys()) == {keys.rover_fix("demo", "r1")}
            zid = _zid_of(router, "r1")
            assert _denied(router, zid, "Put (ingress) on navtest/demo/rover/r2/fix")
            sub.undeclare()
        finally:
            r1.close()
            ev.close()
