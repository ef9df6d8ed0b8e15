"""Secure deployment with Zenoh's own machinery: TLS with client certificates (mTLS) on every
link, and access control on the router by certificate identity.

A directory made by `lucidgames certs DIR` holds `ca.pem` and, per role, `<role>.pem` and
`<role>-key.pem`; a certificate's common name is its role. Every process but the router is a
Zenoh client with no listener of its own, so all its traffic passes the router's rules:

- worker: declares the `<ns>/workers/**` queryables and tokens, and answers queries there;
- coordinator: queries the workers, follows their tokens, takes observations, puts controls,
  errors, reports and predictions, serves the latest of each and the belief, holds its scene's
  token;
- sensor: puts observations (through `session.put` or a declared publisher, which must learn of
  the coordinator's subscriber), follows controls and errors and may get the latest (a robot's
  perception, the simulator);
- viewer: gets the belief and the latest outputs and follows what the coordinator publishes.

What a rule does not allow is denied. Rules name flows as the router sees them: ingress is
what a client sends the router, egress what the router sends the client. Every role may ask
the router which namespace it covers (`keys.router_info`), so that a client of another
namespace is told, not silently denied.
"""

from __future__ import annotations

import json
import os

import zenoh

from . import keys

ROLES = ("router", "coordinator", "worker", "sensor", "viewer")
# written by `lucidgames certs --workers N --scene S`: the per-worker and per-scene identities
# whose certificates the router's rules then admit, in place of the shared worker and
# coordinator ones
IDENTITIES_FILE = "identities.json"


def identity_role(identity: str) -> str:
    """The role of a certificate's identity (its common name): a role itself, `worker-<name>`
    (one worker's own) or `coordinator-<scene>` (the coordinator of that scene only)."""
    if identity in ROLES:
        return identity
    role, sep, rest = identity.partition("-")
    if sep and role in ("worker", "coordinator") and rest and "." not in rest:
        keys.worker_id(rest)  # a single plain key segment, as a worker id or a scene
        return role
    raise ValueError(f"identity {identity!r}: one of {ROLES}, worker-<name> or coordinator-<scene>")


def cert_files(directory: str, identity: str) -> dict[str, str]:
    """The files of `identity` (a role, or a per-worker or per-scene identity) in a
    certificate directory: ca, cert, key (paths)."""
    identity_role(identity)
    return {"ca": os.path.join(directory, "ca.pem"), "cert": os.path.join(directory, f"{identity}.pem"),
            "key": os.path.join(directory, f"{identity}-key.pem")}


def read_identities(directory: str) -> dict[str, list[str]]:
    """The per-worker identities and the scenes with a coordinator certificate of their own
    that `directory` was made with ({"workers": [...], "scenes": [...]}, empty lists when it has
    no IDENTITIES_FILE)."""
    path = os.path.join(directory, IDENTITIES_FILE)
    if not os.path.isfile(path):
        return {"workers": [], "scenes": []}
    with open(path) as f:
        got = json.load(f)
    out = {k: list(got.get(k, [])) for k in ("workers", "scenes")}
    for w in out["workers"]:
        if identity_role(w) != "worker" or w == "worker":
            raise ValueError(f"{path}: {w!r} is no per-worker identity")
    for sc in out["scenes"]:
        identity_role(f"coordinator-{sc}")
    return out


def pick_identity(directory: str, role: str, scene: str | None = None, identity: str | None = None) -> str:
    """The identity a process of `role` takes from a certificate directory: `identity` when
    given (of that role); a coordinator of a scene with a certificate of its own takes it; a
    worker must name its own where the directory was made with per-worker ones."""
    made = read_identities(directory)
    if identity is not None:
        if identity_role(identity) != role:
            raise ValueError(f"--identity {identity!r} is no {role}'s")
        return identity
    if role == "coordinator" and scene in made["scenes"]:
        return f"coordinator-{scene}"
    if role == "worker" and made["workers"]:
        raise ValueError(f"--secure {directory}: the router admits only per-worker certificates "
                         f"({', '.join(made['workers'])}); give --identity")
    return role


def check_cert_dir(directory: str, role: str) -> dict[str, str]:
    files = cert_files(directory, role)
    missing = [p for p in files.values() if not os.path.isfile(p)]
    if missing:
        raise ValueError(f"--secure {directory}: missing {missing} (make them with `lucidgames certs {directory}`)")
    return files


def tls_settings(directory: str, role: str, check_files: bool = True) -> dict:
    """The `transport/link/tls` section of `role`: mutual TLS with the directory's CA."""
    f = check_cert_dir(directory, role) if check_files else cert_files(directory, role)
    side = "listen" if role == "router" else "connect"
    # a client must enable mTLS too, or its certificate is not sent; a link whose certificate
    # (either side's) expires is closed then, not kept for as long as it lasts
    return {"root_ca_certificate": f["ca"], f"{side}_certificate": f["cert"], f"{side}_private_key": f["key"],
            "enable_mtls": True, "verify_name_on_connect": True, "close_link_on_expiration": True}


def _rule(rid: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    return {"id": rid, "messages": messages, "flows": [flow], "key_exprs": key_exprs, "permission": "allow"}


def _role_rules(ns: str, scene: str | None = None, workers: list[str] | None = None) -> dict[str, list[dict]]:
    """Each role's rules over every scene of `ns`, or over the one `scene`; the worker's over
    every worker key, or over those of `workers` (key expressions)."""
    k = keys.scene_wildcards(ns, scene)
    W, obs, out, bel, tok = k["workers"], k["observation"], k["outputs"], k["belief"], k["coordinator"]
    own = W if workers is None else workers
    live_follow = ["declare_liveliness_subscriber", "liveliness_query"]
    return {
        "worker": [_rule("worker-in", ["declare_queryable", "reply", "liveliness_token"], "ingress", own),
                   _rule("worker-out", ["query"], "egress", own)],
        "coordinator": [
            _rule("coord-workers-in", live_follow, "ingress", W),
            _rule("coord-solve-in", ["query"], "ingress", k["solve"]),
            _rule("coord-workers-out", ["reply", "liveliness_token"], "egress", W),
            _rule("coord-obs-in", ["declare_subscriber"], "ingress", obs),
            _rule("coord-obs-out", ["put"], "egress", obs),
            _rule("coord-outputs-in", ["put"], "ingress", out + bel),
            _rule("coord-latest-in", ["declare_queryable", "reply"], "ingress", out + bel),
            _rule("coord-latest-out", ["query"], "egress", out + bel),
            _rule("coord-token-in", ["liveliness_token"] + live_follow, "ingress", tok),
            _rule("coord-token-out", ["liveliness_token"], "egress", tok),
        ],
        "sensor": [_rule("sensor-in", ["put"], "ingress", obs),
                   _rule("sensor-token-in", ["liveliness_query"], "ingress", tok),
                   _rule("sensor-token-out", ["liveliness_token"], "egress", tok),
                   _rule("sensor-publisher-out", ["declare_subscriber"], "egress", obs),
                   _rule("sensor-follow-in", ["declare_subscriber", "query"], "ingress", out),
                   _rule("sensor-follow-out", ["put", "reply"], "egress", out)],
        "viewer": [_rule("viewer-in", ["query", "declare_subscriber"], "ingress", bel + out),
                   _rule("viewer-token-in", ["liveliness_query"], "ingress", tok),
                   _rule("viewer-token-out", ["liveliness_token"], "egress", tok),
                   _rule("viewer-out", ["reply", "put"], "egress", bel + out)],
    }


ROUTER_INFO_TIMEOUT_S = 3.0  # [s] for the router's answer; an older router has none


def serve_router_info(session: zenoh.Session, ns: str):
    """The router's queryable that answers the namespace it covers, as JSON."""
    body = json.dumps({"namespace": ns}).encode()

    def on_query(q: zenoh.Query) -> None:
        try:
            q.reply(keys.router_info(), body, encoding=zenoh.Encoding("application/json"))
        finally:
            q.drop()
    return session.declare_queryable(keys.router_info(), on_query)


def check_router_covers(session: zenoh.Session, ns: str, where: list[str]) -> None:
    """Raises a RuntimeError when the secured router at `where` covers another namespace than
    `ns`: its rules would deny all this process does, without a word."""
    for r in session.get(keys.router_info(), timeout=ROUTER_INFO_TIMEOUT_S):
        if r.ok is None:
            continue
        try:
            theirs = json.loads(r.ok.payload.to_bytes()).get("namespace")
        except (ValueError, AttributeError):
            continue
        if theirs != ns:
            raise RuntimeError(f"the secured router at {', '.join(where)} covers namespace {theirs!r}, not {ns!r}: "
                               f"use --namespace {theirs}, or start the router with --namespace {ns}")


def access_control(ns: str, identities: dict[str, list[str]] | None = None) -> dict:
    """The router's `access_control` section for namespace `ns`: each identity's rules, its
    subject the certificates of that common name. With per-worker `identities` ("workers"),
    each worker's certificate may serve only its own ids and the shared worker certificate
    nothing; with per-scene ones ("scenes"), each such scene's coordinator certificate only that
    scene, and the shared coordinator certificate only the other scenes' keys (none of those
    scenes', and still every worker key)."""
    made = identities or {"workers": [], "scenes": []}
    by_identity = _role_rules(ns)
    if made["workers"]:
        del by_identity["worker"]
        for w in made["workers"]:
            by_identity[w] = _role_rules(ns, workers=keys.identity_workers(ns, w))["worker"]
    for sc in made["scenes"]:
        by_identity[f"coordinator-{sc}"] = _role_rules(ns, scene=sc)["coordinator"]
    if made["scenes"]:
        # the shared coordinator certificate keeps the workers and every other scene: Zenoh's
        # deny rules win over allow rules, so these scenes' keys are denied it
        shared = by_identity["coordinator"]
        denied = [dict(r, permission="deny", id=f"{r['id']}-not-{sc}", key_exprs=theirs["key_exprs"])
                  for sc in made["scenes"] for r, theirs in zip(shared, _role_rules(ns, scene=sc)["coordinator"])
                  if not r["id"].startswith("coord-workers")]
        by_identity["coordinator"] = shared + denied
    for who, rs in by_identity.items():
        rs += [_rule(f"{who}-router-info-in", ["query"], "ingress", [keys.router_info()]),
               _rule(f"{who}-router-info-out", ["reply"], "egress", [keys.router_info()])]
        if who not in ROLES:  # rule ids are unique across the section
            for r in rs:
                r["id"] = f"{who}:{r['id']}"
    rules = [r for rs in by_identity.values() for r in rs]
    subjects = [{"id": who, "cert_common_names": [who]} for who in by_identity]
    policies = [{"id": f"{who}-policy", "subjects": [who], "rules": [r["id"] for r in rs]}
                for who, rs in by_identity.items()]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _max_message_bytes() -> int:
    from .session import MAX_MESSAGE_BYTES  # the session module builds on this one

    return MAX_MESSAGE_BYTES


def secure_settings(directory: str, role: str, ns: str, connect: list[str], listen: list[str],
                    check_files: bool = True) -> dict:
    """The whole Zenoh configuration of a secured process whose certificate is `role`'s (a role,
    or a per-worker or per-scene identity: `identity_role`), as a mapping."""
    for ep in connect + listen:
        if not ep.startswith("tls/"):
            raise ValueError(f"--secure: endpoint {ep!r} is not TLS; use tls/HOST:PORT")
    cfg = {"mode": "router" if role == "router" else "client",
           "scouting": {"multicast": {"enabled": False}},
           "transport": {"link": {"tls": tls_settings(directory, role, check_files),
                                  "rx": {"max_message_size": _max_message_bytes()}}},
           "listen": {"endpoints": listen}}
    if role == "router":
        if not listen:
            raise ValueError("--secure: the router needs --listen tls/HOST:PORT")
        cfg["access_control"] = access_control(ns, read_identities(directory))
    else:
        if not connect:
            raise ValueError("--secure: connect to the router with --connect tls/HOST:PORT")
        if listen:
            raise ValueError("--secure: only the router listens; every other process connects to it")
        cfg["connect"] = {"endpoints": connect}
    return cfg


def secure_json5(directory: str, role: str, ns: str, connect: list[str], listen: list[str]) -> str:
    return json.dumps(secure_settings(directory, role, ns, connect, listen), indent=2)


def deploy_file(role: str, directory: str = "certs", ns: str = keys.DEFAULT_NAMESPACE,
                endpoint: str = "tls/127.0.0.1:7447") -> str:
    """The text of `deploy/secure/<role>.json5`: the configuration `--secure` builds, for a
    certificate directory `certs/` beside it and the router at `endpoint`."""
    listen, connect = ([endpoint], []) if role == "router" else ([], [endpoint])
    body = json.dumps(secure_settings(directory, role, ns, connect, listen, check_files=False), indent=2)
    return (f"// the `{role}` of a secured pool (namespace {ns!r}, router at {endpoint}), as `--secure certs`\n"
            f"// sets it; made by `protocol.secure.deploy_file`. Use it with `--config` from the folder that\n"
            f"// holds certs/ (`lucidgames certs certs`).\n{body}\n")
