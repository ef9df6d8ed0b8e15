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


def worker_token(ns: str, wid: str) -> str:
    """Liveliness token announcing a live worker."""
    return f"{namespace(ns)}/workers/{worker_id(wid)}"


def worker_tokens(ns: str) -> str:
    """Key expression matching every worker's liveliness token."""
    return f"{namespace(ns)}/workers/*"


def worker_solve(ns: str, wid: str) -> str:
    """The worker's solve queryable."""
    return f"{worker_token(ns, wid)}/solve"


def worker_of_token(ns: str, key: str) -> str | None:
    prefix = f"{namespace(ns)}/workers/"
    rest = key[len(prefix):] if key.startswith(prefix) else ""
    return rest if rest and "/" not in rest else None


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
