"""Every Zenoh key expression of the project, under a namespace (default `lucid`)."""

from __future__ import annotations

import re

DEFAULT_NAMESPACE = "lucid"
DEFAULT_SCENE = "demo"
_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _check(kind: str, value: str) -> str:
    parts = value.split("/")
    if not value or any(not _SEGMENT.match(p) for p in parts):
        raise ValueError(f"{kind} {value!r}: use letters, digits, '_', '-', '.', separated by '/'; no wildcards")
    return value


def namespace(ns: str) -> str:
    return _check("namespace", ns)


def worker_id(wid: str) -> str:
    if "/" in wid:
        raise ValueError(f"worker id {wid!r}: must be a single key segment")
    return _check("worker id", wid)


_ZID = re.compile(r"^[0-9a-f]{1,32}$")


def worker_key(ns: str, wid: str) -> str:
    return f"{namespace(ns)}/workers/{worker_id(wid)}"


def worker_token(ns: str, wid: str, zid: str) -> str:
    """Liveliness token announcing a live worker: its id and the Zenoh id of the session that
    serves it (`str(session.zid())`), so that an answer can be tied to the token's holder."""
    if not _ZID.match(zid):
        raise ValueError(f"zenoh id {zid!r}: expected 1 to 32 lowercase hex digits")
    return f"{worker_key(ns, wid)}/{zid}"


def worker_tokens(ns: str) -> str:
    """Key expression matching every worker's liveliness token."""
    return f"{namespace(ns)}/workers/*/*"


def requester_name(name: str) -> str:
    """A requester's name as a solve key takes it (a scene's: segments, no wildcards)."""
    return _check("requester", name)


def worker_solve(ns: str, wid: str, requester: str = DEFAULT_SCENE) -> str:
    """Where `requester` (a coordinator's scene) sends the worker its games: the worker shares
    its time between requesters, and a secured router lets a scene's coordinator certificate ask
    only under its own scene."""
    return f"{worker_key(ns, wid)}/solve/{requester_name(requester)}"


def worker_solve_any(ns: str, wid: str) -> str:
    """The worker's solve queryable: every requester's key."""
    return f"{worker_key(ns, wid)}/solve/**"


def solve_requester(ns: str, wid: str, key: str) -> str | None:
    """The requester of a solve key of worker `wid`, or None for any other key."""
    prefix = f"{worker_key(ns, wid)}/solve/"
    rest = key[len(prefix):] if key.startswith(prefix) else ""
    try:
        return requester_name(rest)
    except ValueError:
        return None


def worker_of_token(ns: str, key: str) -> tuple[str, str] | None:
    """(worker id, session zid) of a worker's token key; None for any other key."""
    prefix = f"{namespace(ns)}/workers/"
    parts = key[len(prefix):].split("/") if key.startswith(prefix) else []
    if len(parts) != 2 or not _SEGMENT.match(parts[0]) or not _ZID.match(parts[1]):
        return None
    return parts[0], parts[1]


def _scene(ns: str, scene: str, leaf: str) -> str:
    return f"{namespace(ns)}/{_check('scene', scene)}/{leaf}"


def observation(ns: str, scene: str) -> str:
    """Observations of the joint state (from the simulator or a real robot's perception)."""
    return _scene(ns, scene, "observation")


def control(ns: str, scene: str) -> str:
    """The robot's control and plan, published by the coordinator each step."""
    return _scene(ns, scene, "control")


def belief(ns: str, scene: str) -> str:
    """Queryable (and publication) of the current belief over the agents' parameters."""
    return _scene(ns, scene, "belief")


def prediction(ns: str, scene: str) -> str:
    """Predicted trajectories of every sigma point and the safety ellipses."""
    return _scene(ns, scene, "prediction")


def step_report(ns: str, scene: str) -> str:
    """Per-step report of the coordinator (timing, dispatch counts, errors)."""
    return _scene(ns, scene, "report")


def coordinator_error(ns: str, scene: str) -> str:
    """Errors about observations the coordinator refused."""
    return _scene(ns, scene, "error")


def coordinator_token(ns: str, scene: str) -> str:
    """The liveliness token of the one coordinator a scene may have."""
    return _scene(ns, scene, "coordinator")


def router_info() -> str:
    """Queryable of a secured `lucidgames router`: the namespace its rules cover, outside every
    namespace so that a client of another one can still learn why it is denied."""
    return "lucidgames/router"


def scene_wildcards(ns: str, scene: str | None = None) -> dict[str, list[str]]:
    """The key expressions of every scene of a namespace (or of the one `scene`), by who writes
    them (the router's access control rules, `protocol.secure`)."""
    n = namespace(ns)
    sc = "*" if scene is None else _check("scene", scene)
    return {
        "workers": [f"{n}/workers/**"],
        "solve": [f"{n}/workers/*/solve/{'**' if scene is None else sc}"],
        "observation": [f"{n}/{sc}/observation"],
        "outputs": [f"{n}/{sc}/control", f"{n}/{sc}/error", f"{n}/{sc}/report", f"{n}/{sc}/prediction"],
        "belief": [f"{n}/{sc}/belief"],
        "coordinator": [f"{n}/{sc}/coordinator"],
    }


def identity_workers(ns: str, identity: str) -> list[str]:
    """The worker keys a per-worker certificate's `identity` may serve: the worker ids
    `identity` and `identity.<anything>` (one per process of a pool on that certificate)."""
    n, ident = namespace(ns), worker_id(identity)
    return [f"{n}/workers/{ident}/**", f"{n}/workers/{ident}.$*/**"]


def worker_identity(wid: str) -> str:
    """The identity a worker id belongs to: the part before its first '.' (a pool's processes
    on one certificate are `identity.0`, `identity.1`, ...)."""
    return wid.split(".", 1)[0]
