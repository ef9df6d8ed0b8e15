"""Zenoh session configuration shared by every process: `--connect`, `--listen`, `--config`.

On the embedded default everything stays on loopback with multicast scouting off. The
hosting session (the coordinator, `lucidgames run`, or `lucidgames router`) listens on
tcp/127.0.0.1:7447; the others connect there and listen on an ephemeral loopback port so
that peers can also link directly. Connections are retried in the background, so the order
in which processes start does not matter.
"""

from __future__ import annotations

import argparse
import json

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
EPHEMERAL_ENDPOINT = "tcp/127.0.0.1:0"
LEASE_MS = 3000  # a frozen peer is declared dead after about this long


def add_connection_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.5:7447")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable); listening beyond loopback exposes this process")
    p.add_argument("--config", default=None, metavar="FILE", help="Zenoh JSON5 configuration file")


def make_config(connect: list[str] | None = None, listen: list[str] | None = None,
                config_file: str | None = None, host: bool = False, mode: str = "peer") -> zenoh.Config:
    """A Zenoh config. host=True: listen on DEFAULT_ENDPOINT unless told otherwise (or unless
    connecting elsewhere); otherwise connect to DEFAULT_ENDPOINT unless told otherwise."""
    connect, listen = list(connect or []), list(listen or [])
    if config_file:
        cfg = zenoh.Config.from_file(config_file)
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("transport/link/tx/lease", str(LEASE_MS))
        if host:
            listen = listen or ([EPHEMERAL_ENDPOINT] if connect else [DEFAULT_ENDPOINT])
        else:
            connect = connect or [DEFAULT_ENDPOINT]
            listen = listen or [EPHEMERAL_ENDPOINT]
        cfg.insert_json5("connect/timeout_ms", "100")
        cfg.insert_json5("connect/exit_on_failure", "false")
        cfg.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    return cfg


def config_from_args(a, host: bool = False, mode: str = "peer") -> zenoh.Config:
    return make_config(a.connect, a.listen, a.config, host=host, mode=mode)


def direct_callback(fn, drop=None) -> zenoh.handlers.Callback:
    """A Zenoh callback run on the network thread that received the data. Zenoh's default
    hands each item to a Python thread of its own first, which measured 0.15 ms per get
    round trip here (0.30 -> 0.16 ms); every callback of the project only hands data over
    to a queue, which is safe on the network thread."""
    return zenoh.handlers.Callback(fn, drop, indirect=False)

