"""The field deployment's Zenoh configuration, and `navtest router` (a Python `mode: router`
session for deployments without zenohd).

One function builds the router's configuration (TLS with mutual authentication, or
username/password, plus the generated access control) and one builds each client's; the
compose router (zenohd in the official image) and `navtest router --config` read the same
JSON5 file, so what the tests prove about the Python router holds for the file the field uses.
"""

from __future__ import annotations

import json
import logging
import secrets
import signal
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from navtest.deploy.acl import build_acl, to_json5
from navtest.deploy.certs import client_cert_paths, principals
from navtest.errors import ConfigError
from navtest.trial import Trial
from navtest.zconf import ZenohOptions, build_config

log = logging.getLogger("navtest.router")

AUTH_CHOICES = ("cert", "usrpwd", "none")
#: the router's port in the field (Zenoh's usual one)
ROUTER_PORT = 7447
#: where the compose services mount `navtest certs init` output and the deploy/ folder
CONTAINER_CERT_DIR = "/certs"
CONTAINER_DEPLOY_DIR = "/deploy"


def router_config_dict(
    trial: Trial,
    *,
    listen: Sequence[str],
    auth: str = "cert",
    cert_dir: str = CONTAINER_CERT_DIR,
    dictionary_file: str | None = None,
    acl: bool = True,
    advanced: bool = True,
    rest_http_port: str | None = "127.0.0.1:8000",
    omit_rules: Sequence[str] = (),
    extra_clients: Sequence[str] = (),
) -> dict[str, Any]:
    """The router's whole Zenoh configuration as a JSON-able dict (`extra_clients`: the
    read-only clients of `navtest certs init --client ID`, given their ACL rules).

    `auth`: "cert" = TLS on every link with mutual TLS (client certificates from `cert_dir`,
    the layout of `navtest certs init`); "usrpwd" = username/password from `dictionary_file`
    (no TLS: only on a network you trust); "none" = neither (loopback development only).
    `rest_http_port`: the zenohd REST plugin's address (loopback) or None to leave it out;
    zenoh-python has no plugins and ignores the section."""
    if auth not in AUTH_CHOICES:
        raise ConfigError(f"auth {auth!r}: expected one of {', '.join(AUTH_CHOICES)}")
    if not listen:
        raise ConfigError("router configuration: at least one listen endpoint is needed")
    cfg: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen), "exit_on_failure": True},
        # multicast does not cross Docker networks or Wi-Fi/LTE reliably, and a scouted peer
        # link would bypass the router's access control: every client connects explicitly
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    transport: dict[str, Any] = {}
    if auth == "cert":
        ca = f"{cert_dir}/ca.pem"
        transport["link"] = {
            "protocols": ["tls"],
            "tls": {
                "root_ca_certificate": ca,
                "listen_certificate": f"{cert_dir}/router.pem",
                "listen_private_key": f"{cert_dir}/router-key.pem",
                "enable_mtls": True,
                "verify_name_on_connect": True,
                "close_link_on_expiration": True,
            },
        }
        for ep in listen:
            if not ep.startswith("tls/"):
                raise ConfigError(f"listen endpoint {ep!r}: TLS deployments listen on tls/...")
    elif auth == "usrpwd":
        if not dictionary_file:
            raise ConfigError("usrpwd: a dictionary file (user:password per line) is needed")
        transport["auth"] = {"usrpwd": {"dictionary_file": dictionary_file}}
    if transport:
        cfg["transport"] = transport
    if acl:
        cfg["access_control"] = build_acl(
            trial,
            auth="usrpwd" if auth == "usrpwd" else "cert",
            advanced=advanced,
            omit_rules=omit_rules,
            extra_clients=extra_clients,
        )
    if rest_http_port:
        cfg["plugins"] = {"rest": {"http_port": rest_http_port}}
    return cfg


def client_config_dict(
    client_id: str,
    *,
    connect: Sequence[str],
    auth: str = "cert",
    cert_dir: str = CONTAINER_CERT_DIR,
    password: str | None = None,
) -> dict[str, Any]:
    """A client's Zenoh configuration (mode client, explicit router endpoints, its own
    certificate or username/password). Use with `--zenoh-config FILE`."""
    if auth not in AUTH_CHOICES:
        raise ConfigError(f"auth {auth!r}: expected one of {', '.join(AUTH_CHOICES)}")
    cfg: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if auth == "cert":
        cert, key = client_cert_paths(cert_dir, client_id)
        cfg["transport"] = {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": f"{cert_dir}/ca.pem",
                    "connect_certificate": str(cert),
                    "connect_private_key": str(key),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            }
        }
    elif auth == "usrpwd":
        if password is None:
            raise ConfigError(f"usrpwd client {client_id!r}: a password is needed")
        cfg["transport"] = {"auth": {"usrpwd": {"user": client_id, "password": password}}}
    return cfg


def write_passwords(path: str | Path, ids: Sequence[str]) -> dict[str, str]:
    """Read the `user:password` dictionary at `path`, add a random password for every id that
    lacks one, write it back (mode 0600) and return the whole mapping."""
    p = Path(path)
    users: dict[str, str] = {}
    if p.exists():
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if not line.strip() or line.startswith("#"):
                continue
            user, sep, pwd = line.partition(":")
            if not sep or not user or not pwd:
                raise ConfigError(f"{p}:{i}: expected user:password")
            users[user] = pwd
    for uid in ids:
        users.setdefault(uid, secrets.token_urlsafe(18))
    p.parent.mkdir(parents=True, exist_ok=True)
    p.touch(mode=0o600)
    p.chmod(0o600)
    p.write_text("".join(f"{u}:{pw}\n" for u, pw in users.items()))
    return users


def write_deployment(
    trial: Trial,
    out_dir: str | Path,
    *,
    router_endpoint: str = f"tls/router:{ROUTER_PORT}",
    listen: Sequence[str] = (f"tls/0.0.0.0:{ROUTER_PORT}",),
    cert_dir: str = CONTAINER_CERT_DIR,
    advanced: bool = True,
    extra_clients: Sequence[str] = (),
) -> list[Path]:
    """Write `router.json5`, `acl.json5` and `clients/<id>.json5` (one per principal, the
    read-only `extra_clients` included) for the TLS field deployment of `trial` into
    `out_dir`; returns the files written."""
    root = Path(out_dir)
    (root / "clients").mkdir(parents=True, exist_ok=True)
    hdr = (
        f"Generated by `navtest acl TRIAL.toml --deploy DIR` for trial {trial.name!r}.\n"
        "Do not edit: change the trial file and regenerate (tests/test_compose.py checks)."
    )
    written: list[Path] = []
    router = router_config_dict(
        trial,
        listen=listen,
        auth="cert",
        cert_dir=cert_dir,
        advanced=advanced,
        extra_clients=extra_clients,
    )
    (root / "router.json5").write_text(to_json5(router, hdr))
    written.append(root / "router.json5")
    (root / "acl.json5").write_text(to_json5({"access_control": router["access_control"]}, hdr))
    written.append(root / "acl.json5")
    for p in principals(trial, extra_clients):
        c = client_config_dict(p.id, connect=[router_endpoint], auth="cert", cert_dir=cert_dir)
        f = root / "clients" / f"{p.id}.json5"
        f.write_text(to_json5(c, hdr))
        written.append(f)
    return written


# ------------------------------------------------------------------------ the Python router


def _load_json5_block(path: str) -> Any:
    """The `access_control` block from a file written by `navtest acl` (JSON with `//` lines)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"--acl {p}: cannot read: {e.strerror or e}") from e
    body = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("//"))
    try:
        obj = json.loads(body)
    except json.JSONDecodeError as e:
        raise ConfigError(
            f"--acl {p}: expected the JSON written by `navtest acl` (line {e.lineno}: {e.msg})"
        ) from e
    if isinstance(obj, dict) and "access_control" in obj:
        obj = obj["access_control"]
    if not isinstance(obj, dict) or "rules" not in obj:
        raise ConfigError(f"--acl {p}: expected an access_control block with rules")
    return obj


def router_session_config(
    opts: ZenohOptions, *, config_file: str | None = None, acl_file: str | None = None
) -> Any:
    """The zenoh.Config of `navtest router`: `config_file` (JSON5, e.g. deploy/router.json5)
    or Zenoh's defaults, then the shared flags, then `acl_file`'s access control block."""
    file = config_file or opts.config_file
    o = ZenohOptions(
        mode="router",
        connect=opts.connect,
        listen=opts.listen,
        config_file=file,
        default_endpoint=opts.default_endpoint,
    )
    conf = build_config(o)
    if file is None:
        conf.insert_json5("scouting/gossip/enabled", "false")
    if acl_file:
        block = _load_json5_block(acl_file)
        try:
            conf.insert_json5("access_control", json.dumps(block))
        except Exception as e:
            raise ConfigError(f"--acl {acl_file}: Zenoh rejected the access control: {e}") from e
    return conf


def _describe_link(link: Any) -> str:
    ident = link.auth_identifier
    who = f" as {ident!r}" if ident else ""
    return f"{link.src} <- {link.dst}{who} (zid {link.zid})"


def run_router(
    opts: ZenohOptions,
    *,
    config_file: str | None = None,
    acl_file: str | None = None,
    stop: threading.Event | None = None,
    on_ready: Callable[[Any], None] | None = None,
) -> int:
    """Run a Zenoh router session until SIGINT/SIGTERM (or `stop` is set), logging every link
    that comes and goes with the identity it authenticated as. Returns 0."""
    import zenoh

    conf = router_session_config(opts, config_file=config_file, acl_file=acl_file)
    try:
        session: Any = zenoh.open(conf)
    except Exception as e:
        raise ConfigError(f"cannot start the Zenoh router: {e}") from e
    stop = stop or threading.Event()

    def handle(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: stopping the router", signum)
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handle)
        signal.signal(signal.SIGTERM, handle)

    def on_link(ev: Any) -> None:
        up = ev.kind == zenoh.SampleKind.PUT
        log.info("link %s: %s", "up" if up else "down", _describe_link(ev.link))

    listener: Any = session.info.declare_link_events_listener(on_link, history=True)
    try:
        log.info(
            "router %s listening on %s", session.info.zid(), ", ".join(_listen_of(conf)) or "?"
        )
        if on_ready is not None:
            on_ready(session)
        while not stop.wait(0.5):
            pass
    finally:
        listener.undeclare()
        session.close()
        log.info("router stopped")
    return 0


def _listen_of(conf: Any) -> list[str]:
    try:
        v = json.loads(conf.get_json("listen/endpoints"))
    except Exception:
        return []
    if isinstance(v, dict):
        # per-mode form {router: [...], peer: [...]}
        v = v.get("router", [])
    return [str(x) for x in v] if isinstance(v, list) else []
