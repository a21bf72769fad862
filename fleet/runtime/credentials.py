"""The locked-down bus: every component its own Zenoh identity, and the router's access control.

What: :func:`access_control` builds the router's Zenoh ``access_control`` section from who may put
what (:data:`fleet.wire.keys.PUTS`, :func:`fleet.wire.keys.puts_of`): the default is deny; a robot
may put only on its own ``robot/<id>/*`` keys and declare only its own liveliness token; the world,
the relay, the supervisor and the ``cli`` identity put only on their keys (the relay alone answers
``netem/*`` queries, the supervisor and ``cli`` alone ask them); every identity may subscribe to
the run.  Another router (a second site joined over mutual TLS) is trusted with the puts of every
component, since it enforces the rules on its own clients.  A denied put returns no error to the
sender and reaches nobody.

:func:`usrpwd_lockdown` makes per-run random secrets (one 0600 credentials file per component, the
router's dictionary, the ACL file); :func:`tls_lockdown` uses the certificates of ``fleet certs``
(the ACL matches certificate common names).

Why: without it anyone who reaches the router can forge ticks, commands or other robots' packets.
"""
from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from fleet.runtime.pki import names_missing, read_manifest
from fleet.wire import keys
from fleet.wire.errors import UserError
from fleet.wire.zconfig import CREDENTIALS_VERSION

ROUTER = "router"
READ_MESSAGES = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
# what the router forwards to any identity (the ingress rules decide what enters)
FORWARD_MESSAGES = ("put", "delete", "liveliness_token", "query", "reply")


@dataclass(frozen=True)
class Subject:
    """One identity as the router's ACL sees it: a usrpwd user name or a certificate common name."""

    name: str
    user: str | None = None
    cert_cn: str | None = None

    def acl(self) -> dict:
        d: dict = {"id": self.name}
        if self.user is not None:
            d["usernames"] = [self.user]
        if self.cert_cn is not None:
            d["cert_common_names"] = [self.cert_cn]
        return d


def _rule(rid: str, messages: Sequence[str], key_exprs: Iterable[str], flows: Sequence[str]) -> dict:
    return {"id": rid, "permission": "allow", "messages": list(messages), "flows": list(flows),
            "key_exprs": sorted(set(key_exprs))}


def component_rules(prefix: str, name: str) -> list[dict]:
    """The ingress rules of one component (a router peer gets the union of every component's)."""
    full = lambda rels: [keys.full(prefix, k) for k in rels]  # noqa: E731
    if name.startswith(ROUTER):
        puts = keys.every_put()
        queries = {k for v in keys.QUERIES.values() for k in v}
        rules = [_rule(f"{name}:put", ("put",), full(puts), ["ingress"]),
                 _rule(f"{name}:token", ("liveliness_token",), full([keys.ALIVE]), ["ingress"]),
                 _rule(f"{name}:query", ("query",), full(queries), ["ingress"]),
                 _rule(f"{name}:serve", ("declare_queryable", "reply"), full(queries), ["ingress"])]
        return rules
    rules = [_rule(f"{name}:token", ("liveliness_token",), full([keys.alive(name)]), ["ingress"])]
    if keys.puts_of(name):
        rules.append(_rule(f"{name}:put", ("put",), full(keys.puts_of(name)), ["ingress"]))
    if keys.QUERIES.get(name):
        rules.append(_rule(f"{name}:query", ("query",), full(keys.QUERIES[name]), ["ingress"]))
    if keys.QUERYABLES.get(name):
        rules.append(_rule(f"{name}:serve", ("declare_queryable", "reply"), full(keys.QUERYABLES[name]),
                           ["ingress"]))
    return rules


def access_control(prefix: str, subjects: Sequence[Subject]) -> dict:
    """The router's ``access_control`` section for the run under ``prefix`` (``**``: any run)."""
    everything = keys.full(prefix, "**")
    rules = [_rule("read", READ_MESSAGES, [everything], ["ingress", "egress"]),
             _rule("forward", FORWARD_MESSAGES, [everything], ["egress"])]
    policies = [{"id": "fleet", "rules": ["read", "forward"], "subjects": [s.name for s in subjects]}]
    for s in subjects:
        own = component_rules(prefix, s.name)
        rules += own
        policies.append({"id": f"{s.name}:own", "rules": [r["id"] for r in own], "subjects": [s.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [s.acl() for s in subjects], "policies": policies}


@dataclass(frozen=True)
class Lockdown:
    """A run's identities: a credentials file per component and the router's options."""

    scheme: str                  # the endpoints' protocol: "tcp" (usrpwd) or "tls"
    files: dict[str, Path]       # component name -> its credentials file
    router_args: tuple[str, ...]

    def args_for(self, name: str) -> list[str]:
        """``--credentials FILE`` for component ``name``."""
        return ["--credentials", str(self.files[name])]


def write_private(path: Path, text: str) -> Path:
    """Write ``text`` to ``path``, created readable by its owner only."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)
    return path


def usrpwd_lockdown(out: Path, prefix: str, names: Sequence[str]) -> Lockdown:
    """Random per-run user/password per component in ``out``, the router's dictionary and ACL."""
    cred_dir = out / "credentials"
    cred_dir.mkdir(mode=0o700, exist_ok=True)
    files: dict[str, Path] = {}
    lines = []
    for name in names:
        user, password = f"{name}-{secrets.token_hex(4)}", secrets.token_urlsafe(24)
        lines.append(f"{user}:{password}")
        doc = {"v": CREDENTIALS_VERSION, "name": name, "usrpwd": {"user": user, "password": password}}
        files[name] = write_private(cred_dir / f"{name}.json", json.dumps(doc))
    dictionary = write_private(cred_dir / "router.dictionary", "\n".join(lines) + "\n")
    router = write_private(cred_dir / "router.json", json.dumps(
        {"v": CREDENTIALS_VERSION, "name": ROUTER, "usrpwd": {"dictionary_file": dictionary.name}}))
    subjects = [Subject(n, user=line.split(":", 1)[0]) for n, line in zip(names, lines)]
    acl = write_private(cred_dir / "router-acl.json", json.dumps(access_control(prefix, subjects)))
    return Lockdown("tcp", files, ("--credentials", str(router), "--acl", str(acl)))


def tls_subjects(names: Iterable[str]) -> list[Subject]:
    """ACL subjects matched by certificate common name (the component name, as ``fleet certs``)."""
    return [Subject(n, cert_cn=n) for n in names]


def tls_lockdown(certs: Path, out: Path, prefix: str, names: Sequence[str], router: str = ROUTER) -> Lockdown:
    """The certificates of ``fleet certs`` in ``certs`` for ``names``; the ACL written to ``out``."""
    manifest = read_manifest(certs)
    missing = names_missing(certs, [router, *names])
    if missing:
        raise UserError("--tls-dir", f"{certs}: no certificate for {', '.join(missing)} "
                                     f"(make them with fleet certs {certs} --robots N)")
    peers = [r for r in manifest["routers"] if r != router]
    acl = access_control(prefix, tls_subjects([*names, *peers]))
    acl_file = write_private(out / "router-acl.json", json.dumps(acl))
    files = {n: certs / f"{n}.json" for n in names}
    return Lockdown("tls", files, ("--credentials", str(certs / f"{router}.json"), "--acl", str(acl_file)))
