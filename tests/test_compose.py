"""compose.yaml and compose.devices.yaml, validated without a Docker engine: parsed with
pyyaml, every service's command (and healthcheck) parsed by the CLI's own argument parser,
every mounted file present (certificates: as `navtest certs init` makes them), every Zenoh
configuration loaded by Zenoh itself, ports on loopback where they should be, the router
image pinned to the installed Zenoh, the generated deploy/ files up to date, and the
Dockerfile's shape (multi-stage, slim, non-root). No image is built here."""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from navtest.deploy.certs import init_certs, principals
from navtest.deploy.router import write_deployment
from navtest.trial import load_trial
from navtest_cli.main import build_parser

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "compose.yaml"
DEVICES = ROOT / "compose.devices.yaml"
DEMO = ROOT / "navtest" / "data" / "demo.toml"
NAVTEST_SERVICES = {"base", "evaluator", "recorder", "viewer"}
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


def _interpolate(v: Any) -> Any:
    """Compose's `${VAR:-default}` substitution (environment first, then the default)."""
    if isinstance(v, str):

        def sub(m: re.Match[str]) -> str:
            val = os.environ.get(m.group(1))
            if val is None:
                assert m.group(2) is not None, f"${{{m.group(1)}}} has no default"
                return m.group(2)
            return val

        return _VAR.sub(sub, v)
    if isinstance(v, list):
        return [_interpolate(x) for x in v]
    if isinstance(v, dict):
        return {k: _interpolate(x) for k, x in v.items()}
    return v


def _load(p: Path) -> dict[str, Any]:
    d = yaml.safe_load(p.read_text())
    assert isinstance(d, dict)
    return _interpolate(d)  # type: ignore[no-any-return]


def _merged() -> dict[str, dict[str, Any]]:
    """compose.yaml with compose.devices.yaml applied (as `docker compose -f a -f b` does for
    the keys used: command replaced, devices/group_add added)."""
    base = _load(COMPOSE)["services"]
    over = _load(DEVICES)["services"]
    out = {k: dict(v) for k, v in base.items()}
    for name, o in over.items():
        assert name in out, f"compose.devices.yaml: service {name!r} is not in compose.yaml"
        out[name].update(o)
    return out


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return _load(COMPOSE)


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    init_certs(d, load_trial(DEMO))
    return d


def _mounts(svc: dict[str, Any]) -> dict[str, str]:
    """container path -> host path (relative to the repo) of a service's bind mounts."""
    out: dict[str, str] = {}
    for v in svc.get("volumes", []):
        parts = v.split(":")
        if parts[0].startswith((".", "/")):
            out[parts[1]] = parts[0]
    return out


def _host_file(host: str, certs: Path) -> Path:
    """A bind mount's host path; `deploy/certs/...` maps into a fresh `navtest certs init`."""
    rel = Path(host).as_posix().removeprefix("./")
    if rel.startswith("deploy/certs/"):
        return certs / rel.removeprefix("deploy/certs/")
    return ROOT / rel


def _parse(argv: list[str], where: str) -> Any:
    try:
        return build_parser().parse_args([str(a) for a in argv])
    except SystemExit as e:
        pytest.fail(f"{where}: `navtest {' '.join(map(str, argv))}` rejected by the CLI ({e})")


def _json5(p: Path) -> dict[str, Any]:
    body = "\n".join(ln for ln in p.read_text().splitlines() if not ln.lstrip().startswith("//"))
    d = json.loads(body)
    assert isinstance(d, dict)
    return d


def test_services_exist_with_restart_healthcheck_and_network(compose: dict[str, Any]) -> None:
    svcs = compose["services"]
    rovers = sorted(n for n in svcs if n.startswith("rover-"))
    assert len(rovers) >= 3 and {"rover-1", "rover-2", "rover-3"} <= set(rovers)
    assert {"router", *NAVTEST_SERVICES} <= set(svcs)
    for name, s in svcs.items():
        assert s.get("restart") in ("unless-stopped", "always", "on-failure"), name
        assert s.get("healthcheck", {}).get("test"), f"{name}: no healthcheck"
        assert s.get("networks") == ["trial"], name
    assert set(compose["volumes"]) >= {"recordings", "reports", "journals"}


def test_every_navtest_command_parses_with_the_cli(compose: dict[str, Any]) -> None:
    services = dict(compose["services"])
    checked = 0
    for source, svcs in (("compose.yaml", services), ("compose.devices.yaml", _merged())):
        for name, s in svcs.items():
            if name == "router":
                continue
            assert s["image"].startswith("navtest:") and s["build"]["dockerfile"] == "Dockerfile"
            ns = _parse(s["command"], f"{source}: {name}")
            # clients of the router with explicit endpoints, never the embedded default
            assert ns.mode == "client" and ns.connect == ["tls/router:7447"], name
            assert ns.no_default_endpoint, name
            hc = s["healthcheck"]["test"]
            assert hc[:2] == ["CMD", "navtest"], name
            _parse(hc[2:], f"{source}: {name} healthcheck")
            checked += 1
    ntrip = _load(DEVICES)["x-base-ntrip-command"]
    ns = _parse(ntrip, "compose.devices.yaml: x-base-ntrip-command")
    assert ns.ntrip.startswith("http://")
    assert checked >= 2 * 8


def test_service_ids_match_their_credentials(compose: dict[str, Any]) -> None:
    """Each service connects with the certificate whose CN the ACL expects for its id."""
    trial = load_trial(DEMO)
    seen: set[str] = set()
    for name, s in compose["services"].items():
        if name == "router":
            continue
        ns = _parse(s["command"], name)
        cid = getattr(ns, "id", None) or name.split("-")[0]
        if ns.command == "record":
            cid = "recorder"
        assert ns.zenoh_config == f"/deploy/clients/{cid}.json5", name
        hc = s["healthcheck"]["test"]
        if "--zenoh-config" in hc:
            assert hc[hc.index("--zenoh-config") + 1] == ns.zenoh_config, name
        seen.add(cid)
        if ns.command in ("base", "rover", "evaluator", "record", "viewer"):
            assert ns.trial == "/etc/navtest/trial.toml", name
    assert {r.id for r in trial.rovers} <= seen
    assert {trial.base.id, "evaluator", "recorder", "viewer"} <= seen
    assert seen <= {p.id for p in principals(trial)}


def test_every_mounted_file_exists_and_zenoh_configs_load(
    compose: dict[str, Any], certs: Path
) -> None:
    for name, s in _merged().items():
        mounts = _mounts(s)
        assert mounts, name
        for target, host in mounts.items():
            assert _host_file(host, certs).is_file(), f"{name}: {host} -> {target} missing"
            assert not host.endswith("ca-key.pem"), f"{name}: the CA key must stay off services"
        for v in s.get("volumes", []):
            src = v.split(":")[0]
            if not src.startswith((".", "/")):
                assert src in compose["volumes"], f"{name}: undeclared volume {src}"
        # the Zenoh configuration the service reads, and every file it names, are mounted
        cfg_target = "/deploy/router.json5" if name == "router" else None
        if name != "router":
            ns = _parse(s["command"], name)
            cfg_target = ns.zenoh_config
        assert cfg_target in mounts, f"{name}: {cfg_target} not mounted"
        cfg_path = _host_file(mounts[cfg_target], certs)
        zenoh.Config.from_json5(cfg_path.read_text())
        tls = _json5(cfg_path).get("transport", {}).get("link", {}).get("tls", {})
        assert tls, f"{name}: TLS is not configured"
        for key in (
            "root_ca_certificate",
            "listen_certificate",
            "listen_private_key",
            "connect_certificate",
            "connect_private_key",
        ):
            if key in tls:
                assert tls[key] in mounts, f"{name}: {key} {tls[key]} is not mounted"
        assert tls["enable_mtls"] is True, name


def test_ports_bind_loopback_except_the_router_link(compose: dict[str, Any]) -> None:
    svcs = compose["services"]
    for name, s in svcs.items():
        for port in s.get("ports", []):
            if name == "router":
                # the one port the field reaches: TLS + client certificates + ACL
                assert port == "7447:7447/tcp", port
            else:
                assert port.startswith("127.0.0.1:"), f"{name}: {port} must bind 127.0.0.1"
    assert svcs["viewer"]["ports"] == ["127.0.0.1:8080:8080/tcp"]
    ns = _parse(svcs["viewer"]["command"], "viewer")
    assert ns.port == 8080
    # the REST API of zenohd: bound to the container's loopback, never published
    cmd = svcs["router"]["command"]
    assert cmd[cmd.index("--rest-http-port") + 1].startswith("127.0.0.1:")
    router_cfg = _json5(ROOT / "deploy" / "router.json5")
    assert router_cfg["plugins"]["rest"]["http_port"].startswith("127.0.0.1:")
    assert not any("8000" in p for p in svcs["router"].get("ports", []))


def test_router_image_is_the_installed_zenoh_version(compose: dict[str, Any]) -> None:
    installed = importlib.metadata.version("eclipse-zenoh")
    assert compose["services"]["router"]["image"] == f"eclipse/zenoh:{installed}"
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert f"eclipse-zenoh=={installed}" in deps


def test_router_config_is_secure_and_loads_in_zenoh() -> None:
    text = (ROOT / "deploy" / "router.json5").read_text()
    conf = zenoh.Config.from_json5(text)
    assert json.loads(conf.get_json("mode")) == "router"
    cfg = _json5(ROOT / "deploy" / "router.json5")
    assert cfg["transport"]["link"]["protocols"] == ["tls"]
    assert all(ep.startswith("tls/") for ep in cfg["listen"]["endpoints"])
    assert cfg["scouting"]["multicast"]["enabled"] is False
    acl = cfg["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert _json5(ROOT / "deploy" / "acl.json5")["access_control"] == acl


def test_deploy_files_are_up_to_date(tmp_path: Path) -> None:
    """deploy/ is generated (`navtest acl navtest/data/demo.toml --deploy deploy`): a changed
    generator or trial must be regenerated, never hand-edited."""
    files = write_deployment(load_trial(DEMO), tmp_path)
    for f in files:
        rel = f.relative_to(tmp_path)
        committed = ROOT / "deploy" / rel
        assert committed.is_file(), f"deploy/{rel} missing: regenerate"
        assert committed.read_text() == f.read_text(), f"deploy/{rel} is stale: regenerate"
    extra = {p.name for p in (ROOT / "deploy" / "clients").glob("*.json5")} - {
        f.name for f in files
    }
    assert not extra, f"deploy/clients has files the generator does not make: {extra}"


def test_healthcheck_keys_belong_to_the_mounted_trial(compose: dict[str, Any]) -> None:
    name = load_trial(DEMO).name
    for svc, s in compose["services"].items():
        hc = s["healthcheck"]["test"]
        if "--key" in hc:
            assert hc[hc.index("--key") + 1].startswith(f"navtest/{name}/"), svc


def test_dockerfile_is_multistage_slim_and_non_root() -> None:
    text = (ROOT / "Dockerfile").read_text()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    froms = [ln for ln in lines if ln.startswith("FROM ")]
    assert len(froms) >= 2, "multi-stage build expected"
    assert "slim" in text.split("ARG PYTHON_IMAGE=")[1].splitlines()[0]
    final = lines[lines.index(froms[-1]) :]
    users = [ln for ln in final if ln.startswith("USER ")]
    assert users and not users[-1].split()[1].startswith(("root", "0")), users
    assert not [ln for ln in final if "build-essential" in ln or "gcc" in ln]
    assert any(ln.startswith("COPY --from=build") for ln in final)
    assert 'ENTRYPOINT ["navtest"]' in final
    # everything the Dockerfile copies exists
    for ln in lines:
        if ln.startswith("COPY ") and "--from" not in ln:
            for src in ln.split()[1:-1]:
                assert (ROOT / src).exists(), f"Dockerfile copies missing {src}"


def test_dockerignore_keeps_secrets_out_of_the_image() -> None:
    patterns = [
        ln.strip()
        for ln in (ROOT / ".dockerignore").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    assert patterns[0] == "**", "allow-list build context expected"
    assert "deploy/certs/" in patterns and "deploy/passwords.txt" in patterns
    assert not [p for p in patterns if p.startswith("!deploy")]
    assert "certs/" in (ROOT / "deploy" / ".gitignore").read_text()


def test_env_example_documents_every_variable() -> None:
    used = set()
    for p in (COMPOSE, DEVICES):
        used |= {m.group(1) for m in _VAR.finditer(p.read_text())}
    example = (ROOT / "deploy" / "compose.env.example").read_text()
    documented = {
        ln.split("=", 1)[0] for ln in example.splitlines() if "=" in ln and not ln.startswith("#")
    }
    assert used == documented, (used - documented, documented - used)


def test_health_reports_unhealthy_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from navtest_cli.main import main

    assert main(["health", "--fresh", str(tmp_path)]) == 1
    assert "no file" in capsys.readouterr().err
    old = tmp_path / "old.mcap"
    old.write_bytes(b"x")
    os.utime(old, (time.time() - 120, time.time() - 120))
    assert main(["health", "--fresh", str(tmp_path), "--max-age", "60"]) == 1
    assert main(["health", "--fresh", str(tmp_path), "--max-age", "600"]) == 0
    assert main(["health", "--url", "http://127.0.0.1:9/", "--timeout", "1"]) == 1
    assert main(["health"]) == 2  # nothing to check is a usage error
