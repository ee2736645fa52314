"""`navtest certs init DIR`: a private CA and the X.509 certificates of a trial's deployment.

Made with the `cryptography` package (no openssl calls). Layout of DIR:

    ca.pem, ca-key.pem                 the private CA (keep ca-key.pem off the field machines)
    router.pem, router-key.pem         the router: serverAuth, SAN = its DNS names and IPs
    clients/<id>.pem, <id>-key.pem     one per principal: CN = its id, clientAuth
    manifest.json                      what was issued (role, CN, SHA-256 fingerprint, expiry)

Principals come from the trial: its base, every rover, and the fixed services `evaluator`,
`recorder`, `viewer` and `operator` (the `navtest run` control client). Zenoh's access control
matches the client certificate's common name, so the CN is exactly the id used in the ACL.

Keys are ECDSA P-256 in PKCS#8 PEM (rustls, hence Zenoh, reads it), written mode 0600.
Re-running on an existing DIR reuses the CA and issues only what is missing (a rover added to
the trial gets its certificate; nothing else changes) unless `renew=True`.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from navtest.errors import ConfigError
from navtest.trial import ID_RE, Trial

#: the service principals every deployment has besides the trial's base and rovers
SERVICE_IDS = ("evaluator", "recorder", "viewer", "operator")
DEFAULT_ROUTER_NAMES = ("router", "localhost")
DEFAULT_ROUTER_IPS = ("127.0.0.1",)
CA_DAYS = 3650
LEAF_DAYS = 825
#: certificates start this long before "now" so a field machine with a slightly late clock
#: still accepts them
CLOCK_SKEW = dt.timedelta(hours=1)


@dataclass(frozen=True)
class Principal:
    """One client identity: `role` (base, rover, evaluator, recorder, viewer, operator) and its
    id (= certificate common name = ACL subject)."""

    role: str
    id: str


@dataclass(frozen=True)
class Issued:
    """One certificate on disk."""

    role: str
    common_name: str
    cert_path: Path
    key_path: Path
    sha256: str
    not_after: str
    new: bool


def principals(trial: Trial, extra_clients: Sequence[str] = ()) -> list[Principal]:
    """Every client principal of a trial: its base, its rovers, the services, then the
    `extra_clients` (role "client": read-only, e.g. a notebook or a dashboard).
    Raises ConfigError when two would share a common name (the ACL could not tell them apart)."""
    out = [Principal("base", trial.base.id)]
    out += [Principal("rover", r.id) for r in trial.rovers]
    out += [Principal(s, s) for s in SERVICE_IDS]
    seen: dict[str, str] = {}
    for p in out:
        if p.id in seen:
            raise ConfigError(
                f"{trial.source}: id {p.id!r} is used by both the {seen[p.id]} and a {p.role}; "
                "certificate common names must be unique (rename the rover or base)"
            )
        if p.id == "router":
            raise ConfigError(f"{trial.source}: id 'router' is reserved for the router")
        seen[p.id] = p.role
    for c in extra_clients:
        if not ID_RE.fullmatch(c) or c in seen or c == "router":
            raise ConfigError(f"--client {c!r}: expected a new id of letters, digits, '_-.'")
        seen[c] = "client"
        out.append(Principal("client", c))
    return out


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    # create with 0600 from the start: a private key must never be world-readable, even briefly
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    os.chmod(path, 0o600)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _fingerprint(cert: x509.Certificate) -> str:
    return cert.fingerprint(hashes.SHA256()).hex(":")


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "navtest"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _key_usage(ca: bool) -> x509.KeyUsage:
    """Signatures only; a CA also signs certificates and CRLs."""
    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=ca,
        crl_sign=ca,
        encipher_only=False,
        decipher_only=False,
    )


def _make_ca(days: int) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = _new_key()
    name = _name("navtest private CA")
    now = _now()
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - CLOCK_SKEW)
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(ca=True), critical=True)
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def _make_leaf(
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    common_name: str,
    *,
    server: bool,
    dns_names: Sequence[str] = (),
    ips: Sequence[str] = (),
    days: int,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = _new_key()
    now = _now()
    sans: list[x509.GeneralName] = [x509.DNSName(n) for n in dns_names]
    sans += [x509.IPAddress(ipaddress.ip_address(i)) for i in ips]
    b = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - CLOCK_SKEW)
        .not_valid_after(min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(ca=False), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
            critical=False,
        )
    )
    if sans:
        b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return b.sign(ca_key, hashes.SHA256()), key


def _load_ca(ca_pem: Path, ca_key_pem: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    try:
        cert = x509.load_pem_x509_certificate(ca_pem.read_bytes())
        key = serialization.load_pem_private_key(ca_key_pem.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as e:
        raise ConfigError(f"{ca_pem.parent}: cannot load the existing CA: {e}") from e
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ConfigError(f"{ca_key_pem}: expected an EC private key (made by navtest certs)")
    spki = serialization.PublicFormat.SubjectPublicKeyInfo
    pem = serialization.Encoding.PEM
    if cert.public_key().public_bytes(pem, spki) != key.public_key().public_bytes(pem, spki):
        raise ConfigError(f"{ca_key_pem}: does not belong to {ca_pem}")
    return cert, key


def _check_names(router_names: Iterable[str], router_ips: Iterable[str]) -> None:
    for n in router_names:
        if not n or any(c.isspace() for c in n) or "/" in n:
            raise ConfigError(f"--router-name {n!r}: expected a DNS name such as router.lan")
    for i in router_ips:
        try:
            ipaddress.ip_address(i)
        except ValueError as e:
            raise ConfigError(f"--router-ip {i!r}: expected an IPv4 or IPv6 address") from e


def init_certs(
    out_dir: str | Path,
    trial: Trial,
    *,
    router_names: Sequence[str] = DEFAULT_ROUTER_NAMES,
    router_ips: Sequence[str] = DEFAULT_ROUTER_IPS,
    extra_clients: Sequence[str] = (),
    days: int = LEAF_DAYS,
    renew: bool = False,
) -> list[Issued]:
    """Create (or complete) the CA, router and client certificates of `trial` under `out_dir`.

    Returns every certificate now on disk (`new` says which were issued by this call), the CA
    first, then the router, then the clients. `extra_clients` adds clients with role "client".
    Raises ConfigError for a bad name, an unusable existing CA, or an unwritable directory.
    """
    if days <= 0:
        raise ConfigError(f"--days {days}: expected a positive number of days")
    _check_names(router_names, router_ips)
    plist = principals(trial, extra_clients)
    root = Path(out_dir)
    try:
        (root / "clients").mkdir(parents=True, exist_ok=True)
        os.chmod(root, 0o700)
    except OSError as e:
        raise ConfigError(f"{root}: cannot create the certificate directory: {e}") from e

    issued: list[Issued] = []
    ca_pem, ca_key_pem = root / "ca.pem", root / "ca-key.pem"
    if ca_pem.exists() and ca_key_pem.exists():
        ca_cert, ca_key = _load_ca(ca_pem, ca_key_pem)
        ca_new = False
    else:
        ca_cert, ca_key = _make_ca(max(CA_DAYS, days))
        _write_key(ca_key_pem, ca_key)
        _write_cert(ca_pem, ca_cert)
        ca_new = True
    issued.append(
        Issued(
            "ca",
            "navtest private CA",
            ca_pem,
            ca_key_pem,
            _fingerprint(ca_cert),
            ca_cert.not_valid_after_utc.isoformat(),
            ca_new,
        )
    )

    def leaf(
        role: str, cn: str, cert_p: Path, key_p: Path, server: bool, dns: Sequence[str] = ()
    ) -> None:
        new = renew or ca_new or not (cert_p.exists() and key_p.exists())
        if new:
            cert, key = _make_leaf(
                ca_cert,
                ca_key,
                cn,
                server=server,
                dns_names=dns,
                ips=router_ips if server else (),
                days=days,
            )
            _write_key(key_p, key)
            _write_cert(cert_p, cert)
        else:
            cert = x509.load_pem_x509_certificate(cert_p.read_bytes())
        issued.append(
            Issued(
                role,
                cn,
                cert_p,
                key_p,
                _fingerprint(cert),
                cert.not_valid_after_utc.isoformat(),
                new,
            )
        )

    leaf("router", "router", root / "router.pem", root / "router-key.pem", True, router_names)
    for p in plist:
        leaf(
            p.role,
            p.id,
            root / "clients" / f"{p.id}.pem",
            root / "clients" / f"{p.id}-key.pem",
            False,
        )
    manifest = {
        "trial": trial.name,
        "router_names": list(router_names),
        "router_ips": list(router_ips),
        "certificates": [
            {
                "role": i.role,
                "common_name": i.common_name,
                "cert": str(i.cert_path.relative_to(root)),
                "key": str(i.key_path.relative_to(root)),
                "sha256": i.sha256,
                "not_after": i.not_after,
            }
            for i in issued
        ],
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return issued


def client_cert_paths(cert_dir: str | Path, client_id: str) -> tuple[Path, Path]:
    """(certificate, private key) paths of a client under a `navtest certs init` directory."""
    root = Path(cert_dir)
    return root / "clients" / f"{client_id}.pem", root / "clients" / f"{client_id}-key.pem"
