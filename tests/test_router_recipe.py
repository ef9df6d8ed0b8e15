"""The README's recipe for several machines without --secure, on loopback: a router, workers that
connect to it, and `run --workers 0 --connect` or `coordinator` + `simulate` connecting to it too."""

import json
import subprocess
import sys
import time

import pytest

from tests.zenoh_helpers import free_endpoint, stop_processes, unique_namespace, wait_for_line

pytestmark = pytest.mark.slow  # starts a router, workers and services as processes

CLI = [sys.executable, "-m", "lucidgames.services.cli"]


def _start(*args):
    return subprocess.Popen(CLI + list(args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.fixture()
def router_and_workers():
    ep, ns = free_endpoint(), unique_namespace()
    procs = [_start("router", "--listen", ep)]
    time.sleep(1.0)
    procs.append(_start("worker", "--count", "2", "--namespace", ns, "--connect", ep))
    try:
        yield ep, ns, procs
    finally:
        stop_processes(procs[::-1])


def test_run_through_a_plain_router_uses_the_workers_connected_to_it(router_and_workers):
    ep, ns, _ = router_and_workers
    out = subprocess.run(CLI + ["run", "--workers", "0", "--connect", ep, "--namespace", ns, "--scenario", "merging",
                                "--players", "2", "--method", "lucidgames", "--duration", "1.5"],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    s = json.loads(out.stdout[out.stdout.index("{"):])["summary"]
    assert s["steps"] == 10 and s["failed"] == 0 and s["games"] > 0 and s["missed_controls"] == 0


def test_a_coordinator_and_a_simulator_apart_through_a_plain_router(router_and_workers, tmp_path):
    ep, ns, procs = router_and_workers
    log = tmp_path / "coordinator.log"
    with open(log, "w") as f:
        procs.append(subprocess.Popen(CLI + ["coordinator", "--connect", ep, "--namespace", ns, "--scenario", "merging",
                                             "--players", "2", "--method", "lucidgames", "--seed", "3"],
                                      stdout=f, stderr=subprocess.STDOUT))
    assert wait_for_line(log, "coordinator for scene"), log.read_text()[-2000:]
    out = subprocess.run(CLI + ["simulate", "--connect", ep, "--namespace", ns, "--scenario", "merging", "--players", "2",
                                "--seed", "3", "--duration", "1.5", "--control-timeout", "60"],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["steps"] == 10 and r["missed_controls"] == 0, (r, out.stderr[-2000:], log.read_text()[-3000:])
    b = subprocess.run(CLI + ["belief", "--connect", ep, "--namespace", ns], capture_output=True, text=True, timeout=60)
    assert b.returncode == 0, b.stderr
    assert json.loads(b.stdout)["step"] == 9


def test_the_services_apart_as_the_readme_gives_them(tmp_path):
    """worker, coordinator and simulate as separate processes, the coordinator hosting (here on a
    free port instead of 7447), then belief from another process."""
    ep, ns = free_endpoint(), unique_namespace()
    log = tmp_path / "coordinator.log"
    procs = []
    try:
        procs.append(_start("worker", "--count", "2", "--namespace", ns, "--connect", ep))
        with open(log, "w") as f:
            procs.append(subprocess.Popen(CLI + ["coordinator", "--scenario", "merging", "--players", "2", "--seed", "1",
                                                 "--namespace", ns, "--listen", ep],
                                          stdout=f, stderr=subprocess.STDOUT))
        assert wait_for_line(log, "coordinator for scene"), log.read_text()[-2000:]
        out = subprocess.run(CLI + ["simulate", "--scenario", "merging", "--players", "2", "--seed", "1",
                                    "--duration", "1.5", "--namespace", ns, "--connect", ep],
                             capture_output=True, text=True, timeout=180)
        assert out.returncode == 0, out.stderr[-2000:]
        r = json.loads(out.stdout.strip().splitlines()[-1])
        assert r["steps"] == 10 and r["missed_controls"] == 0 and r["collisions"] == 0
        b = subprocess.run(CLI + ["belief", "--namespace", ns, "--connect", ep], capture_output=True, text=True,
                           timeout=60)
        assert b.returncode == 0, b.stderr
        belief = json.loads(b.stdout)
        assert belief["step"] == 9 and len(belief["mean"]) == 3
    finally:
        stop_processes(procs[::-1])
