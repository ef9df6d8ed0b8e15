"""Certificates with a purpose: one per worker and one per scene's coordinator
(`lucidgames certs --workers N --scene S`), each admitted by the router for its own worker ids and
its own scene only. Every attack is a session of its own on a real secured router (loopback)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from lucidgames.protocol import keys
from lucidgames.protocol.secure import pick_identity, read_identities
from lucidgames.services.dispatch.dispatcher import Dispatcher
from lucidgames.services.dispatch.pool import WorkerPool
from lucidgames.services.tools.certs import make_certificates
from lucidgames.workers.solver import solve_game
from tests.test_secure import _free_tls_endpoint, _open, _router
from tests.test_worker_pool import _jobs
from tests.zenoh_helpers import unique_namespace

pytestmark = pytest.mark.slow  # starts a secured router, Zenoh sessions and worker processes


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    """(certificate dir, namespace, router endpoint): two per-worker certificates and the
    coordinators of the scenes `demo` and `other` on certificates of their own."""
    certs = str(tmp_path_factory.mktemp("certs"))
    make_certificates(certs, workers=2, scenes=["demo", "other"])
    ns, ep = unique_namespace(), _free_tls_endpoint()
    with _router(certs, ns, ep):
        yield certs, ns, ep


def test_each_identity_is_listed_and_a_worker_on_the_shared_certificate_is_told_to_name_its_own(identified):
    certs, _, _ = identified
    assert read_identities(certs) == {"workers": ["worker-1", "worker-2"], "scenes": ["demo", "other"]}
    assert pick_identity(certs, "coordinator", scene="demo") == "coordinator-demo"
    assert pick_identity(certs, "coordinator", scene="third") == "coordinator"
    with pytest.raises(ValueError, match="only per-worker certificates"):
        pick_identity(certs, "worker")
    with pytest.raises(ValueError, match="no worker's"):
        pick_identity(certs, "worker", identity="coordinator-demo")


def test_a_worker_certificate_serves_only_its_own_ids_and_the_shared_one_none(identified):
    """worker-1 declares tokens for its own id and for worker-2's; a session on the shared
    worker certificate declares one too. The coordinator sees worker-1's own alone."""
    certs, ns, ep = identified
    with _open(certs, "coordinator-demo", ns, ep) as coord, Dispatcher(coord, ns) as d, \
            _open(certs, "worker-1", ns, ep) as w1, _open(certs, "worker", ns, ep) as shared:
        z1, zs = str(w1.zid()), str(shared.zid())
        tokens = [w1.liveliness().declare_token(keys.worker_token(ns, "worker-1.a", z1)),
                  w1.liveliness().declare_token(keys.worker_token(ns, "worker-2", z1)),
                  shared.liveliness().declare_token(keys.worker_token(ns, "worker-2.x", zs)),
                  shared.liveliness().declare_token(keys.worker_token(ns, "anyone", zs))]
        assert d.wait_for_workers(1, 10.0)
        time.sleep(1.0)  # the others, were they let through, would be here by now
        assert d.live_workers() == ["worker-1.a"]
        for t in tokens:
            t.undeclare()


def test_a_pool_on_a_worker_certificate_answers_under_its_own_ids(identified):
    certs, ns, ep = identified
    jobs = _jobs(3, players=2)
    with WorkerPool(2, ns, connect=[ep], secure=certs, identity="worker-2"), \
            _open(certs, "coordinator-demo", ns, ep) as coord, Dispatcher(coord, ns) as d:
        assert d.wait_for_workers(2, 30.0)
        assert d.live_workers() == ["worker-2.0", "worker-2.1"]
        rep = d.solve(jobs)
    assert rep.failed == 0 and rep.rejected == 0
    for j in jobs:
        np.testing.assert_allclose(rep.results[j.id].X, solve_game(j.problem).X, atol=1e-12)


def test_a_coordinator_certificate_puts_controls_only_on_its_own_scene(identified):
    """The coordinators of demo and other, and one on the shared certificate, each put a control
    on demo and on their own scene; a sensor follows every scene's controls."""
    certs, ns, ep = identified
    got: dict[str, list[bytes]] = {"demo": [], "other": [], "third": []}
    with _open(certs, "sensor", ns, ep) as sensor, _open(certs, "coordinator-demo", ns, ep) as demo, \
            _open(certs, "coordinator-other", ns, ep) as other, _open(certs, "coordinator", ns, ep) as shared:
        subs = [sensor.declare_subscriber(keys.control(ns, sc), lambda s, sc=sc: got[sc].append(s.payload.to_bytes()))
                for sc in got]
        time.sleep(1.0)  # the subscriptions reach the router
        for who, session, own in (("demo", demo, "demo"), ("other", other, "other"), ("shared", shared, "third")):
            session.put(keys.control(ns, "demo"), f"{who} on demo".encode())
            if own != "demo":
                session.put(keys.control(ns, own), f"{who} on {own}".encode())
        time.sleep(1.0)
        for s in subs:
            s.undeclare()
    assert got == {"demo": [b"demo on demo"], "other": [b"other on other"], "third": [b"shared on third"]}


def test_a_coordinator_certificate_sends_games_only_under_its_own_scene(identified):
    """A worker shares its time by the scene in the solve key; the router lets demo's
    coordinator ask only under demo, and the shared certificate under neither per-scene scene."""
    from lucidgames.protocol.messages import SolveRequest, encode_solve_request

    certs, ns, ep = identified
    payload = encode_solve_request(SolveRequest("b", tuple(_jobs(1, players=2))))
    with WorkerPool(1, ns, connect=[ep], secure=certs, identity="worker-1"), \
            _open(certs, "coordinator-demo", ns, ep) as demo, _open(certs, "coordinator", ns, ep) as shared, \
            Dispatcher(demo, ns) as d:
        assert d.wait_for_workers(1, 30.0)
        (wid,) = d.live_workers()
        answered = {(who, sc): any(r.ok is not None for r in session.get(keys.worker_solve(ns, wid, sc),
                                                                         payload=payload, timeout=5.0))
                    for who, session in (("demo", demo), ("shared", shared)) for sc in ("demo", "other", "third")}
    assert answered == {("demo", "demo"): True, ("demo", "other"): False, ("demo", "third"): False,
                        ("shared", "demo"): False, ("shared", "other"): False, ("shared", "third"): True}


def test_run_secure_on_a_directory_of_identities_takes_the_scenes_and_a_workers_own(identified):
    """`run --secure` where the certificates are per worker and per scene: its coordinator is
    demo's, its local workers are worker-1's (the shared certificates would be denied both)."""
    from lucidgames.services.sim.episode import EpisodeConfig, run_episode

    certs, ns, ep = identified
    ep_ = run_episode(EpisodeConfig(scenario="merging", players=2, method="lucidgames", seed=1, duration_s=1.0,
                                    workers=1, namespace=ns, connect=(ep,), secure=certs, worker_wait_s=30.0))
    s = ep_.summary
    assert s["steps"] == 7 and s["failed"] == 0 and s["missed_controls"] == 0 and s["games"] > 0
