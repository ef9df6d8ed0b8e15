"""A secured pool: TLS with client certificates and the router's access control by role, over
loopback and between network namespaces, with real routers, workers and coordinators."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import uuid

import pytest
import zenoh

from lucidgames.protocol import keys
from lucidgames.protocol.session import make_config
from lucidgames.services.tools.certs import make_certificates
from lucidgames.services.sim.episode import EpisodeConfig, run_episode
from lucidgames.services.dispatch.pool import WorkerPool
from tests.zenoh_helpers import unique_namespace

pytestmark = pytest.mark.slow  # starts Zenoh sessions and worker or service processes
CLI = [sys.executable, "-m", "lucidgames.services.cli"]


def _free_tls_endpoint(host: str = "127.0.0.1") -> str:
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tls/{host}:{s.getsockname()[1]}"


def _wait_for_port(endpoint: str, timeout_s: float = 20.0, netns: str | None = None) -> None:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if netns is None:
            with socket.socket() as s:
                if s.connect_ex((host, int(port))) == 0:
                    return
        else:
            out = subprocess.run(["ip", "netns", "exec", netns, "ss", "-ltn"], capture_output=True, text=True).stdout
            if f"{host}:{port}" in out:
                return
        time.sleep(0.1)
    raise AssertionError(f"nothing listens on {endpoint}")


@contextlib.contextmanager
def _router(certs: str, ns: str, endpoint: str, netns: str | None = None):
    prefix = ["ip", "netns", "exec", netns] if netns else []
    proc = subprocess.Popen(prefix + CLI + ["router", "--secure", certs, "--namespace", ns, "--listen", endpoint],
                            stdout=subprocess.DEVNULL)
    try:
        _wait_for_port(endpoint, netns=netns)
        yield proc
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    """(certificate dir, namespace, router endpoint) of a secured router on loopback."""
    certs = str(tmp_path_factory.mktemp("certs"))
    make_certificates(certs)
    ns, ep = unique_namespace(), _free_tls_endpoint()
    with _router(certs, ns, ep):
        yield certs, ns, ep


def _open(certs: str, role: str, ns: str, ep: str) -> zenoh.Session:
    return zenoh.open(make_config([ep], secure=(certs, role, ns)))


def test_an_episode_runs_through_a_secured_router_and_a_viewer_reads_the_belief(secured):
    certs, ns, ep = secured
    beliefs: list[dict] = []
    stop = threading.Event()

    def viewer():
        from lucidgames.protocol.codec import unpack

        with _open(certs, "viewer", ns, ep) as s:
            while not stop.is_set() and not beliefs:
                for r in s.get(keys.belief(ns, "demo"), timeout=1.0):
                    if r.ok is not None:
                        beliefs.append(unpack(r.ok.payload.to_bytes()))
                time.sleep(0.1)

    with WorkerPool(1, ns, connect=[ep], secure=certs):
        th = threading.Thread(target=viewer, daemon=True)
        th.start()
        try:
            # coordinator and simulated world each on its own certificate, the worker on a third
            ep_ = run_episode(EpisodeConfig(scenario="merging", players=2, method="lucidgames", seed=1, duration_s=1.5,
                                            workers=0, namespace=ns, connect=(ep,), secure=certs, worker_wait_s=30.0))
        finally:
            stop.set()
            th.join(10.0)
    s = ep_.summary
    assert s["steps"] == 10 and s["failed"] == 0 and s["missed_controls"] == 0 and s["games"] > 0
    assert beliefs and "mean" in json.dumps(beliefs[0])


def test_no_certificate_or_one_from_another_authority_cannot_connect(secured, tmp_path):
    certs, ns, ep = secured
    other = str(tmp_path / "other")
    make_certificates(other)
    with pytest.raises(zenoh.ZError):
        zenoh.open(make_config([ep], secure=(other, "coordinator", ns)))
    bare = {"mode": "client", "connect": {"endpoints": [ep]}, "listen": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": os.path.join(certs, "ca.pem")}}}}
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh.Config.from_json5(json.dumps(bare)))
    with zenoh.open(make_config(["tcp/" + ep.split("/", 1)[1]])) as plain:  # a peer that keeps retrying
        time.sleep(1.0)
        assert list(plain.info.routers_zid()) == [] and list(plain.info.peers_zid()) == []
    with _open(certs, "coordinator", ns, ep) as s:  # while the right certificate connects
        assert list(s.info.routers_zid())


def _tls_router(certs: str, role: str, ep: str) -> zenoh.Session:
    """A router on `ep` that serves TLS (client certificates required) with `role`'s certificate."""
    conf = {"mode": "router", "listen": {"endpoints": [ep]}, "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": os.path.join(certs, "ca.pem"),
                                           "listen_certificate": os.path.join(certs, f"{role}.pem"),
                                           "listen_private_key": os.path.join(certs, f"{role}-key.pem"),
                                           "enable_mtls": True}}}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


@pytest.mark.parametrize("role", ["worker", "coordinator", "sensor", "viewer"])
def test_no_certificate_but_the_routers_can_serve_as_the_router(secured, role):
    """A rogue router on another role's certificate and key: TLS refuses it (the certificate
    is for a client only and names no address), so a viewer never reads a forged belief. The
    same rogue router on the router's certificate is accepted: the setup is otherwise right."""
    certs, ns, _ = secured
    for serving, accepted in ((role, False), ("router", True)):
        ep = _free_tls_endpoint()
        with _tls_router(certs, serving, ep):
            _wait_for_port(ep)
            if accepted:
                with _open(certs, "viewer", ns, ep) as s:
                    assert list(s.info.routers_zid())
            else:
                with pytest.raises(zenoh.ZError):
                    _open(certs, "viewer", ns, ep)


def _short_lived(certs: str, role: str, out: str, seconds: float) -> str:
    """A copy of the authority and a certificate for `role`, signed by it, that expires in
    `seconds`, in the folder `out` (returned)."""
    import datetime
    import shutil

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    os.makedirs(out, exist_ok=True)
    shutil.copy(os.path.join(certs, "ca.pem"), out)
    with open(os.path.join(certs, "ca-key.pem"), "rb") as f:
        ca_key = serialization.load_pem_private_key(f.read(), None)
    with open(os.path.join(certs, "ca.pem"), "rb") as f:
        ca = x509.load_pem_x509_certificate(f.read())
    with open(os.path.join(certs, f"{role}.pem"), "rb") as f:
        template = x509.load_pem_x509_certificate(f.read())
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (x509.CertificateBuilder().subject_name(template.subject).issuer_name(ca.subject)
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=1))
               .not_valid_after(now + datetime.timedelta(seconds=seconds)))
    for ext in template.extensions:
        builder = builder.add_extension(ext.value, ext.critical)
    with open(os.path.join(out, f"{role}.pem"), "wb") as f:
        f.write(builder.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM))
    with open(os.path.join(out, f"{role}-key.pem"), "wb") as f:
        f.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                  serialization.NoEncryption()))
    return out


def test_a_link_whose_certificate_expires_is_closed_within_seconds(secured, tmp_path):
    certs, ns, ep = secured
    short = _short_lived(certs, "viewer", str(tmp_path / "short"), 6.0)
    with _open(short, "viewer", ns, ep) as s:
        assert list(s.info.routers_zid())
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and list(s.info.routers_zid()):
            time.sleep(0.25)
        assert not list(s.info.routers_zid()), "the link outlived its certificate by 24 s"


def test_a_sensor_cannot_pose_as_a_worker_nor_a_viewer_write(secured):
    """A sensor's queryable and token under the workers' keys are invisible to the coordinator
    and get no query; a viewer's forged control and observation reach nobody, while the real
    coordinator's and sensor's do."""
    certs, ns, ep = secured
    with _open(certs, "coordinator", ns, ep) as coord, _open(certs, "sensor", ns, ep) as sensor, \
            _open(certs, "viewer", ns, ep) as viewer:
        tokens, asked, controls, observations = [], [], [], []
        live = coord.liveliness().declare_subscriber(keys.worker_tokens(ns), lambda s: tokens.append(s), history=True)
        fake = keys.worker_solve(ns, "fake")
        qbl = sensor.declare_queryable(fake, lambda q: (asked.append(1), q.reply(fake, b"x"), q.drop()))
        tok = sensor.liveliness().declare_token(keys.worker_token(ns, "fake", str(sensor.zid())))
        sub_c = sensor.declare_subscriber(keys.control(ns, "demo"), lambda s: controls.append(s.payload.to_bytes()))
        sub_o = coord.declare_subscriber(keys.observation(ns, "demo"),
                                         lambda s: observations.append(s.payload.to_bytes()))
        time.sleep(1.0)
        replies = list(coord.get(fake, timeout=2.0))
        for who, what in ((viewer, b"forged"), (coord, b"real")):
            who.put(keys.control(ns, "demo"), what)
        for who, what in ((viewer, b"forged"), (sensor, b"real")):
            who.put(keys.observation(ns, "demo"), what)
        time.sleep(1.0)
        for d in (live, qbl, tok, sub_c, sub_o):
            d.undeclare()
    assert tokens == [] and asked == [] and replies == []
    assert controls == [b"real"] and observations == [b"real"]


def test_a_sensors_declared_publisher_delivers_and_sensor_and_viewer_get_the_latest_outputs(secured):
    """A robot's perception publishes through a declared publisher (as zenoh-c and ROS bridges
    do): the router must tell it of the coordinator's subscriber, or nothing is sent. The
    coordinator's queryables of the latest outputs answer a sensor and a viewer."""
    certs, ns, ep = secured
    with _open(certs, "coordinator", ns, ep) as coord, _open(certs, "sensor", ns, ep) as sensor, \
            _open(certs, "viewer", ns, ep) as viewer:
        got = []
        sub = coord.declare_subscriber(keys.observation(ns, "demo"), lambda s: got.append(s.payload.to_bytes()))
        ctl = keys.control(ns, "demo")
        qbl = coord.declare_queryable(ctl, lambda q: (q.reply(ctl, b"latest"), q.drop()))
        pub = sensor.declare_publisher(keys.observation(ns, "demo"))
        time.sleep(1.0)
        for i in range(20):
            pub.put(str(i).encode())
            time.sleep(0.02)
        answers = {}
        for who, s in (("sensor", sensor), ("viewer", viewer)):
            answers[who] = [r.ok.payload.to_bytes() for r in s.get(ctl, timeout=5.0) if r.ok is not None]
        time.sleep(0.5)
        for d in (pub, qbl, sub):
            d.undeclare()
    assert got == [str(i).encode() for i in range(20)]
    assert answers == {"sensor": [b"latest"], "viewer": [b"latest"]}


def test_a_namespace_the_secured_router_does_not_cover_is_a_clear_error_at_once(secured):
    certs, ns, ep = secured
    start = time.monotonic()
    out = subprocess.run(CLI + ["belief", "--secure", certs, "--connect", ep, "--namespace", "elsewhere",
                                "--timeout", "30"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert f"covers namespace {ns!r}, not 'elsewhere'" in out.stderr and "--namespace" in out.stderr
    assert time.monotonic() - start < 20.0  # told at connection, not after the 30 s wait
    for cmd in (["run", "--workers", "0", "--duration", "1"], ["worker", "--count", "1"]):
        out = subprocess.run(CLI + cmd + ["--secure", certs, "--connect", ep, "--namespace", "elsewhere"],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and f"covers namespace {ns!r}, not 'elsewhere'" in out.stderr, (cmd, out.stderr)
    with _open(certs, "worker", ns, ep) as s:  # its own namespace: no complaint
        from lucidgames.protocol.secure import check_router_covers

        check_router_covers(s, ns, [ep])


def _netns_available() -> str | None:
    if shutil.which("ip") is None or os.geteuid() != 0:
        return "needs root and iproute2"
    name = "lgprobe" + uuid.uuid4().hex[:6]
    ok = subprocess.run(["ip", "netns", "add", name], capture_output=True).returncode == 0
    if ok:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None if ok else "this machine does not allow network namespaces"


@contextlib.contextmanager
def _two_hosts():
    """Two network namespaces linked by a veth pair: (router host, its address, worker host)."""
    tag = uuid.uuid4().hex[:6]
    a, b = f"lgr{tag}", f"lgw{tag}"
    # a private /30 that exists only inside these two namespaces
    addr_a, addr_b = "10.203.77.1", "10.203.77.2"

    def ip(*args):
        subprocess.run(["ip", *args], check=True, capture_output=True)

    try:
        ip("netns", "add", a)
        ip("netns", "add", b)
        ip("link", "add", f"va{tag}", "type", "veth", "peer", "name", f"vb{tag}")
        ip("link", "set", f"va{tag}", "netns", a)
        ip("link", "set", f"vb{tag}", "netns", b)
        for ns, dev, addr in ((a, f"va{tag}", addr_a), (b, f"vb{tag}", addr_b)):
            ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
            ip("-n", ns, "link", "set", "lo", "up")
        yield a, addr_a, b
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_an_episode_across_two_network_namespaces_through_a_secured_router(tmp_path):
    why = _netns_available()
    if why:
        pytest.skip(why)
    with _two_hosts() as (router_host, router_addr, worker_host):
        certs = str(tmp_path / "certs")
        make_certificates(certs, hosts=[router_addr])
        ns, ep = unique_namespace(), f"tls/{router_addr}:7447"
        with _router(certs, ns, ep, netns=router_host):
            workers = subprocess.Popen(["ip", "netns", "exec", worker_host] + CLI +
                                       ["worker", "--count", "1", "--secure", certs, "--namespace", ns,
                                        "--connect", ep], stdout=subprocess.DEVNULL)
            try:
                run = subprocess.run(["ip", "netns", "exec", router_host] + CLI +
                                     ["run", "--workers", "0", "--players", "2", "--method", "lucidgames",
                                      "--duration", "1.5", "--secure", certs, "--namespace", ns, "--connect", ep],
                                     capture_output=True, text=True, timeout=180)
            finally:
                workers.terminate()
                workers.wait(10)
            # from the workers' host a worker's certificate gets in, one of another authority not
            other = str(tmp_path / "other")
            make_certificates(other, hosts=[router_addr])
            probes = [subprocess.run(["ip", "netns", "exec", worker_host, sys.executable, "-c", _PROBE, d, ns, ep],
                                     capture_output=True, text=True, timeout=60) for d in (certs, other)]
    assert run.returncode == 0, run.stderr[-2000:]
    s = json.loads(run.stdout[run.stdout.index("{"):])["summary"]
    assert s["steps"] == 10 and s["failed"] == 0 and s["missed_controls"] == 0 and s["games"] > 0
    assert [p.stdout.strip() for p in probes] == ["connected", "refused"], [p.stderr[-300:] for p in probes]


_PROBE = """
import sys, zenoh
from lucidgames.protocol.session import make_config
try:
    zenoh.open(make_config([sys.argv[3]], secure=(sys.argv[1], "worker", sys.argv[2]))).close()
    print("connected")
except zenoh.ZError:
    print("refused")
"""


def test_the_deploy_files_are_what_secure_builds_and_zenoh_takes_them():
    from lucidgames.protocol.secure import ROLES, deploy_file

    here = os.path.join(os.path.dirname(__file__), "..", "deploy", "secure")
    for role in ROLES:
        path = os.path.join(here, f"{role}.json5")
        with open(path) as f:
            assert f.read() == deploy_file(role), f"{path} is stale: write deploy_file({role!r}) to it"
        zenoh.Config.from_file(path)  # comments and all; certificates are read only at open


def test_secure_refuses_plain_endpoints_missing_certificates_and_a_second_authority(tmp_path):
    certs = str(tmp_path / "c")
    with pytest.raises(ValueError, match="missing"):
        make_config(["tls/127.0.0.1:7447"], secure=(certs, "worker", "lucid"))
    make_certificates(certs)
    with pytest.raises(ValueError, match="not TLS"):
        make_config(["tcp/127.0.0.1:7447"], secure=(certs, "worker", "lucid"))
    with pytest.raises(ValueError, match="only the router listens"):
        make_config(["tls/127.0.0.1:7447"], ["tls/127.0.0.1:7448"], secure=(certs, "worker", "lucid"))
    with pytest.raises(ValueError, match="exists"):
        make_certificates(certs)  # a new authority would orphan every certificate handed out
    with open(os.path.join(certs, "worker-key.pem"), "rb") as f:
        assert b"PRIVATE KEY" in f.read()
    assert os.stat(os.path.join(certs, "worker-key.pem")).st_mode & 0o077 == 0


def test_certs_overwrite_tightens_a_key_files_loosened_permissions(tmp_path):
    certs = str(tmp_path / "c")
    make_certificates(certs)
    key = os.path.join(certs, "worker-key.pem")
    os.chmod(key, 0o644)
    make_certificates(certs, overwrite=True)
    assert os.stat(key).st_mode & 0o777 == 0o600
