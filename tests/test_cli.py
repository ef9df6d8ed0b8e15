"""The command line's JSON contracts, run as a user would."""

import json
import subprocess
import sys

import pytest

from tests.zenoh_helpers import free_endpoint

pytestmark = pytest.mark.slow  # starts Zenoh sessions and worker or service processes


def _run(*args, timeout=300):
    out = subprocess.run([sys.executable, "-m", "lucidgames.services.cli", *args], capture_output=True, text=True, timeout=timeout)
    return out


def test_solve_json_has_the_promised_fields():
    out = _run("solve", "--scenario", "obstacle", "--players", "2", "--seed", "0", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    for k in ("status", "iterations", "solve_time_s", "kkt_residual", "best_response_gap", "min_clearance_m", "max_violation"):
        assert k in d
    assert d["status"] == "solved" and len(d["kkt_residual"]) == 2 and len(d["best_response_gap"]) == 2


def test_bench_solve_json_schema():
    out = _run("bench", "solve", "--players", "2", "--games", "2", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["benchmark"] == "solve"
    (r,) = d["results"]
    for k in ("players", "games", "cold_median_ms", "warm_median_ms", "cold_median_iterations", "warm_median_iterations"):
        assert k in r
    assert r["players"] == 2 and r["games"] == 2 and r["warm_median_ms"] > 0
    m = d["machine"]  # what the figures were measured on, with a reference QP time
    assert m["cores"] >= 1 and m["reference_qp_ms"] > 0 and m["clarabel"] != "?"


def test_bench_step_on_a_sensors_clock_reports_the_control_latency():
    """Real workers and a world observing every 0.15 s of wall time: each step's latency from
    its observation to its control, and no step rate (the sensor sets it)."""
    out = _run("bench", "step", "--players", "2", "--seeds", "1", "--duration", "1.5", "--realtime", "--json")
    assert out.returncode == 0, out.stderr
    (r,) = json.loads(out.stdout)["results"]
    assert r["realtime"] is True and r["pipeline"] is True and r["hz"] is None
    # 10 observations, the first's step left out of the figures; on a loaded machine an
    # observation passed over for a newer one, or the last one still running when the world
    # stops, has no step, and the world counts its control as missed
    unstepped = 9 - r["steps"]
    assert 0 <= unstepped <= r["missed_controls"] <= 10
    lat = [r[f"control_{q}_ms"] for q in ("p50", "p95", "p99", "max")]
    assert 0 < lat[0] <= lat[1] <= lat[2] <= lat[3]
    # whether a loaded machine misses controls is the benchmark's to measure, not the test's: a
    # miss must show in the latencies (50 ms for the transport and the world's own wait), but
    # for the first step's, which they leave out, and the unstepped ones'
    if lat[3] < 150.0 - 50.0:
        assert r["missed_controls"] <= 1 + unstepped
    assert r["prediction_error_m"] is None  # 1.5 s is shorter than the 3 s horizon: nothing to score


@pytest.mark.parametrize("args, message", [
    (("solve", "--scenario", "roundabout"), "invalid choice"),
    (("solve", "--players", "7"), "invalid choice"),
    (("bench", "solve", "--players", "2,9"), "between 2 and 4"),
    (("run", "--namespace", "a/*"), "wildcards"),
    (("run", "--duration", "-5"), "expected a time > 0 s"),
    (("simulate", "--duration", "-5"), "expected a time > 0 s"),
    (("evaluate", "--runs", "0", "--out", "x"), "expected an integer >= 1"),
    (("bench", "step", "--seeds", "0"), "expected an integer >= 1"),
    (("bench", "dispatch", "--fault", "nan"), "unrecognized arguments"),  # step's option, not dispatch's
    (("belief", "--timeout", "nan"), "expected a time > 0 s"),
    (("traffic", "highway", "--tau", "1.0", "--out", "x"), "only with one car-following model"),
    (("traffic", "highway", "--noise", "0.1,0.2", "--out", "x"), "3 finite numbers"),
    (("fit-mixture", "a", "--held-out", "a", "--out", "x"), "both calibration and held out"),
    (("replay", "x.csv", "--scene-file", "s.toml", "--drop", "1.5"), "drop"),
    (("run", "--observe", "boxes"), "invalid choice"),
])
def test_bad_arguments_are_refused_with_a_message(args, message):
    out = _run(*args)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Traceback" not in out.stderr


def _two_free_ports() -> str:
    """An endpoint whose port and the next one are both free."""
    import socket

    for _ in range(50):
        with socket.socket() as a:
            a.bind(("127.0.0.1", 0))
            port = a.getsockname()[1]
            with socket.socket() as b:
                try:
                    b.bind(("127.0.0.1", port + 1))
                except OSError:
                    continue
        return f"tcp/127.0.0.1:{port}"
    raise RuntimeError("no two consecutive free ports")


def test_a_pool_of_workers_given_one_listen_port_starts_every_worker_on_a_port_of_its_own():
    import os

    from lucidgames.services.dispatch.dispatcher import Dispatcher
    from tests.zenoh_helpers import free_endpoint, host_session, unique_namespace

    ns, host = unique_namespace(), free_endpoint()
    listen = _two_free_ports()
    with host_session(host) as s, Dispatcher(s, ns) as d:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        proc = subprocess.Popen([sys.executable, "-m", "lucidgames.services.cli", "worker", "--count", "2",
                                 "--namespace", ns, "--connect", host, "--listen", listen],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
        try:
            assert d.wait_for_workers(2, 60.0), "both workers should join"
            port = int(listen.rsplit(":", 1)[1])
            line = proc.stdout.readline()
            assert "2 worker(s)" in line and f":{port}" in line and f":{port + 1}" in line
        finally:
            proc.terminate()
            proc.wait(20)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _processes_with(text: str) -> list[int]:
    import os

    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    if text.encode() in f.read() and _alive(int(d)):
                        out.append(int(d))
            except OSError:
                pass
    return out


def test_sigterm_to_run_stops_its_workers_and_keeps_the_trace_of_the_steps_taken(tmp_path):
    import os
    import signal
    import time

    from tests.zenoh_helpers import free_endpoint, unique_namespace

    ns, trace = unique_namespace(), tmp_path / "trace.jsonl"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.Popen([sys.executable, "-m", "lucidgames.services.cli", "run", "--scenario", "merging",
                             "--players", "2", "--method", "lucidgames", "--duration", "30", "--namespace", ns,
                             "--listen", free_endpoint(), "--trace", str(trace)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not trace.exists() or len(trace.read_text().splitlines()) < 3):
        time.sleep(0.2)
    assert len(_processes_with(ns)) == 3  # the run and its two workers
    proc.send_signal(signal.SIGTERM)
    proc.wait(30)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _processes_with(ns):
        time.sleep(0.2)
    assert _processes_with(ns) == []
    rows = [json.loads(line) for line in trace.read_text().splitlines()]
    assert len(rows) >= 3 and [r["step"] for r in rows[:3]] == [0, 1, 2]


def test_a_pool_worker_whose_parent_dies_exits_on_its_own():
    import os
    import signal
    import time

    from tests.zenoh_helpers import free_endpoint, unique_namespace

    ns = unique_namespace()
    code = ("from lucidgames.services.dispatch.pool import WorkerPool; import time; "
            f"p = WorkerPool(1, {ns!r}, connect=[{free_endpoint()!r}]); print(p.pids[0], flush=True); time.sleep(120)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
    worker = int(parent.stdout.readline())
    time.sleep(1.0)
    assert _alive(worker)
    parent.send_signal(signal.SIGKILL)  # no chance to stop its pool
    parent.wait(10)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _alive(worker):
        time.sleep(0.1)
    assert not _alive(worker)


def test_a_taken_port_is_named_with_the_option_that_changes_it():
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        ep = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        out = _run("run", "--workers", "0", "--duration", "1", "--listen", ep, timeout=60)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert f"{ep} is in use" in out.stderr and "--listen" in out.stderr


def test_waits_with_no_coordinator_say_so():
    """simulate warns while it waits for a control, naming the key, the token and the endpoint;
    belief says no coordinator serves the scene."""
    ep = free_endpoint()
    out = _run("simulate", "--duration", "0.15", "--control-timeout", "6", "--namespace", "nobody", "--connect", ep,
               timeout=60)
    assert out.returncode == 0, out.stderr
    assert "no control for step 0 on nobody/demo/control" in out.stderr
    assert "no coordinator holds nobody/demo/coordinator" in out.stderr and ep in out.stderr
    assert json.loads(out.stdout)["missed_controls"] == 1
    out = _run("belief", "--timeout", "1", "--namespace", "nobody", "--connect", ep, timeout=60)
    assert out.returncode == 1
    assert "no coordinator serves scene 'demo' in namespace 'nobody'" in out.stderr
