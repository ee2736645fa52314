"""`navtest acl TRIAL.toml`: the Zenoh router's `access_control` block, generated from a trial.

Subjects are the trial's principals (see navtest.deploy.certs.principals), matched by the
common name of their TLS client certificate or, with `usrpwd`, by their Zenoh username.
Default permission is deny; each principal gets exactly what its process needs:

    base <b>     publishes  navtest/<t>/base/<b>/**
    rover <r>    publishes  navtest/<t>/rover/<r>/**; subscribes navtest/<t>/base/**;
                 answers queries on navtest/<t>/rover/<r>/journal only (journal backfill)
    evaluator    publishes  navtest/<t>/eval/** and navtest/<t>/evaluator/evaluator/**;
                 answers queries on both; subscribes navtest/<t>/**;
                 queries navtest/<t>/rover/*/journal (backfill of lost fixes)
    recorder     subscribes navtest/<t>/**; queries navtest/<t>/rover/*/journal (backfill of
                 fixes missing from the recording); writes nothing
    viewer       subscribes navtest/<t>/**; publishes navtest/<t>/control/** only;
                 queries navtest/<t>/eval/**
    operator     publishes  navtest/<t>/control/**; queries and subscribes navtest/<t>/eval/**
    client <c>   (each `--client`) subscribes navtest/<t>/**; queries navtest/<t>/eval/**;
                 writes nothing (a notebook, a dashboard)

Flows are as the router sees them: `ingress` = from that client into the router, `egress` =
from the router to that client. Two rules are easy to forget and silently break delivery
(PLATFORM-NOTES "ACL traps"; tests/test_acl.py proves each is needed):

* a publisher needs egress `declare_subscriber` on its keys: a client's declared publisher
  sends nothing until the router tells it that a matching subscriber exists;
* advanced pub/sub (zenoh.ext) works on `<key>/@adv/...` keys, which `**` never matches
  (`@` chunks are verbatim), with queries/replies for history, liveliness tokens for publisher
  detection and heartbeats: each principal gets those messages on the `@adv` keys of what it
  publishes (publisher side) or subscribes (subscriber side, which may not reply or put).

Rule ids are stable (`<principal>.<purpose>`) so a deployment can diff two generated ACLs.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from navtest import keys
from navtest.deploy.certs import Principal, principals
from navtest.errors import ConfigError
from navtest.trial import Trial

PUT = ["put", "delete"]
ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]
AUTH_MODES = ("cert", "usrpwd")


def adv(key: str) -> str:
    """The advanced pub/sub keys under `key` (a `.../**` or exact key): `<prefix>/**/@adv/**`.
    `**` does not match the verbatim `@adv` chunk, so these must be listed on their own."""
    prefix = key[: -len("/**")] if key.endswith("/**") else key
    return f"{prefix}/**/@adv/**"


def adv_sub(key: str) -> str:
    """Where advanced subscribers of `key` put their liveliness token: `<prefix>/**/@adv/sub/**`."""
    prefix = key[: -len("/**")] if key.endswith("/**") else key
    return f"{prefix}/**/@adv/sub/**"


@dataclass(frozen=True)
class Grants:
    """What one principal may do, as key expressions (before they become rules)."""

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    #: it declares queryables on these and replies to queries
    answer: tuple[str, ...] = ()
    #: it sends `get` on these
    query: tuple[str, ...] = ()
    extra: tuple[dict[str, Any], ...] = field(default=())


def grants_for(trial: Trial, p: Principal) -> Grants:
    """The key expressions principal `p` may use in `trial` (see the module docstring)."""
    t = trial.name
    everything = keys.trial_all(t)
    if p.role == "base":
        own = keys.base_all(t, p.id)
        return Grants(publish=(own,), subscribe=(own,))
    if p.role == "rover":
        own = keys.rover_all(t, p.id)
        return Grants(
            publish=(own,),
            subscribe=(own, f"{keys.trial_root(t)}/base/**"),
            # its backfill queryable (rover_agent.backfill), nothing else of its keys
            answer=(keys.rover_journal(t, p.id),),
        )
    if p.role == "evaluator":
        own_status = f"{keys.trial_root(t)}/evaluator/{p.id}/**"
        return Grants(
            publish=(keys.eval_all(t), own_status),
            subscribe=(everything,),
            answer=(keys.eval_all(t), own_status),
            # journal backfill of fixes the network lost (evaluator.backfill)
            query=(keys.rover_journal(t, "*"),),
        )
    if p.role == "recorder":
        # journal backfill of fixes missing from the recording (evaluator.recorder)
        return Grants(subscribe=(everything,), query=(keys.rover_journal(t, "*"),))
    if p.role == "viewer":
        return Grants(
            publish=(keys.control_all(t),),
            subscribe=(everything,),
            query=(keys.eval_all(t),),
        )
    if p.role == "operator":
        return Grants(
            publish=(keys.control_all(t),),
            subscribe=(keys.eval_all(t), keys.control_all(t)),
            query=(keys.eval_all(t),),
        )
    if p.role == "client":
        # an extra read-only client (a notebook, a dashboard)
        return Grants(subscribe=(everything,), query=(keys.eval_all(t),))
    raise ConfigError(f"principal {p.id!r}: unknown role {p.role!r}")


def _rule(rid: str, flows: list[str], messages: list[str], key_exprs: Sequence[str]) -> Any:
    return {
        "id": rid,
        "permission": "allow",
        "flows": flows,
        "messages": messages,
        "key_exprs": sorted(set(key_exprs)),
    }


def rules_for(
    p: Principal, g: Grants, scope: str, *, advanced: bool = True
) -> list[dict[str, Any]]:
    """Zenoh ACL rules (allow) implementing grants `g` for principal `p`.

    `scope` is the trial's `navtest/<t>/**`. Rules that let the router *tell* the principal
    about the other side (egress declare_subscriber to a publisher, egress query to a
    queryable, egress declare_queryable to a querier) carry the other side's key expression,
    often a wildcard such as `navtest/<t>/rover/*/fix`; a rule only matches when its key
    includes the message's key, so a rule on `rover/r1/**` would never pass the evaluator's
    `rover/*/fix` subscription to rover r1 and r1's fixes would go nowhere. Those rules are
    scoped to the whole trial; what a principal may *write* (put, reply, its own queryables
    and tokens) stays on its own keys."""
    out: list[dict[str, Any]] = []
    n = p.id
    scope_adv = adv(scope)
    if g.publish:
        out.append(_rule(f"{n}.publish", ["ingress"], PUT, g.publish))
        # the trap: without it a declared publisher never learns of subscribers, sends nothing
        out.append(_rule(f"{n}.publish-delivery", ["egress"], ["declare_subscriber"], [scope]))
    if g.subscribe:
        out.append(_rule(f"{n}.subscribe", ["ingress"], ["declare_subscriber"], g.subscribe))
        out.append(_rule(f"{n}.subscribe-delivery", ["egress"], PUT, g.subscribe))
    if g.answer:
        out.append(_rule(f"{n}.queryable", ["ingress"], ["declare_queryable", "reply"], g.answer))
        out.append(_rule(f"{n}.queryable-delivery", ["egress"], ["query"], [scope]))
    if g.query:
        out.append(_rule(f"{n}.query", ["ingress"], ["query"], g.query))
        out.append(_rule(f"{n}.query-delivery", ["egress"], ["reply"], g.query))
        out.append(_rule(f"{n}.query-routing", ["egress"], ["declare_queryable"], [scope]))
    if advanced:
        if g.publish:
            # AdvancedPublisher: heartbeat puts, its cache's queryable and replies, and its
            # liveliness token (publisher detection), all under <key>/@adv/pub/<zid>/...;
            # it also learns of advanced subscribers by their subscriptions and tokens
            # (its cache replies carry the sample's own key, hence the plain keys too)
            pub_adv = [adv(k) for k in g.publish]
            out.append(
                _rule(
                    f"{n}.adv-publish",
                    ["ingress"],
                    [*PUT, "declare_queryable", "reply", "liveliness_token"],
                    pub_adv,
                )
            )
            out.append(_rule(f"{n}.adv-publish-replies", ["ingress"], ["reply"], g.publish))
            out.append(
                _rule(
                    f"{n}.adv-publish-delivery",
                    ["egress"],
                    ["declare_subscriber", "query", "liveliness_token"],
                    [scope_adv],
                )
            )
        if g.subscribe:
            # AdvancedSubscriber: history/recovery queries, a liveliness subscriber and query to
            # detect publishers, its own token; it may never put or reply on these keys
            sub_adv = [adv(k) for k in g.subscribe]
            out.append(
                _rule(
                    f"{n}.adv-subscribe",
                    ["ingress"],
                    [
                        "declare_subscriber",
                        "query",
                        "declare_liveliness_subscriber",
                        "liveliness_query",
                    ],
                    sub_adv,
                )
            )
            # subscriber detection: its token lives under <key>/@adv/sub/ only, so it cannot
            # pose as a publisher (<key>/@adv/pub/...) of someone else's keys
            out.append(
                _rule(
                    f"{n}.adv-subscribe-token",
                    ["ingress"],
                    ["liveliness_token"],
                    [adv_sub(k) for k in g.subscribe],
                )
            )
            out.append(
                _rule(
                    f"{n}.adv-subscribe-delivery",
                    ["egress"],
                    [*PUT, "reply", "declare_queryable", "liveliness_token"],
                    sub_adv,
                )
            )
            # history and recovered samples come back as replies on the samples' own keys
            out.append(_rule(f"{n}.adv-subscribe-history", ["egress"], ["reply"], g.subscribe))
    for i, extra in enumerate(g.extra):
        out.append({"id": f"{n}.extra{i}", **extra})
    return out


def build_acl(
    trial: Trial,
    *,
    auth: str = "cert",
    advanced: bool = True,
    omit_rules: Sequence[str] = (),
    extra_clients: Sequence[str] = (),
) -> dict[str, Any]:
    """The `access_control` block (a JSON-able dict) for `trial`.

    `auth` is "cert" (subjects by TLS client-certificate common name) or "usrpwd" (by Zenoh
    username). `advanced=False` leaves out the `@adv` rules (plain publishers only).
    `omit_rules` drops rules by id (tests use it to prove each rule is needed).
    `extra_clients` are the read-only clients of `navtest certs init --client ID`."""
    if auth not in AUTH_MODES:
        raise ConfigError(f"auth {auth!r}: expected one of {', '.join(AUTH_MODES)}")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    scope = keys.trial_all(trial.name)
    for p in principals(trial, extra_clients):
        prules = [
            r
            for r in rules_for(p, grants_for(trial, p), scope, advanced=advanced)
            if r["id"] not in omit_rules
        ]
        rules += prules
        sid = f"{p.role}:{p.id}"
        subj: dict[str, Any] = {"id": sid}
        if auth == "cert":
            subj["cert_common_names"] = [p.id]
        else:
            subj["usernames"] = [p.id]
        subjects.append(subj)
        if prules:
            policies.append({"id": sid, "subjects": [sid], "rules": [r["id"] for r in prules]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def rule_ids(acl: dict[str, Any]) -> list[str]:
    """Every rule id of an ACL block, in order."""
    return [str(r["id"]) for r in acl["rules"]]


def to_json5(obj: Any, header: str = "") -> str:
    """Pretty JSON (valid JSON5) with an optional `//` comment header; ends with a newline."""
    lines = [f"// {h}" if h else "//" for h in header.splitlines()] if header else []
    return "\n".join([*lines, json.dumps(obj, indent=2)]) + "\n"
