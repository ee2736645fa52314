"""`navtest certs init`: the private CA, the router's and the clients' certificates."""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from navtest.deploy.certs import SERVICE_IDS, init_certs, principals
from navtest.errors import ConfigError
from navtest.trial import load_trial, parse_trial
from navtest_cli.main import main

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "navtest" / "data" / "demo.toml"


def _cert(p: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(p.read_bytes())


def _cn(c: x509.Certificate) -> str:
    return str(c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def _static(rid: str) -> dict[str, object]:
    return {"id": rid, "static": {"target_m": [0.0, 0.0]}}


def _eku(c: x509.Certificate) -> list[x509.ObjectIdentifier]:
    return list(c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)


def test_demo_principals_are_base_rovers_and_services() -> None:
    ps = principals(load_trial(DEMO))
    assert [(p.role, p.id) for p in ps[:6]] == [
        ("base", "base1"),
        ("rover", "r1"),
        ("rover", "r2"),
        ("rover", "r3"),
        ("rover", "r4"),
        ("rover", "r5"),
    ]
    assert [p.id for p in ps[6:]] == list(SERVICE_IDS)


def test_init_issues_ca_router_and_one_client_cert_per_principal(tmp_path: Path) -> None:
    trial = load_trial(DEMO)
    issued = init_certs(tmp_path, trial, router_names=("router", "gw.field.lan"))
    ca = _cert(tmp_path / "ca.pem")
    bc = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
    assert bc.ca and bc.path_length == 0
    assert ca.not_valid_after_utc - ca.not_valid_before_utc > dt.timedelta(days=3000)

    router = _cert(tmp_path / "router.pem")
    router.verify_directly_issued_by(ca)
    assert _eku(router) == [ExtendedKeyUsageOID.SERVER_AUTH]
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["router", "gw.field.lan"]
    assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1")]

    ids = [p.id for p in principals(trial)]
    for cid in ids:
        c = _cert(tmp_path / "clients" / f"{cid}.pem")
        c.verify_directly_issued_by(ca)
        assert _cn(c) == cid
        assert _eku(c) == [ExtendedKeyUsageOID.CLIENT_AUTH]
        assert not c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        key = serialization.load_pem_private_key(
            (tmp_path / "clients" / f"{cid}-key.pem").read_bytes(), password=None
        )
        assert isinstance(key, ec.EllipticCurvePrivateKey)
        # PKCS#8, the form rustls (hence Zenoh) reads
        assert (
            (tmp_path / "clients" / f"{cid}-key.pem")
            .read_text()
            .startswith("-----BEGIN PRIVATE KEY-----")
        )
    for k in [tmp_path / "ca-key.pem", tmp_path / "router-key.pem"] + [
        tmp_path / "clients" / f"{i}-key.pem" for i in ids
    ]:
        assert k.stat().st_mode & 0o777 == 0o600, k
    assert len(issued) == 2 + len(ids) and all(i.new for i in issued)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert {c["common_name"] for c in manifest["certificates"]} >= set(ids)


def test_rerun_keeps_existing_and_issues_only_new_rover(tmp_path: Path) -> None:
    trial = load_trial(DEMO)
    first = {i.common_name: i.sha256 for i in init_certs(tmp_path, trial)}
    data = {
        "name": "demo",
        "origin": {"lat_deg": 41.76, "lon_deg": 123.42, "h_m": 40.0},
        "rover": [_static(r.id) for r in trial.rovers] + [_static("r9")],
    }
    second = init_certs(tmp_path, parse_trial(data))
    new = [i.common_name for i in second if i.new]
    assert new == ["r9"]
    assert all(first[i.common_name] == i.sha256 for i in second if i.common_name in first)
    renewed = init_certs(tmp_path, trial, renew=True)
    assert {i.common_name for i in renewed if i.new} == {
        i for i in first if i != "navtest private CA"
    }


def test_colliding_ids_and_bad_names_are_refused(tmp_path: Path) -> None:
    data = {
        "name": "t",
        "origin": {"lat_deg": 1.0, "lon_deg": 2.0, "h_m": 0.0},
        "rover": [_static("viewer")],
    }
    with pytest.raises(ConfigError, match="'viewer' is used by both"):
        init_certs(tmp_path, parse_trial(data))
    with pytest.raises(ConfigError, match="--router-ip"):
        init_certs(tmp_path, load_trial(DEMO), router_ips=("not-an-ip",))
    with pytest.raises(ConfigError, match="--days"):
        init_certs(tmp_path, load_trial(DEMO), days=0)


def test_foreign_ca_key_is_refused(tmp_path: Path) -> None:
    init_certs(tmp_path / "a", load_trial(DEMO))
    init_certs(tmp_path / "b", load_trial(DEMO))
    (tmp_path / "a" / "ca-key.pem").write_bytes((tmp_path / "b" / "ca-key.pem").read_bytes())
    with pytest.raises(ConfigError, match="does not belong"):
        init_certs(tmp_path / "a", load_trial(DEMO))


def test_cli_certs_init(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["certs", "init", str(tmp_path / "c"), "--router-ip", "10.251.0.1"]) == 0
    out = capsys.readouterr().out
    assert "CN=r1" in out and "12 new" in out
    router = _cert(tmp_path / "c" / "router.pem")
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("10.251.0.1")]
    # a user's mistake is one line and exit status 2
    assert main(["certs", "init", str(tmp_path / "d"), "--trial", str(tmp_path / "no.toml")]) == 2
