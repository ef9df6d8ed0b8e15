"""Recorded traffic from a simulator nobody on this project wrote: SUMO (`pip install -e '.[traffic]'`).

`lucidgames traffic highway|onramp|offramp|lanedrop --scenes N --out DIR` builds a SUMO network
(a straight road; an acceleration lane fed by an on-ramp; a deceleration lane to an off-ramp;
the rightmost lane ending), runs drivers
with varied car-following models and speed factors at 0.1 s, and cuts the trajectories into N
scenes of one robot and the vehicles around it: one CSV each (the replay's format, in the
scene file's coordinates, with each driver's true desired speed) and the scene file of the road.
Everything is seeded: the same command writes the same files. `Drivers` picks other drivers
than the default mix (one car-following model with its own reaction time, imperfection and
speed factors, another lane-change model, more or less traffic), and `noise` adds a sensor's
Gaussian noise to the logged states, so that what a mixture or a window is chosen on and what
it is tested on can differ in more than the seed.
"""

from __future__ import annotations

import csv
import os
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

LIMIT = 33.33  # [m/s] the network's speed limit
KINDS = ("highway", "onramp", "offramp", "lanedrop")


@dataclass(frozen=True)
class Road:
    lanes: int
    width: float  # [m] of a lane
    length: float  # [m] of the main road
    # (x where the extra lane starts, where it has closed): an on-ramp's acceleration lane, an
    # off-ramp's deceleration lane; a lane drop's (x where the rightmost lane ends, the same)
    ramp: tuple[float, float] | None
    kind: str = "highway"  # one of KINDS


RAMP = (1000.0, 1200.0)
DROP_X = 1200.0  # [m] where a lane drop's rightmost lane ends
EXIT_M = 300.0  # [m] along the road, the off-ramp's exit from the deceleration lane to its end
RAMP_FLOWS = {"onramp": "g", "offramp": "x"}  # the ramp's own cars: their flow's id, their ids' prefix
TAPER_M = 60.0  # [m] the scene file's taper of the acceleration lane
CAR_FOLLOWING = ("mix", "IDM", "Krauss")
LANE_CHANGE = ("SL2015", "LC2013")


@dataclass(frozen=True)
class Drivers:
    """Who drives. "mix": IDM and Krauss cars and IDM trucks of varied reaction times and speed
    factors (the default); "IDM" or "Krauss": cars of that model alone, with reaction time `tau`
    [s], Krauss' imperfection `sigma` [-] and speed factors normal(mean, std) of the limit.
    `lane_change`: SUMO's sublane model (SL2015, 0.8 m lateral resolution) or LC2013 (whole
    lanes at once); `flow` [veh/h] on the main road."""

    car_following: str = "mix"
    tau: float | None = None
    sigma: float | None = None
    speed_factor: tuple[float, float] | None = None
    lane_change: str = "SL2015"
    flow: float = 2400.0

    def __post_init__(self):
        if self.car_following not in CAR_FOLLOWING:
            raise ValueError(f"traffic: car following {self.car_following!r}: one of {list(CAR_FOLLOWING)}")
        if self.lane_change not in LANE_CHANGE:
            raise ValueError(f"traffic: lane change {self.lane_change!r}: one of {list(LANE_CHANGE)}")
        tuned = [n for n in ("tau", "sigma", "speed_factor") if getattr(self, n) is not None]
        if self.car_following == "mix" and tuned:
            raise ValueError(f"traffic: {', '.join(tuned)} only with one car-following model (IDM or Krauss)")
        if self.sigma is not None and self.car_following != "Krauss":
            raise ValueError("traffic: sigma is Krauss' imperfection: only with Krauss")
        if self.tau is not None and not 0.3 <= self.tau <= 3.0:
            raise ValueError(f"traffic: tau {self.tau} s: need 0.3 to 3 s")
        if self.sigma is not None and not 0.0 <= self.sigma <= 1.0:
            raise ValueError(f"traffic: sigma {self.sigma}: need 0 to 1")
        if self.speed_factor is not None and not (0.5 <= self.speed_factor[0] <= 1.5 and 0.0 <= self.speed_factor[1] <= 0.3):
            raise ValueError(f"traffic: speed factor {self.speed_factor}: need a mean of 0.5 to 1.5, a std of 0 to 0.3")
        if not 100.0 <= self.flow <= 6000.0:
            raise ValueError(f"traffic: flow {self.flow} veh/h: need 100 to 6000")

    def vtypes(self) -> list[str]:
        if self.car_following == "mix":
            return [
                '<vType id="calm" carFollowModel="IDM" speedFactor="normc(0.95,0.08,0.7,1.2)" tau="1.4" minGap="2.5" '
                'lcCooperative="1" length="4.6" width="1.8" probability="0.4"/>',
                '<vType id="brisk" carFollowModel="Krauss" sigma="0.3" speedFactor="normc(1.1,0.1,0.8,1.3)" tau="1.0" '
                'lcSpeedGain="2" length="4.4" width="1.8" probability="0.4"/>',
                '<vType id="truck" vClass="truck" carFollowModel="IDM" speedFactor="normc(0.8,0.05,0.7,0.9)" tau="1.6" '
                'length="12" width="2.5" probability="0.2"/>',
            ]
        m, s = self.speed_factor or (1.0, 0.1)
        extra = (f' tau="{self.tau}"' if self.tau is not None else "") + \
            (f' sigma="{self.sigma}"' if self.sigma is not None else "")
        return [f'<vType id="car" carFollowModel="{self.car_following}" speedFactor="normc({m},{s},{max(0.2, m - 3 * s)},'
                f'{m + 3 * s})"{extra} length="4.5" width="1.8" probability="1"/>']


@dataclass(frozen=True)
class SensorNoise:
    """Independent Gaussian noise added to every logged row: positions [m], heading [rad] and
    speed [m/s] standard deviations; the log keeps the noisy values only, as a sensor would."""

    position: float = 0.0
    heading: float = 0.0
    speed: float = 0.0

    def __post_init__(self):
        v = (self.position, self.heading, self.speed)
        if not all(np.isfinite(x) and 0.0 <= x for x in v) or self.position > 2.0 or self.heading > 0.5 or self.speed > 3.0:
            raise ValueError(f"traffic: noise {v}: need 0-2 m, 0-0.5 rad and 0-3 m/s")

    @property
    def any(self) -> bool:
        return self.position > 0 or self.heading > 0 or self.speed > 0


def _sumo_bin(name: str) -> str:
    try:
        import sumo
    except ImportError:
        raise RuntimeError("SUMO is not installed: pip install -e '.[traffic]' (eclipse-sumo)") from None
    return os.path.join(sumo.SUMO_HOME, "bin", name)


def _layout(road: Road) -> tuple[list, list, str]:
    """The network's nodes (id, x, y), edges (id, from, to, lanes) and connections (XML lines)."""
    n = road.lanes
    nodes = [("a", 0.0, 0.0), ("e", road.length, 0.0)]
    if road.ramp is None:
        return nodes, [("main", "a", "e", n)], ""
    x0, x1 = road.ramp
    if road.kind == "lanedrop":
        # the rightmost lane (SUMO's 0) has no way on: its cars must change lanes before x0
        return (nodes + [("m0", x0, 0.0)], [("main", "a", "m0", n), ("after", "m0", "e", n - 1)],
                "".join(f'  <connection from="main" to="after" fromLane="{i}" toLane="{i - 1}"/>\n' for i in range(1, n)))
    nodes += [("m0", x0, 0.0), ("m1", x1, 0.0)]
    edges = [("main", "a", "m0", n), ("accel", "m0", "m1", n + 1), ("after", "m1", "e", n)]
    through = "".join(f'  <connection from="accel" to="after" fromLane="{i + 1}" toLane="{i}"/>\n' for i in range(n))
    into = "".join(f'  <connection from="main" to="accel" fromLane="{i}" toLane="{i + 1}"/>\n' for i in range(n))
    if road.kind == "offramp":
        # the deceleration lane opens off the rightmost lane and leads to the exit
        nodes.append(("x", x1 + EXIT_M, -60.0))
        edges.append(("exit", "m1", "x", 1))
        return nodes, edges, (into + '  <connection from="main" to="accel" fromLane="0" toLane="0"/>\n' + through
                              + '  <connection from="accel" to="exit" fromLane="0" toLane="0"/>\n')
    # the ramp feeds the acceleration lane (lane 0 of "accel"), the main road the others
    nodes.append(("r", x0 - 300.0, -60.0))
    edges.append(("ramp", "r", "m0", 1))
    return nodes, edges, '  <connection from="ramp" to="accel" fromLane="0" toLane="0"/>\n' + into + through


def _network(road: Road, d: str) -> str:
    nodes, edges, con = _layout(road)
    with open(os.path.join(d, "n.nod.xml"), "w") as f:
        f.write("<nodes>\n" + "".join(f'  <node id="{i}" x="{x}" y="{y}"/>\n' for i, x, y in nodes) + "</nodes>\n")
    with open(os.path.join(d, "n.edg.xml"), "w") as f:
        f.write("<edges>\n" + "".join(
            f'  <edge id="{i}" from="{a}" to="{b}" numLanes="{k}" speed="{LIMIT}" width="{road.width}"/>\n'
            for i, a, b, k in edges) + "</edges>\n")
    with open(os.path.join(d, "n.con.xml"), "w") as f:
        f.write("<connections>\n" + con + "</connections>\n")
    net = os.path.join(d, "n.net.xml")
    subprocess.run([_sumo_bin("netconvert"), "-n", os.path.join(d, "n.nod.xml"), "-e", os.path.join(d, "n.edg.xml"),
                    "-x", os.path.join(d, "n.con.xml"), "-o", net, "--no-turnarounds", "true", "--offset.disable-normalization", "true"],
                   check=True, capture_output=True)
    return net


def _routes(road: Road, d: str, duration: float, drivers: Drivers) -> str:
    types = drivers.vtypes()
    main = {"highway": "main", "lanedrop": "main after"}.get(road.kind, "main accel after")
    flows = [f'<flow id="f" type="mix" begin="0" end="{duration}" vehsPerHour="{drivers.flow:g}" departLane="random" '
             f'departSpeed="desired" route="r_main"/>']
    routes = [f'<route id="r_main" edges="{main}"/>']
    if road.kind == "onramp":
        routes.append('<route id="r_ramp" edges="ramp accel after"/>')
        flows.append(f'<flow id="{RAMP_FLOWS["onramp"]}" type="mix" begin="0" end="{duration}" vehsPerHour="500" '
                     f'departLane="0" departSpeed="desired" route="r_ramp"/>')
    if road.kind == "offramp":
        routes.append('<route id="r_exit" edges="main accel exit"/>')
        flows.append(f'<flow id="{RAMP_FLOWS["offramp"]}" type="mix" begin="0" end="{duration}" vehsPerHour="500" '
                     f'departLane="random" departSpeed="desired" route="r_exit"/>')
    late = ""
    if road.kind == "lanedrop":
        # cars that keep to the ending lane until it ends (a low strategic eagerness): SUMO's
        # own drivers leave it long before the drop
        late = ('<vType id="late" carFollowModel="IDM" speedFactor="normc(0.95,0.08,0.7,1.2)" tau="1.2" '
                'lcStrategic="0.05" lcCooperative="1" length="4.6" width="1.8"/>\n')
        flows.append(f'<flow id="d" type="late" begin="0" end="{duration}" vehsPerHour="500" departLane="0" '
                     f'departSpeed="desired" route="r_main"/>')
    path = os.path.join(d, "r.rou.xml")
    with open(path, "w") as f:
        f.write('<routes>\n<vTypeDistribution id="mix">\n' + "\n".join(types) + "\n</vTypeDistribution>\n" + late
                + "\n".join(routes + flows) + "\n</routes>\n")
    return path


def _simulate(net: str, routes: str, d: str, duration: float, seed: int, lane_change: str) -> tuple[str, str]:
    fcd, vr = os.path.join(d, "fcd.xml"), os.path.join(d, "vr.xml")
    # SUMO runs its sublane model (SL2015) when given a lateral resolution, LC2013 without
    sublane = ["--lateral-resolution", "0.8"] if lane_change == "SL2015" else []
    subprocess.run([_sumo_bin("sumo"), "-n", net, "-r", routes, "--step-length", "0.1", "--end", str(duration),
                    "--seed", str(seed), "--fcd-output", fcd, "--vehroute-output", vr,
                    "--vehroute-output.speedfactor", "true", "--no-step-log", "true", *sublane],
                   check=True, capture_output=True)
    return fcd, vr


def _tracks(fcd: str, vr: str, road: Road) -> tuple[dict, dict]:
    """Per vehicle, rows (t, x, y, heading, speed, length, width) in the scene's coordinates:
    SUMO puts an eastbound edge's lanes to the right of its line, so the through lanes' right
    edge is at y = -lanes * width, and the acceleration lane lies below it."""
    desired = {}
    for v in ET.parse(vr).getroot().iter("vehicle"):
        desired[v.get("id")] = float(v.get("speedFactor", "1")) * LIMIT
    sizes = {"truck": (12.0, 2.5)}
    tracks: dict = {}
    y_right = -road.lanes * road.width
    for ts in ET.parse(fcd).getroot().iter("timestep"):
        t = float(ts.get("time"))
        for v in ts.iter("vehicle"):
            lane = v.get("lane", "")
            if lane.startswith(("ramp", "exit", ":")):
                continue  # on a ramp, and inside junctions: not on our road
            y = float(v.get("y")) - y_right
            heading = np.deg2rad(90.0 - float(v.get("angle")))
            L, W = sizes.get(v.get("type", ""), (4.5, 1.8))
            tracks.setdefault(v.get("id"), []).append((t, float(v.get("x")), y, heading, float(v.get("speed")), L, W))
    return tracks, desired


def _at(rows: list, t: float):
    for r in rows:
        if abs(r[0] - t) < 1e-6:
            return r
    return None


def _scenes(tracks: dict, desired: dict, n: int, span_s: float, reach_m: float, rng, x_window,
            flow: str | None) -> list[list]:
    """n scenes of span_s each. Highway and lane drop: a robot chosen at random among the
    vehicles in the window of interest, with every vehicle within reach_m of it at its first
    sample there. On- and off-ramp: each scene starts as a car of the ramp's `flow` (its ids'
    prefix) enters the window (the acceleration lane; the last stretch before the deceleration
    lane); the robot is the vehicle nearest to it, and the scene holds that car and every
    vehicle near the robot."""
    ramp = flow is not None
    anchors = [vid for vid, rows in tracks.items() if rows[-1][0] - rows[0][0] > span_s + 1.0
               and (vid.startswith(flow + ".") if ramp else True)]
    rng.shuffle(anchors)
    out = []
    for anchor in anchors:
        first = [r for r in tracks[anchor] if x_window[0] <= r[1] <= x_window[1]]
        if not first:
            continue
        t0, p0 = first[0][0], np.array(first[0][1:3])
        near = sorted((float(np.linalg.norm(np.array(s[1:3]) - p0)), o) for o, rows in tracks.items()
                      if o != anchor and (s := _at(rows, t0)) is not None)
        robot = near[0][1] if ramp and near else anchor
        pr = np.array(_at(tracks[robot], t0)[1:3])
        members = [robot] + [o for o, rows in tracks.items() if o != robot and (s := _at(rows, t0)) is not None
                             and np.linalg.norm(np.array(s[1:3]) - pr) < reach_m]
        if len(members) < 3 or any(tracks[m][-1][0] < t0 + 2.0 for m in members[:3]):
            continue
        scene = [(round(s[0] - t0, 3), m, *s[1:], desired.get(m, LIMIT))
                 for m in members for s in tracks[m] if t0 - 1e-9 <= s[0] <= t0 + span_s + 1e-9]
        out.append(scene)
        if len(out) == n:
            break
    return out


def scene_text(kind: str, road: Road) -> str:
    """The scene file of a generated road."""
    text = (f"# The road of the SUMO {kind} logs beside this file.\n[road]\nlanes = {road.lanes}\n"
            f"lane_width = {road.width}\nspeed_limit = {LIMIT}\n")
    if road.kind == "lanedrop":
        # SUMO's lane is whole up to its end and then gone: the closure's taper starts there
        text += (f"\n[[road.closures]]\nlane = 0\nx_start = {road.ramp[0] + TAPER_M}\nx_end = {road.length + 1000.0}\n"
                 f"taper = {TAPER_M}\n")
    elif road.ramp is not None:
        # SUMO's extra lane is whole up to its end, where the taper starts. An off-ramp's lane
        # goes on along the exit, since its cars leave the road there rather than merge back
        end = road.ramp[1] + (EXIT_M if road.kind == "offramp" else TAPER_M)
        text += f"\n[road.acceleration_lane]\nx_start = {road.ramp[0]}\nx_end = {end}\ntaper = {TAPER_M}\n"
    text += "\n[vehicles]\nradius = 1.2\n"
    return text


def make_traffic(kind: str, scenes: int, out: str, seed: int = 1, span_s: float = 12.0, lanes: int = 3,
                 lane_width: float = 3.5, drivers: Drivers = Drivers(), noise: SensorNoise = SensorNoise()) -> list[str]:
    """Write `scenes` CSV logs and `scene.toml` into out; returns the CSV paths. The noise is
    drawn from numpy's default generator seeded with `seed`, in the logs' order."""
    if kind not in KINDS:
        raise ValueError(f"traffic: unknown kind {kind!r}; choose one of {list(KINDS)}")
    if not (1 <= lanes <= 6 and 2.5 <= lane_width <= 5.0):
        raise ValueError("traffic: need 1 to 6 lanes of 2.5 to 5 m")
    if kind == "lanedrop" and lanes < 2:
        raise ValueError("traffic: a lane drop needs at least 2 lanes")
    ramp = RAMP if kind in ("onramp", "offramp") else (DROP_X, DROP_X) if kind == "lanedrop" else None
    road = Road(lanes, lane_width, 2500.0, ramp, kind)
    os.makedirs(out, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        net = _network(road, d)
        fcd, vr = _simulate(net, _routes(road, d, 420.0, drivers), d, 420.0, seed, drivers.lane_change)
        tracks, desired = _tracks(fcd, vr, road)
    window = {"highway": (400.0, 1800.0), "onramp": (RAMP[0], RAMP[0] + 40.0),
              "offramp": (RAMP[0] - 150.0, RAMP[0] - 100.0), "lanedrop": (DROP_X - 300.0, DROP_X - 200.0)}[kind]
    rng = np.random.default_rng(seed)
    paths = []
    noisy = np.random.default_rng(seed)
    std = np.array([noise.position, noise.position, noise.heading, noise.speed])
    for i, rows in enumerate(_scenes(tracks, desired, scenes, span_s, 60.0, rng, window, RAMP_FLOWS.get(kind))):
        p = os.path.join(out, f"{kind}-{i:03d}.csv")
        with open(p, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t", "id", "x", "y", "heading", "speed", "length", "width", "desired_speed"])
            for r in rows:
                vals = list(r[2:])
                if noise.any:
                    vals[:4] = np.asarray(vals[:4]) + std * noisy.standard_normal(4)
                    vals[3] = max(0.0, float(vals[3]))
                w.writerow([r[0], r[1], *(round(float(v), 4) for v in vals)])
        paths.append(p)
    with open(os.path.join(out, "scene.toml"), "w") as f:
        f.write(scene_text(kind, road))
    return paths
