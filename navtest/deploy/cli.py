"""Subcommands `navtest router`, `navtest certs init`, `navtest acl`, `navtest health`
(registered by navtest_cli.main). Thin wrappers: the work is in router.py, certs.py, acl.py."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from navtest.cliargs import Subcommands, add_actions, add_command
from navtest.zconf import add_zenoh_args, options_from_args

log = logging.getLogger("navtest.deploy")

#: zenoh log filter of `navtest router`: warnings, refused handshakes (e.g. "Invalid
#: password", logged at debug by the accept path) and the access-control decisions (trace:
#: "... CertCommonName(r2) ... is unauthorized to Put (ingress) on navtest/demo/rover/r1/fix")
ROUTER_LOG = "warn,zenoh_transport::unicast::establishment::accept=debug"
ACL_LOG = "zenoh::net::routing::interceptor::access_control=trace"


def _load(path: str | None) -> Any:
    from navtest.trial import DEMO_TRIAL_PATH, load_trial

    return load_trial(path or DEMO_TRIAL_PATH)


def register(sub: Subcommands) -> None:
    """Add the deployment subcommands to the `navtest` parser."""
    p = add_command(
        sub,
        "router",
        _router,
        help="run a Zenoh router (a Python mode: router session) until SIGINT/SIGTERM",
        description="Run a Zenoh router from Python for deployments without zenohd. "
        "Listens on loopback (tcp/127.0.0.1:7447) unless --listen or --config say otherwise; "
        "logs every link with the identity it authenticated as, refused handshakes and "
        "access-control denials.",
    )
    add_zenoh_args(p)
    p.add_argument(
        "--config",
        metavar="FILE",
        help="router JSON5 configuration (e.g. deploy/router.json5, as the compose router's)",
    )
    p.add_argument(
        "--acl",
        metavar="FILE",
        help="access_control block written by `navtest acl` (replaces the config's)",
    )
    p.add_argument(
        "--zenoh-log",
        default=None,
        metavar="FILTER",
        help=f"Zenoh log filter (RUST_LOG syntax; default {ROUTER_LOG!r} + ACL decisions; "
        "RUST_LOG in the environment wins)",
    )
    p.add_argument(
        "--no-acl-log",
        action="store_true",
        help="do not log access-control decisions (they are logged once per key and face, "
        "and every denied message)",
    )

    c = sub.add_parser("certs", help="private CA and TLS certificates for a deployment")
    csub = add_actions(c, "certs_command")
    ci = add_command(
        csub,
        "init",
        _certs_init,
        help="create the CA, the router's and one client certificate per principal",
        description="Create (or complete) DIR with a private CA, the router's certificate "
        "(serverAuth, SAN = --router-name/--router-ip) and one client certificate "
        "(clientAuth, CN = id) per base, rover, evaluator, recorder, viewer and operator of "
        "the trial. An existing CA is reused and only missing certificates are issued.",
    )
    ci.add_argument("dir", metavar="DIR")
    ci.add_argument("--trial", default=None, help="trial file (default: the embedded demo)")
    ci.add_argument(
        "--router-name",
        action="append",
        default=[],
        metavar="NAME",
        help="DNS name of the router in its certificate (repeatable; default router, localhost)",
    )
    ci.add_argument(
        "--router-ip",
        action="append",
        default=[],
        metavar="IP",
        help="IP address of the router in its certificate (repeatable; default 127.0.0.1)",
    )
    ci.add_argument(
        "--client",
        action="append",
        default=[],
        metavar="ID",
        help="extra read-only client (repeatable; give `navtest acl` the same --client)",
    )
    ci.add_argument("--days", type=int, default=825, help="validity of the leaf certificates")
    ci.add_argument("--renew", action="store_true", help="re-issue every leaf certificate")

    a = add_command(
        sub,
        "acl",
        _acl,
        help="generate the router's access_control block from a trial file",
        description="Print (or write) the Zenoh access_control block for TRIAL: subjects by "
        "certificate common name (or username with --usrpwd), each principal allowed only its "
        "own keys, including the egress declare_subscriber and @adv rules Zenoh needs.",
    )
    a.add_argument("trial", metavar="TRIAL.toml")
    a.add_argument("-o", "--output", metavar="FILE", help="write here instead of stdout")
    a.add_argument(
        "--usrpwd", action="store_true", help="subjects by Zenoh username instead of cert CN"
    )
    a.add_argument(
        "--client",
        action="append",
        default=[],
        metavar="ID",
        help="a read-only client (repeatable; the ids given to `navtest certs init --client`): "
        "it may subscribe to the trial and query reports, and write nothing",
    )
    a.add_argument(
        "--no-advanced", action="store_true", help="leave out the @adv rules (plain pub/sub)"
    )
    a.add_argument(
        "--router-config",
        action="store_true",
        help="print the router's whole configuration (listen, TLS or usrpwd, ACL)",
    )
    a.add_argument(
        "--router-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="with --router-config / --deploy: router listen endpoint (default tls/0.0.0.0:7447)",
    )
    a.add_argument(
        "--cert-dir",
        default="/certs",
        metavar="PATH",
        help="where the router and clients find `navtest certs init` output (default /certs)",
    )
    a.add_argument(
        "--passwords",
        metavar="FILE",
        help="with --usrpwd: user:password dictionary (missing users get random passwords)",
    )
    a.add_argument(
        "--deploy",
        metavar="DIR",
        help="write DIR/router.json5, DIR/acl.json5 and DIR/clients/<id>.json5 (TLS)",
    )
    a.add_argument(
        "--router-endpoint",
        default="tls/router:7447",
        metavar="ENDPOINT",
        help="with --deploy: the endpoint clients connect to (default tls/router:7447)",
    )

    h = add_command(
        sub,
        "health",
        _health,
        help="healthcheck: exit 0 when a key delivers a sample (or a URL answers) in time",
    )
    add_zenoh_args(h)
    h.add_argument("--key", metavar="KEYEXPR", help="wait for one sample on this key")
    h.add_argument("--url", metavar="URL", help="HTTP URL that must answer (status < 500)")
    h.add_argument(
        "--fresh",
        metavar="PATH",
        help="a file under PATH must have been written within --max-age (the recorder)",
    )
    h.add_argument("--max-age", type=float, default=60.0, help="--fresh: seconds (default 60)")
    h.add_argument("--timeout", type=float, default=10.0, help="seconds (default 10)")


def _router(ns: argparse.Namespace) -> int:
    import zenoh

    from navtest.deploy.router import run_router

    level = ns.zenoh_log or (ROUTER_LOG if ns.no_acl_log else f"{ROUTER_LOG},{ACL_LOG}")
    zenoh.init_log_from_env_or(level)
    opts = options_from_args(ns, default_mode="router")
    if opts.mode != "router":
        from navtest.errors import ConfigError

        raise ConfigError(f"navtest router: --mode {opts.mode}: a router runs in mode router")
    return run_router(opts, config_file=ns.config, acl_file=ns.acl)


def _certs_init(ns: argparse.Namespace) -> int:
    from navtest.deploy.certs import DEFAULT_ROUTER_IPS, DEFAULT_ROUTER_NAMES, init_certs
    from navtest.errors import ConfigError

    trial = _load(ns.trial)
    try:
        issued = init_certs(
            ns.dir,
            trial,
            router_names=ns.router_name or DEFAULT_ROUTER_NAMES,
            router_ips=ns.router_ip or DEFAULT_ROUTER_IPS,
            extra_clients=ns.client,
            days=ns.days,
            renew=ns.renew,
        )
    except OSError as e:
        raise ConfigError(f"{ns.dir}: cannot write {e.filename}: {e.strerror or e}") from e
    for i in issued:
        state = "issued" if i.new else "kept  "
        print(f"{state} {i.role:9s} CN={i.common_name:20s} {i.cert_path}  (until {i.not_after})")
    print(f"trial {trial.name!r}: {sum(i.new for i in issued)} new, {len(issued)} in {ns.dir}")
    return 0


def _acl(ns: argparse.Namespace) -> int:
    from navtest.errors import ConfigError

    trial = _load(ns.trial)
    if ns.passwords and not ns.usrpwd:
        raise ConfigError("--passwords FILE goes with --usrpwd (TLS deployments use certificates)")
    try:
        return _acl_write(ns, trial)
    except OSError as e:
        raise ConfigError(f"cannot write {e.filename}: {e.strerror or e}") from e


def _acl_write(ns: argparse.Namespace, trial: Any) -> int:
    from navtest.deploy.acl import build_acl, to_json5
    from navtest.deploy.certs import principals
    from navtest.deploy.router import router_config_dict, write_deployment, write_passwords
    from navtest.errors import ConfigError

    listen = ns.router_listen or ["tls/0.0.0.0:7447"]
    if ns.deploy:
        if ns.usrpwd:
            raise ConfigError("--deploy writes the TLS deployment; leave out --usrpwd")
        files = write_deployment(
            trial,
            ns.deploy,
            router_endpoint=ns.router_endpoint,
            listen=listen,
            cert_dir=ns.cert_dir,
            advanced=not ns.no_advanced,
            extra_clients=ns.client,
        )
        for f in files:
            print(f"wrote {f}")
        return 0
    auth = "usrpwd" if ns.usrpwd else "cert"
    dictionary: str | None = None
    if ns.usrpwd and ns.passwords:
        write_passwords(ns.passwords, [p.id for p in principals(trial, ns.client)])
        dictionary = ns.passwords
        print(f"passwords for {trial.name!r} in {ns.passwords} (mode 0600)", file=sys.stderr)
    if ns.router_config:
        if ns.usrpwd and not ns.router_listen:
            listen = ["tcp/0.0.0.0:7447"]
        obj: Any = router_config_dict(
            trial,
            listen=listen,
            auth=auth,
            cert_dir=ns.cert_dir,
            dictionary_file=dictionary or "/deploy/passwords.txt",
            advanced=not ns.no_advanced,
            extra_clients=ns.client,
        )
    else:
        acl = build_acl(trial, auth=auth, advanced=not ns.no_advanced, extra_clients=ns.client)
        obj = {"access_control": acl}
    text = to_json5(obj, f"Generated by `navtest acl` from {trial.source} (trial {trial.name!r}).")
    if ns.output:
        Path(ns.output).write_text(text)
        print(f"wrote {ns.output}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def _health(ns: argparse.Namespace) -> int:
    from navtest.deploy.health import newest_age_s, url_ok, wait_for_sample
    from navtest.errors import ConfigError

    if not ns.key and not ns.url and not ns.fresh:
        raise ConfigError("navtest health: give --key KEYEXPR, --url URL and/or --fresh PATH")
    ok = True
    if ns.fresh:
        age = newest_age_s(ns.fresh)
        ok = age is not None and age <= ns.max_age
        if not ok:
            what = "no file" if age is None else f"newest file {age:.0f} s old"
            print(f"unhealthy: {ns.fresh}: {what} (max {ns.max_age:.0f} s)", file=sys.stderr)
    if ok and ns.url:
        ok = url_ok(ns.url, ns.timeout)
        if not ok:
            print(f"unhealthy: {ns.url} did not answer within {ns.timeout} s", file=sys.stderr)
    if ok and ns.key:
        ok = wait_for_sample(options_from_args(ns, default_mode="client"), ns.key, ns.timeout)
        if not ok:
            print(f"unhealthy: no sample on {ns.key} within {ns.timeout} s", file=sys.stderr)
    return 0 if ok else 1
