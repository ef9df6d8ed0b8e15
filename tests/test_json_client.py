"""A client that speaks zenoh and JSON only (none of ours, no MessagePack) drives a real
coordinator: JSON observations in, JSON controls, predictions and reports out, each put saying
its encoding, and a get on each output key answers the latest one as JSON."""

import json
import subprocess
import sys

import numpy as np
import pytest

from lucidgames.services.scene.scenarios import make_scenario
from tests.zenoh_helpers import free_endpoint, stop_processes, unique_namespace, wait_for_line

pytestmark = pytest.mark.slow  # starts Zenoh sessions, a coordinator and a worker process

CLI = [sys.executable, "-m", "lucidgames.services.cli"]

CLIENT = r'''
import json, sys, threading, time
import zenoh

ep, ns, x0, steps = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), int(sys.argv[4])
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([ep]))
conf.insert_json5("scouting/multicast/enabled", "false")
got = {"control": [], "prediction": [], "report": [], "error": []}
encodings = set()
lock = threading.Lock()
def keep(leaf):
    def on_sample(sample):
        with lock:
            encodings.add(str(sample.encoding))
            got[leaf].append(json.loads(sample.payload.to_bytes()))
    return on_sample
with zenoh.open(conf) as s:
    subs = [s.declare_subscriber(f"{ns}/demo/{leaf}", keep(leaf)) for leaf in got]
    time.sleep(1.0)
    x = [list(r) for r in x0]
    for step in range(steps):
        obs = {"v": 1, "kind": "observation", "scene": "demo", "step": step, "t": 0.15 * step, "x": x}
        s.put(f"{ns}/demo/observation", json.dumps(obs))
        end = time.monotonic() + 60.0
        while time.monotonic() < end:
            with lock:
                if any(r["step"] == step for r in got["report"]):
                    break
            time.sleep(0.01)
        for r in x:  # everyone on at constant speed: a sensor's next frame
            r[0] += 0.15 * r[3]
    latest = {}
    for leaf in ("control", "prediction", "report", "belief"):
        replies = list(s.get(f"{ns}/demo/{leaf}?format=json", timeout=10.0))
        r = replies[0]
        latest[leaf] = {"encoding": str(r.ok.encoding), "msg": json.loads(r.ok.payload.to_bytes())}
    bad = list(s.get(f"{ns}/demo/control?format=xml", timeout=10.0))
    latest["xml"] = bad[0].err.payload.to_bytes().decode()
    for sub in subs:
        sub.undeclare()
print(json.dumps({"got": got, "encodings": sorted(encodings), "latest": latest}))
'''


def test_a_json_only_client_reads_every_output_of_a_real_coordinator(tmp_path):
    ns, ep = unique_namespace(), free_endpoint()
    sc = make_scenario("merging", 2, 3)
    x0 = np.asarray(sc.x0, float).tolist()
    steps = 4
    procs = []
    try:
        log = tmp_path / "coordinator.log"
        with open(log, "w") as f:
            procs.append(subprocess.Popen(CLI + ["coordinator", "--scenario", "merging", "--players", "2", "--seed",
                                                 "3", "--method", "lucidgames", "--namespace", ns, "--listen", ep,
                                                 "--deadline", "0", "--output-format", "json"],
                                          stdout=f, stderr=subprocess.STDOUT))
        assert wait_for_line(log, "coordinator for scene"), log.read_text()
        procs.append(subprocess.Popen(CLI + ["worker", "--count", "1", "--namespace", ns, "--connect", ep],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        out = subprocess.run([sys.executable, "-c", CLIENT, ep, ns, json.dumps(x0), str(steps)],
                             capture_output=True, text=True, timeout=240)
    finally:
        stop_processes(procs)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    got, latest = r["got"], r["latest"]
    assert got["error"] == []
    assert r["encodings"] == ["application/json"]
    assert sorted(c["step"] for c in got["control"]) == list(range(steps))
    for c in got["control"]:
        assert c["kind"] == "control" and len(c["u"]) == 2 and all(len(k) == 4 for k in c["plan"])
    assert [p["step"] for p in got["prediction"]] == list(range(steps))
    M, N = len(x0), len(got["control"][0]["plan"])
    p = got["prediction"][-1]
    assert np.asarray(p["X_mean"]).shape == (M, N, 4)
    assert np.asarray(p["X_sigma"]).shape[1:] == (M, N, 4)  # the sigma points' games, a JSON array of them
    assert [s["step"] for s in got["report"]] == list(range(steps))
    assert any(s["update"] == "done" for s in got["report"]), [s["update"] for s in got["report"]]
    assert all(s["plan_status"] and s["schema"].startswith("lucidgames.status/") for s in got["report"])
    # a get answers the latest as JSON, whatever the puts were
    for leaf in ("control", "prediction", "report"):
        assert latest[leaf]["encoding"] == "application/json"
        assert latest[leaf]["msg"]["step"] == steps - 1
    assert latest["control"]["msg"]["u"] == got["control"][-1]["u"]
    assert latest["belief"]["msg"]["schema"].startswith("lucidgames.belief/")
    assert "unknown format 'xml'" in latest["xml"]
