"""Zenoh session configuration shared by every process: `--connect`, `--listen`, `--config`.

On the embedded default everything stays on loopback with multicast scouting off. The
hosting session (the coordinator, `lucidgames run`, or `lucidgames router`) listens on
tcp/127.0.0.1:7447; the others connect there and listen on a loopback port of their own
(tcp/127.0.0.1:0) unless told otherwise (`--listen`).
Connections are retried in the background, so the order in which processes start does not
matter. `--secure DIR` makes the session a TLS client of a secured router instead (see
`protocol.secure`).
"""

from __future__ import annotations

import argparse
import json
import sys

import zenoh

from . import secure as _secure

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
TLS_CONNECT_TIMEOUT_MS = 5000
LEASE_MS = 3000  # a frozen peer is declared dead after about this long
# [bytes] the largest message a session takes (Zenoh's default is 1 GiB): four times a solve
# request's limit, sixteen times an observation's
MAX_MESSAGE_BYTES = 16 << 20


def add_connection_args(p: argparse.ArgumentParser, secure: bool = True) -> None:
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.5:7447")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable); listening beyond loopback exposes this process")
    p.add_argument("--config", default=None, metavar="FILE", help="Zenoh JSON5 configuration file")
    if secure:
        p.add_argument("--secure", default=None, metavar="DIR",
                       help="TLS with client certificates from DIR (`lucidgames certs DIR`), through a secured router")


def make_config(connect: list[str] | None = None, listen: list[str] | None = None,
                config_file: str | None = None, host: bool = False, mode: str = "peer",
                secure: tuple[str, str, str] | None = None) -> zenoh.Config:
    """A Zenoh config. host=True: listen on DEFAULT_ENDPOINT unless told otherwise (or unless
    connecting elsewhere); otherwise connect to DEFAULT_ENDPOINT unless told otherwise.
    secure=(certificate directory, role, namespace): a secured process (`protocol.secure`)."""
    connect, listen = list(connect or []), list(listen or [])
    if secure is not None:
        if config_file:
            raise ValueError("--secure and --config: give one of them")
        directory, role, ns = secure
        cfg = zenoh.Config.from_json5(_secure.secure_json5(directory, role, ns, connect, listen))
        _timing(cfg)
        # a client's open fails unless it connects in time, and a TLS handshake can take longer
        cfg.insert_json5("connect/timeout_ms", str(TLS_CONNECT_TIMEOUT_MS))
        return cfg
    if config_file:
        cfg = zenoh.Config.from_file(config_file)
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        _timing(cfg)
        if host and not connect:
            listen = listen or [DEFAULT_ENDPOINT]
        else:
            connect = connect or [DEFAULT_ENDPOINT]
            # a peer that only connects sees nothing of a router's other clients (no liveliness
            # token, no reply): it listens, on a loopback port of its own, never beyond
            listen = listen or [LOOPBACK_ANY_PORT]
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    return cfg


def _timing(cfg: zenoh.Config) -> None:
    """The lease, connection retries and the message size limit every session of ours has."""
    cfg.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    cfg.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    cfg.insert_json5("connect/timeout_ms", "100")
    cfg.insert_json5("connect/exit_on_failure", "false")
    cfg.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))


def config_from_args(a, host: bool = False, mode: str = "peer", role: str | None = None) -> zenoh.Config:
    """The config of a command's session; `role` is its certificate's with `--secure`."""
    secure = None
    if getattr(a, "secure", None):
        if role is None:
            raise ValueError("--secure: this command has no role to take a certificate for")
        secure = (a.secure, role, a.namespace)
    return make_config(a.connect, a.listen, a.config, host=host, mode=mode, secure=secure)


def exposed_endpoints(cfg: zenoh.Config) -> list[str]:
    """The listen endpoints of `cfg` reachable beyond this machine without TLS."""
    listen = json.loads(cfg.get_json("listen/endpoints") or "[]")
    if isinstance(listen, dict):  # per-mode endpoints: any of them
        listen = [ep for eps in listen.values() for ep in eps]
    out = []
    for ep in listen:
        proto, _, rest = ep.partition("/")
        host = rest.split("#")[0].rsplit(":", 1)[0].strip("[]")
        if proto in ("tcp", "udp", "quic", "ws") and host not in ("localhost", "::1") and not host.startswith("127."):
            out.append(ep)
    return out


def open_session(cfg: zenoh.Config) -> zenoh.Session:
    """zenoh.open, with an error a user can act on when a listen endpoint is taken, and a
    warning when it listens beyond this machine without TLS."""
    exposed = exposed_endpoints(cfg)
    if exposed:
        print(f"lucidgames: warning: listening on {', '.join(exposed)} without --secure: any process that "
              "reaches it can read everything and put forged observations, controls, errors and beliefs "
              "(docs/security.md)", file=sys.stderr)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        text = str(exc)
        if "Address already in use" not in text:
            raise RuntimeError(f"zenoh could not open a session: {text.split(' at /')[0]}") from None
        listen = json.loads(cfg.get_json("listen/endpoints") or "[]")
        taken = [ep for ep in listen if ep.split("/", 1)[-1].split("#")[0] in text] or listen
        raise RuntimeError(f"{', '.join(taken)} is in use (another lucidgames run, coordinator or router?): stop "
                           f"it, or listen elsewhere with --listen tcp/127.0.0.1:PORT (and point the others there "
                           f"with --connect)") from None


def open_checked(cfg: zenoh.Config, namespace: str, connect: list[str], secured: bool) -> zenoh.Session:
    """open_session; when `secured` (a client of a secured router at `connect`), checked to be
    in the namespace the router covers, else closed with the error."""
    session = open_session(cfg)
    if secured:
        try:
            _secure.check_router_covers(session, namespace, list(connect))
        except RuntimeError:
            session.close()
            raise
    return session


def open_for(a, host: bool = False, mode: str = "peer", role: str | None = None) -> zenoh.Session:
    """The session of a command (its parsed arguments `a`), opened as `open_checked` does."""
    return open_checked(config_from_args(a, host=host, mode=mode, role=role), a.namespace, a.connect,
                        bool(getattr(a, "secure", None)) and role != "router")


def direct_callback(fn, drop=None) -> zenoh.handlers.Callback:
    """A Zenoh callback run on the network thread that received the data. Zenoh's default
    hands each item to a Python thread of its own first, which measured 0.15 ms per get
    round trip here (0.30 -> 0.16 ms); every callback of the project only hands data over
    to a queue, which is safe on the network thread."""
    return zenoh.handlers.Callback(fn, drop, indirect=False)

