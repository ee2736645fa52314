"""`navtest acl`: the generated access control, checked statically (who may write where) and
dynamically through a real router: leave one rule out and show what stops arriving, so a
missing rule (egress declare_subscriber, the @adv rules of advanced pub/sub, ...) is caught.
Ports 17720-17749."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh
import zenoh.ext as zx

from navtest import keys
from navtest.deploy.acl import adv, build_acl, rule_ids
from navtest.deploy.certs import init_certs, principals
from navtest.deploy.harness import RouterProcess
from navtest.deploy.router import client_config_dict, router_config_dict
from navtest.proc import wait_until
from navtest.trial import load_trial
from navtest_cli.main import main

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "navtest" / "data" / "demo.toml"
WRITES = {"put", "delete", "reply", "declare_queryable", "liveliness_token"}


def _ke(k: str) -> Any:
    return zenoh.KeyExpr(k)


def _write_rules(acl: dict[str, Any], pid: str) -> list[dict[str, Any]]:
    return [
        r
        for r in acl["rules"]
        if r["id"].startswith(f"{pid}.") and "ingress" in r["flows"] and WRITES & set(r["messages"])
    ]


# ------------------------------------------------------------------------------- static


def test_block_shape_subjects_and_policies() -> None:
    trial = load_trial(DEMO)
    acl = build_acl(trial)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    ids = rule_ids(acl)
    assert len(ids) == len(set(ids)), "rule ids must be unique"
    subjects = {s["id"]: s for s in acl["subjects"]}
    for p in principals(trial):
        s = subjects[f"{p.role}:{p.id}"]
        assert s["cert_common_names"] == [p.id] and "usernames" not in s
    for pol in acl["policies"]:
        assert set(pol["rules"]) <= set(ids) and set(pol["subjects"]) <= set(subjects)
        assert all(r.startswith(pol["subjects"][0].split(":", 1)[1] + ".") for r in pol["rules"])
    up = build_acl(trial, auth="usrpwd")
    assert all(s["usernames"] and "cert_common_names" not in s for s in up["subjects"])
    # Zenoh accepts it as the access_control of a configuration
    c = zenoh.Config()
    c.insert_json5("access_control", json.dumps(acl))


def test_each_principal_writes_only_its_own_keys() -> None:
    trial = load_trial(DEMO)
    acl = build_acl(trial)
    t = trial.name
    own = {
        "base1": [keys.base_all(t, "base1")],
        **{r.id: [keys.rover_all(t, r.id)] for r in trial.rovers},
        "evaluator": [keys.eval_all(t), f"navtest/{t}/evaluator/evaluator/**"],
        "viewer": [keys.control_all(t)],
        "operator": [keys.control_all(t)],
        "recorder": [],
    }
    for pid, allowed in own.items():
        scopes = [_ke(a) for a in allowed] + [_ke(adv(a)) for a in allowed]
        for rule in _write_rules(acl, pid):
            if rule["messages"] == ["liveliness_token"]:
                # an advanced subscriber's presence token, confined to .../@adv/sub/**
                assert all("/@adv/sub/" in k for k in rule["key_exprs"]), rule
                continue
            for k in rule["key_exprs"]:
                assert any(s.includes(_ke(k)) for s in scopes), (pid, rule["id"], k)
    recorder_writes = [
        r for r in _write_rules(acl, "recorder") if r["messages"] != ["liveliness_token"]
    ]
    assert recorder_writes == [], "the recorder may only subscribe"
    # nobody but r1 may put on r1's fixes
    r1_fix = _ke(keys.rover_fix(t, "r1"))
    for rule in acl["rules"]:
        if "ingress" in rule["flows"] and "put" in rule["messages"]:
            hits = [k for k in rule["key_exprs"] if _ke(k).includes(r1_fix)]
            assert not hits or rule["id"].startswith("r1."), rule
    # the viewer's only write is control
    viewer_puts = [
        k for r in _write_rules(acl, "viewer") if "put" in r["messages"] for k in r["key_exprs"]
    ]
    assert set(viewer_puts) <= {keys.control_all(t), adv(keys.control_all(t))}


def test_no_advanced_leaves_out_adv_rules() -> None:
    acl = build_acl(load_trial(DEMO), advanced=False)
    assert not [i for i in rule_ids(acl) if ".adv-" in i]
    assert "r1.publish-delivery" in rule_ids(acl)


def test_cli_writes_block_router_config_and_passwords(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["acl", str(DEMO)]) == 0
    text = capsys.readouterr().out
    body = "\n".join(ln for ln in text.splitlines() if not ln.startswith("//"))
    assert json.loads(body)["access_control"] == build_acl(load_trial(DEMO))
    pw = tmp_path / "passwords.txt"
    out = tmp_path / "router.json5"
    argv = ["acl", str(DEMO), "--usrpwd", "--passwords", str(pw), "--router-config"]
    assert main([*argv, "-o", str(out)]) == 0
    users = dict(line.split(":", 1) for line in pw.read_text().splitlines())
    assert set(users) == {p.id for p in principals(load_trial(DEMO))}
    assert all(len(v) >= 20 for v in users.values())
    conf = zenoh.Config.from_file(str(out))
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(pw)
    # a second run keeps the passwords already handed out
    assert main([*argv, "-o", str(out)]) == 0
    assert dict(line.split(":", 1) for line in pw.read_text().splitlines()) == users
    assert main(["acl", str(tmp_path / "missing.toml")]) == 2


def test_extra_clients_get_read_only_rules(capsys: pytest.CaptureFixture[str]) -> None:
    trial = load_trial(DEMO)
    acl = build_acl(trial, extra_clients=["dash"])
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["client:dash"]["cert_common_names"] == ["dash"]
    assert "client:dash" not in {s["id"] for s in build_acl(trial)["subjects"]}
    ids = rule_ids(acl)
    assert "dash.subscribe" in ids and "dash.query" in ids
    writes = [r for r in _write_rules(acl, "dash") if r["messages"] != ["liveliness_token"]]
    assert writes == [], "a --client may only read"
    # `navtest acl --client` writes the same block; a bad or taken id is one line, exit 2
    assert main(["acl", str(DEMO), "--client", "dash"]) == 0
    body = "\n".join(ln for ln in capsys.readouterr().out.splitlines() if not ln.startswith("//"))
    assert json.loads(body)["access_control"] == acl
    for bad in ("r1", "da sh", "dash\n", "router"):
        assert main(["acl", str(DEMO), "--client", bad]) == 2
        assert "--client" in capsys.readouterr().err


# ------------------------------------------------------------------------------ dynamic


@pytest.mark.parametrize("granted", [True, False], ids=["with-client", "without"])
def test_extra_client_reads_through_the_router_and_writes_nothing(
    pki: Path, tmp_path: Path, granted: bool
) -> None:
    """A `certs init --client dash` certificate: with `navtest acl --client dash` it receives
    the rovers' fixes but cannot publish control; without, the router gives it nothing."""
    ep = f"tls/127.0.0.1:{next(_PORT)}"
    cfg = router_config_dict(
        load_trial(DEMO),
        listen=[ep],
        cert_dir=str(pki),
        rest_http_port=None,
        extra_clients=["dash"] if granted else [],
    )

    def client(cid: str) -> Any:
        conf = client_config_dict(cid, connect=[ep], cert_dir=str(pki))
        return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))

    with RouterProcess(cfg, tmp_path):
        rover, dash, ev, viewer = (client(c) for c in ("r1", "dash", "evaluator", "viewer"))
        try:
            fixes, controls = Counter(), Counter()
            s1 = dash.declare_subscriber(keys.rover_fix("demo"), fixes)
            s2 = ev.declare_subscriber(keys.control_all("demo"), controls)
            pub = rover.declare_publisher(keys.rover_fix("demo", "r1"))
            ctl = dash.declare_publisher(keys.control("demo", "r1"))
            vctl = viewer.declare_publisher(keys.control("demo", "r1"))
            assert wait_until(lambda: bool(vctl.matching_status), 10.0)
            if granted:
                assert wait_until(lambda: bool(pub.matching_status), 10.0)
            for i in range(10):
                pub.put(b"fix-%d" % i)
                ctl.put(b"ctl-%d" % i)
                vctl.put(b"vctl-%d" % i)
            # the viewer's controls arrive (the path works), the client's never do
            assert wait_until(lambda: controls.count(b"vctl") == 10, 10.0)
            wait_until(lambda: fixes.count(b"fix") == 10, 5.0 if granted else 1.0)
            assert fixes.count(b"fix") == (10 if granted else 0)
            assert controls.count(b"ctl") == 0
            s1.undeclare()
            s2.undeclare()
        finally:
            for s in (viewer, ev, dash, rover):
                s.close()


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    init_certs(d, load_trial(DEMO), extra_clients=["dash"])
    return d


class Counter:
    def __init__(self) -> None:
        self.payloads: list[bytes] = []
        self._lock = threading.Lock()

    def __call__(self, s: Any) -> None:
        with self._lock:
            self.payloads.append(s.payload.to_bytes())

    def count(self, prefix: bytes) -> int:
        with self._lock:
            return len({p for p in self.payloads if p.startswith(prefix)})


def _wait_quiet(
    c: Counter, prefix: bytes, n: int, quiet_s: float = 1.0, max_s: float = 10.0
) -> None:
    """Until `c` holds `n` samples starting with `prefix`, or none more came for `quiet_s`."""
    t_end = time.monotonic() + max_s
    seen, t_last = -1, time.monotonic()
    while time.monotonic() < t_end:
        k = c.count(prefix)
        if k == n:
            return
        if k != seen:
            seen, t_last = k, time.monotonic()
        elif time.monotonic() > t_last + quiet_s:
            return
        time.sleep(0.02)


_PORT = iter(range(17720, 17750))


def _acl_router(pki: Path, omit: tuple[str, ...]) -> tuple[dict[str, Any], Callable[[str], Any]]:
    """A router config on a fresh TLS loopback port with the demo ACL minus `omit`, and a
    factory of client sessions (by principal id, with its certificate) connecting to it."""
    ep = f"tls/127.0.0.1:{next(_PORT)}"
    cfg = router_config_dict(
        load_trial(DEMO), listen=[ep], cert_dir=str(pki), rest_http_port=None, omit_rules=omit
    )

    def client(cid: str) -> Any:
        return zenoh.open(
            zenoh.Config.from_json5(
                json.dumps(client_config_dict(cid, connect=[ep], cert_dir=str(pki)))
            )
        )

    return cfg, client


def _scenario(
    pki: Path, tmp: Path, omit: tuple[str, ...], reader: str, want: tuple[int, int, int]
) -> dict[str, int]:
    """Through a router with the demo ACL minus `omit`: rover r1 publishes fixes with a plain
    declared publisher, base base1 its status with an advanced publisher (10 cached before
    `reader` subscribes, 5 after); returns what `reader` received of each."""
    cfg, client = _acl_router(pki, omit)
    with RouterProcess(cfg, tmp):
        rover = client("r1")
        base = client("base1")
        sub_s = client(reader)
        try:
            status_pub = zx.declare_advanced_publisher(
                base,
                keys.base_status("demo", "base1"),
                cache=zx.CacheConfig(max_samples=100),
                sample_miss_detection=zx.MissDetectionConfig(
                    heartbeat=0.5, sporadic_heartbeat=None
                ),
                publisher_detection=True,
            )
            # the cached samples must be past the router before the advanced subscriber exists,
            # or they reach it as live puts and pass for history: a plain subscriber of the
            # reader's session sees them go by, and once it has seen all 10 or none for 1 s
            # (the publisher may drop them before it knows of it), none is left in flight
            passed = Counter()
            s0 = sub_s.declare_subscriber(keys.base_status("demo"), passed)
            probe = base.declare_publisher(keys.base_status("demo", "base1"))
            wait_until(lambda: bool(probe.matching_status), 10.0)
            for i in range(10):
                status_pub.put(b"cached-%d" % i)
            _wait_quiet(passed, b"cached", 10)
            fix_pub = rover.declare_publisher(keys.rover_fix("demo", "r1"))
            plain, advanced = Counter(), Counter()
            s1 = sub_s.declare_subscriber(keys.rover_fix("demo"), plain)
            s2 = zx.declare_advanced_subscriber(
                sub_s,
                keys.base_status("demo"),
                advanced,
                history=zx.HistoryConfig(detect_late_publishers=True),
                recovery=zx.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            )
            # wait until the router has told the publishers about the subscriptions (a loaded
            # machine takes longer than any fixed sleep), then for history to be fetched
            if "r1.publish-delivery" not in omit:
                wait_until(lambda: bool(fix_pub.matching_status), 10.0)
            time.sleep(0.5)
            for i in range(10):
                fix_pub.put(b"fix-%d" % i)
            for i in range(5):
                status_pub.put(b"live-%d" % i)
            # wait for everything that can arrive (a loaded machine is slow), but at least
            # 1.5 s so that "nothing arrived" is not concluded too early
            t_pub = time.monotonic()
            while time.monotonic() < t_pub + 12.0:
                done = (plain.count(b"fix"), advanced.count(b"cached"), advanced.count(b"live"))
                if done == (10, 10, 5) or (time.monotonic() > t_pub + 1.5 and done == want):
                    break
                time.sleep(0.05)
            time.sleep(0.2)
            s0.undeclare()
            s1.undeclare()
            s2.undeclare()  # type: ignore[no-untyped-call]
            return {
                "plain": plain.count(b"fix"),
                "history": advanced.count(b"cached"),
                "adv_live": advanced.count(b"live"),
            }
        finally:
            sub_s.close()
            base.close()
            rover.close()


@pytest.mark.parametrize(
    ("omit", "reader", "expected"),
    [
        # the full ACL: everything arrives, history included
        ((), "evaluator", {"plain": 10, "history": 10, "adv_live": 5}),
        ((), "recorder", {"plain": 10, "history": 10, "adv_live": 5}),
        # the classic trap: no egress declare_subscriber to the publisher, nothing is sent
        (("r1.publish-delivery",), "evaluator", {"plain": 0, "history": 10, "adv_live": 5}),
        # the advanced subscriber recovers live samples by query/reply even without puts
        (
            ("evaluator.subscribe-delivery",),
            "evaluator",
            {"plain": 0, "history": 10, "adv_live": 5},
        ),
        # advanced pub/sub: each @adv rule is needed for the history to arrive
        (("base1.adv-publish",), "evaluator", {"plain": 10, "history": 0, "adv_live": 5}),
        (("base1.adv-publish-delivery",), "evaluator", {"plain": 10, "history": 0, "adv_live": 5}),
        (("base1.adv-publish-replies",), "evaluator", {"plain": 10, "history": 0, "adv_live": 5}),
        (("evaluator.adv-subscribe",), "evaluator", {"plain": 10, "history": 0, "adv_live": 5}),
        (
            ("recorder.adv-subscribe-history",),
            "recorder",
            {"plain": 10, "history": 0, "adv_live": 5},
        ),
    ],
    ids=lambda v: ",".join(v) if isinstance(v, tuple) else None,
)
def test_rule_is_needed_for_delivery(
    pki: Path, tmp_path: Path, omit: tuple[str, ...], reader: str, expected: dict[str, int]
) -> None:
    assert set(omit) <= set(rule_ids(build_acl(load_trial(DEMO))))
    want = (expected["plain"], expected["history"], expected["adv_live"])
    assert _scenario(pki, tmp_path, omit, reader, want) == expected


def test_queries_reach_the_evaluator_only_from_allowed_clients(pki: Path, tmp_path: Path) -> None:
    ep = f"tls/127.0.0.1:{next(_PORT)}"
    cfg = router_config_dict(load_trial(DEMO), listen=[ep], cert_dir=str(pki), rest_http_port=None)

    def client(cid: str) -> Any:
        return zenoh.open(
            zenoh.Config.from_json5(
                json.dumps(client_config_dict(cid, connect=[ep], cert_dir=str(pki)))
            )
        )

    with RouterProcess(cfg, tmp_path) as router:
        ev = client("evaluator")
        viewer = client("viewer")
        recorder = client("recorder")
        try:
            q = ev.declare_queryable(
                keys.eval_all("demo"), lambda query: query.reply(query.key_expr, b"report")
            )
            time.sleep(0.5)
            key = keys.eval_final_run("demo", "r1", 1)
            ok = [r.ok.payload.to_bytes() for r in viewer.get(key, timeout=2.0) if r.ok]
            assert ok == [b"report"]
            assert [r for r in recorder.get(key, timeout=1.0) if r.ok] == []
            assert router.wait_for_log(
                "CertCommonName(recorder)", "unauthorized to Query (ingress)"
            ), router.log()
            q.undeclare()
        finally:
            for s in (recorder, viewer, ev):
                s.close()


@pytest.mark.parametrize(
    ("omit", "querier", "expected"),
    [
        ((), "evaluator", 5),
        # the rover may not declare its queryable or reply: nothing comes back
        (("r1.queryable",), "evaluator", 0),
        # the evaluator may not send the query, or get the replies
        # (egress `reply` to the evaluator, evaluator.query-delivery, is not enforced on
        # this path by zenoh 1.10: leaving it out still delivers, so it is not tested here)
        (("evaluator.query",), "evaluator", 0),
        # the recorder may too (the recording's backfill), nobody else
        ((), "recorder", 5),
        ((), "viewer", 0),
    ],
    ids=lambda v: (
        ",".join(v) if isinstance(v, tuple) and v else (v if isinstance(v, str) else None)
    ),
)
def test_journal_backfill_query_through_router(
    pki: Path, tmp_path: Path, omit: tuple[str, ...], querier: str, expected: int
) -> None:
    """The evaluator (and the recorder) ask rover r1's journal (rover_agent.backfill) through
    the router; each rule of the exchange is needed, and other principals get nothing."""
    from navtest import schema
    from rover_agent.backfill import BackfillServer

    assert set(omit) <= set(rule_ids(build_acl(load_trial(DEMO))))
    cfg, client = _acl_router(pki, omit)
    with RouterProcess(cfg, tmp_path):
        rover = client("r1")
        asker = client(querier)
        srv = BackfillServer("demo", "r1", keep=100)
        try:
            for s in range(5):
                f = schema.Fix(
                    rover="r1", seq=s, t_gnss_ns=1000 + s, t_pub_ns=2000 + s, lat_deg=1.0,
                    lon_deg=2.0,
                )  # fmt: skip
                srv.keep(s, f.t_gnss_ns, f.encode())
            srv.start(rover, lambda _b: None)
            key = keys.rover_journal("demo", "r1")

            def ask() -> int:
                n = 0
                for r in asker.get(
                    f"{key}?from=0;to=9",
                    consolidation=zenoh.ConsolidationMode.NONE,
                    timeout=2.0,
                ):
                    if r.ok is not None:
                        n += len(schema.decode(r.ok.payload.to_bytes(), schema.FixBatch).fixes)
                return n

            # routes take a moment to settle on a loaded machine: ask until the answer is
            # complete, or (when it must not come) long enough to be sure
            got = 0
            deadline = time.monotonic() + (8.0 if expected else 3.0)
            while time.monotonic() < deadline and got < 5:
                got = ask()
                time.sleep(0.2)
            assert got == expected
        finally:
            srv.close()
            asker.close()
            rover.close()
