"""A robot written from docs/protocol.md alone (zenoh, json and msgpack, none of ours) drives a
kinematic car from the coordinator's controls on each example scene file: a slower car ahead in
its lane and a faster one coming up in the next lane, at a sensor's own pace, idle and with both
cores kept busy by other processes.

Asserted: every observation gets a control (a skipped one too), no observation is refused or
answered with an error, every step whose control is not its own plan's names its fallback, the
robot's disk stays on the scene's road and at least the vehicles' radii from every car. By
default a few of the cases run for 10 s each; with LUCIDGAMES_ROBOT_MATRIX=1 every scene at
every period, idle and loaded, for 30 s (what docs/performance.md reports)."""

import json
import os
import pathlib
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest

from lucidgames.services.scene.scene_file import load_scene
from tests.zenoh_helpers import free_endpoint, stop_processes, unique_namespace, wait_for_line

pytestmark = pytest.mark.slow  # starts Zenoh sessions, a coordinator and worker processes

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "lucidgames.services.cli"]

# The robot: observations as JSON, controls and reports read as MessagePack with arrays as
# {"__nd__": 1, "dtype", "shape", "data"} (docs/protocol.md), a unicycle integrated at 10 ms.
# The other cars hold their speed and lane, but leave a lane that is closed ahead for the centre
# of the next one up (1 m/s sideways, from 80 m before the closure's taper), without looking.
ROBOT = r'''
import json, math, sys, threading, time
import msgpack, zenoh

ep, ns, period, duration = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
world = json.loads(sys.argv[5])
def arr(d):
    import struct
    n = 1
    for s in d["shape"]:
        n *= s
    return list(struct.unpack("<%dd" % n, d["data"]))
def hook(d):
    return arr(d) if d.get("__nd__") == 1 else d
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([ep]))
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
controls, reports, errors = {}, {}, []
lock = threading.Lock()
def on_control(sample):
    m = msgpack.unpackb(sample.payload.to_bytes(), object_hook=hook, raw=False)
    with lock:
        controls[m["step"]] = (time.monotonic(), m["u"])
def on_report(sample):
    m = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
    with lock:
        reports[m["step"]] = m
def on_error(sample):
    errors.append(msgpack.unpackb(sample.payload.to_bytes(), raw=False))
subs = [s.declare_subscriber(f"{ns}/demo/control", on_control), s.declare_subscriber(f"{ns}/demo/report", on_report),
        s.declare_subscriber(f"{ns}/demo/error", on_error)]
time.sleep(1.0)
robot, cars = list(world["robot"]), [list(c) for c in world["cars"]]
moving = set()  # the cars leaving a closed lane: each goes on to the next lane's centre
def drive(c, h):
    c[0] += h * c[3]
    for x0, x1, y_top, y_next in world["closures"]:
        if x0 - 80.0 <= c[0] <= x1 and (c[1] < y_top or id(c) in moving) and c[1] < y_next:
            moving.add(id(c))
            c[1] = min(y_next, c[1] + h * 1.0)
u = [0.0, 0.0]
sent, track, min_gap = {}, [], 1e9
start = time.monotonic()
step = 0
while time.monotonic() - start < duration:
    t = step * period
    obs = {"v": 1, "kind": "observation", "scene": "demo", "step": step, "t": round(t, 6),
           "x": [robot] + cars, "ids": ["ego"] + ["car%d" % i for i in range(len(cars))]}
    sent[step] = time.monotonic()
    s.put(f"{ns}/demo/observation", json.dumps(obs).encode())
    # the period passes: apply the newest control as it comes, integrating at 10 ms
    end = start + (step + 1) * period
    while time.monotonic() < end:
        with lock:
            if controls:
                u = controls[max(controls)][1]
        h = 0.01
        x, y, th, v = robot
        robot = [x + h * v * math.cos(th), y + h * v * math.sin(th), th + h * u[0], max(0.0, v + h * u[1])]
        for c in cars:
            drive(c, h)
            min_gap = min(min_gap, math.hypot(robot[0] - c[0], robot[1] - c[1]))
        if not track or robot[0] - track[-1][0] > 0.5:
            track.append((robot[0], robot[1]))
        time.sleep(max(0.0, min(h, end - time.monotonic())))
    step += 1
time.sleep(2.0)
with lock:
    got = {k: controls[k][0] - sent[k] for k in sent if k in controls}
    fallbacks = sorted({r.get("fallback", "").split(":")[0] for r in reports.values() if r.get("fallback")})
    unnamed = [k for k, r in reports.items() if r.get("plan_status") != "solved" and not r.get("fallback")]
lat = sorted(got.values())
print(json.dumps({"steps": step, "controls": len(got), "reports": len(reports), "errors": len(errors),
                  "error_texts": [e.get("error") for e in errors[:3]], "min_gap_m": min_gap, "track": track,
                  "p50_ms": 1e3 * lat[len(lat) // 2] if lat else None,
                  "p99_ms": 1e3 * lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else None,
                  "fallback_steps": sum(1 for r in reports.values() if r.get("fallback")),
                  "fallbacks": fallbacks, "unnamed": unnamed, "missing": [k for k in sent if k not in controls][:30]}))
s.close()
'''

# Per scene: the robot and the two cars (x [m], y [m], heading [rad], speed [m/s]): the slower one
# 30 m ahead in the robot's lane, the faster one 20 m behind in the next lane up.
SCENES = {
    "highway": ([0.0, 5.625, 0.0, 28.0], [[30.0, 5.625, 0.0, 24.0], [-20.0, 9.375, 0.0, 32.0]]),
    # beside the on-ramp's acceleration lane, which closes ahead
    "onramp": ([950.0, 1.75, 0.0, 28.0], [[980.0, 1.75, 0.0, 24.0], [930.0, 5.25, 0.0, 32.0]]),
    # in the lane that is closed 300 m on
    "closure": ([0.0, 1.75, 0.0, 20.0], [[30.0, 1.75, 0.0, 15.0], [-20.0, 5.25, 0.0, 24.0]]),
}
PERIODS = (0.05, 0.1, 0.15, 0.2)
FULL = os.environ.get("LUCIDGAMES_ROBOT_MATRIX") == "1"
# the highway at 0.2 s idle: a steep lane change's controls, each held over 0.2 s
CASES = ([(s, p, load) for s in SCENES for p in PERIODS for load in (False, True)] if FULL else
         [("highway", 0.1, False), ("highway", 0.1, True), ("highway", 0.2, False), ("onramp", 0.05, False),
          ("closure", 0.1, True), ("closure", 0.2, True)])
DURATION_S = 30.0 if FULL else 10.0
# [m] how far the robot's disk may pass a road edge: the planner keeps it on the road at the
# knots of a plan started from where the robot will be, and the robot applies each control one
# latency late over its own period, a few centimetres of lateral error
EDGE_TOL_M = 0.15


def _world(scene_name: str) -> tuple[dict, object]:
    path = ROOT / f"deploy/scenes/{scene_name}.toml"
    scene = load_scene(path)
    robot, cars = SCENES[scene_name]
    w = scene.lane_width
    closures = [(c["x_start"] - c["taper"], c["x_end"], (c["lane"] + 1) * w, (c["lane"] + 1.5) * w)
                for c in tomllib.loads(path.read_text())["road"].get("closures", [])]
    return {"robot": robot, "cars": cars, "closures": closures}, scene


def _drive(ep: str, ns: str, period: float, duration: float, world: dict) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", ROBOT, ep, ns, str(period), str(duration), json.dumps(world)],
                         capture_output=True, text=True, timeout=duration + 120, env=env, cwd="/")
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _pool(tmp_path, scene_name: str):
    ep, ns = free_endpoint(), unique_namespace()
    # the coordinator prints a line a step: to a file, which never fills as an unread pipe would
    log = tmp_path / "coordinator.log"
    with open(log, "w") as out:
        coord = subprocess.Popen(CLI + ["coordinator", "--scene-file", str(ROOT / f"deploy/scenes/{scene_name}.toml"),
                                        "--namespace", ns, "--listen", ep], stdout=out, stderr=subprocess.STDOUT)
    workers = subprocess.Popen(CLI + ["worker", "--count", "2", "--namespace", ns, "--connect", ep],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for_line(log, "coordinator for scene")
    return ep, ns, log, (workers, coord)


def _busy(n: int, seconds: float) -> list:
    loop = f"import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end: pass\n"
    return [subprocess.Popen([sys.executable, "-c", loop]) for _ in range(n)]


@pytest.mark.parametrize("scene_name, period, load", CASES)
def test_a_robot_of_its_own_stays_on_the_road_and_clear_of_every_car(tmp_path, scene_name, period, load):
    world, scene = _world(scene_name)
    ep, ns, log, procs = _pool(tmp_path, scene_name)
    hogs = []
    try:
        assert "coordinator for scene" in log.read_text(), log.read_text()[-2000:]
        time.sleep(2.0)  # the workers' tokens reach the coordinator
        hogs = _busy(2, DURATION_S + 30.0) if load else []
        r = _drive(ep, ns, period, DURATION_S, world)
    finally:
        for h in hogs:
            h.kill()
        stop_processes(procs)
    track = np.array(r.pop("track"))
    rad = scene.radius
    low, _ = scene.road.lower(track[:, 0])
    past = np.maximum(low - (track[:, 1] - rad), track[:, 1] + rad - scene.road.y_max)  # [m] past an edge
    off = float(np.max(past))
    summary = {"scene": scene_name, "period_s": period, "loaded": load, "off_road_m": off,
               "off_road_at": track[int(np.argmax(past))].tolist(),
               "fallback_share": r["fallback_steps"] / max(1, r["reports"]),
               **{k: v for k, v in r.items() if k not in ("missing", "unnamed")}}
    print(json.dumps(summary))
    assert r["errors"] == 0, r["error_texts"]
    assert r["controls"] == r["steps"], r["missing"]  # every observation got its control
    assert not r["unnamed"]  # a step whose control is not its own plan's names its fallback
    assert all(f.startswith(("previous plan", "minimal-risk", "constant velocity", "robust without"))
               for f in r["fallbacks"])
    assert off <= EDGE_TOL_M, summary
    assert r["min_gap_m"] >= 2 * rad, summary
