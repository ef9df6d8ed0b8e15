"""Scene files: a user's road from TOML, and a coordinator started on one from the command line."""

from dataclasses import replace
import json
import os
import pathlib
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zenoh

from tests.inprocess import solve_in_process
from lucidgames.protocol import codec, keys
from lucidgames.protocol.game import GameProblem, Road, Step
from lucidgames.protocol.solution import SolverOptions
from lucidgames.protocol.messages import decode_control
from lucidgames.services.estimation.estimator import ParameterSpace
from lucidgames.services.scene.scenarios import make_scenario, sample_scene
from lucidgames.services.scene.scene_file import SceneConfig, SceneError, load_scene, parse_scene
from lucidgames.workers.solver import solve_game
from tests import tolerances as tol
from tests.zenoh_helpers import free_endpoint, unique_namespace, workers

ROOT = pathlib.Path(__file__).resolve().parents[1]
W = 3.6


def _scene(text: str, tmp_path, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return load_scene(str(p))


@pytest.mark.parametrize("name, text, road", [
    # the paper's roads, written by hand as a user would, against their definitions in numbers
    ("overtaking", "[road]\nlanes = 3\nlane_width = 3.6\n", Road(0.0, 3 * W, lane_width=W)),
    ("merging", "[road]\nlanes = 2\nlane_width = 3.6\n[road.acceleration_lane]\nx_end = 100.0\ntaper = 60.0\n",
     Road(-W, 2 * W, (Step(40.0, 100.0, W),), W)),
    ("obstacle", "[road]\nlanes = 2\nlane_width = 3.6\n[[road.closures]]\nlane = 0\nx_start = 60.0\nx_end = 75.0\n",
     Road(0.0, 2 * W, (Step(45.0, 60.0, W), Step(75.0, 90.0, -W)), W)),
])
def test_a_builtin_road_written_as_a_scene_file_is_the_same_game(name, text, road, tmp_path):
    """With the paper's lateral scale and no recovery written out it is the paper's game; by
    default a scene's game differs from it in those two alone (both for recorded traffic)."""
    scene = _scene(text, tmp_path)
    assert scene.road == road
    paper = "[game]\nlateral_scale = 1.0\nrecovery_knots = 0\n"
    assert _scene(text + paper, tmp_path).spec(3) == make_scenario(name, 3, 0).spec
    default = scene.spec(3)
    assert default.weights.lateral_scale == SceneConfig.lateral_scale != 1.0 and default.recovery_knots == 10
    assert replace(default, weights=replace(default.weights, lateral_scale=1.0), recovery_knots=0) == \
        make_scenario(name, 3, 0).spec


def test_a_recorded_car_past_the_modelled_edge_is_played_with_the_scene_default(tmp_path):
    """A recorded robot drives 0.2 m nearer the road's edge than its disk allows (a sublane model
    lets a 1.8 m wide car hug the edge; the game's disk is 1.2 m). With the scene's default the
    game is solved and certified and the disk is back on the road from `recovery_knots`; with
    the exact constraints it is not solved at all."""
    scene = _scene("[road]\nlanes = 3\nlane_width = 3.5\n[vehicles]\nradius = 1.2\n[game]\nplayers = 3\n", tmp_path)
    x0 = np.array([[631.36, 9.5, 0.01, 27.68], [638.19, 4.15, 0.0, 26.72], [605.76, 6.8, 0.0, 31.11]])
    theta = np.array([[27.7, 8.75, 1.0], [26.7, 5.25, 1.5], [31.1, 5.25, 1.5]])
    spec = scene.spec()
    assert spec.road.y_max - scene.radius - x0[0, 1] == pytest.approx(-0.2)
    exact = solve_game(GameProblem(replace(spec, recovery_knots=0), x0, theta))
    assert not exact.solved
    sol = solve_game(GameProblem(spec, x0, theta), options=SolverOptions(certify=True))
    assert sol.solved
    assert np.all(sol.kkt_residual <= tol.KKT) and np.all(sol.best_response_gap <= tol.BEST_RESPONSE)
    edge = spec.road.y_max - scene.radius - sol.X[0, spec.recovery_knots:, 1]
    assert np.all(edge >= tol.CLEARANCE)


@pytest.mark.parametrize("text, message", [
    ("[road]\nlanes = 3\nlane_widht = 3.5\n", "unknown key road.lane_widht"),
    ("[road]\nlanes = 3\n[road.acceleration_lane]\nx_end = 10.0\ntapr = 5.0\n", "unknown key road.acceleration_lane.tapr"),
    ("[road]\nlanes = 3\n[robots]\nid = 'a'\n", "unknown key robots"),
    ("[road]\nlanes = 3\n[estimator]\nprior = 'guess'\n", "choose 'observed' or 'fixed'"),
    ("[road]\nlanes = 0\n", "road.lanes: 0 is outside"),
    ("[road]\nlanes = true\n", "road.lanes: expected an integer"),
    ("[road]\nlanes = 3\n[[road.closures]]\nlane = 1\nx_start = 1.0\nx_end = 2.0\n", "only the rightmost lane"),
    ("[vehicles]\nradius = 1.0\n", "missing table [road]"),
    ("[road\nlanes = 3\n", "not TOML"),
])
def test_a_bad_scene_file_is_refused_naming_the_key(text, message, tmp_path):
    with pytest.raises(SceneError, match=message.replace("[", r"\[").replace("]", r"\]")) as err:
        _scene(text, tmp_path)
    assert "s.toml" in str(err.value)


def test_the_observed_prior_starts_each_vehicle_at_its_speed_in_its_lane(tmp_path):
    scene = _scene("[road]\nlanes = 3\nlane_width = 3.5\n[game]\nplayers = 3\n", tmp_path)
    x = np.array([[0.0, 5.0, 0.0, 30.0], [20.0, 1.2, 0.0, 38.5], [-15.0, 9.9, 0.0, 41.0]])
    space = ParameterSpace(scene.spec(), scene.estimator)
    robot, belief = scene.initial(x, space)
    np.testing.assert_allclose(robot, [30.0, 5.25, 1.0])  # its own speed, the centre of lane 1
    np.testing.assert_allclose(belief.mean.reshape(2, 3)[:, :2], [[38.5, 1.75], [41.0, 8.75]])
    np.testing.assert_allclose(belief.cov, space.prior().cov)
    fixed = parse_scene({"road": {"lanes": 3, "speed_limit": 33.0}, "estimator": {"prior": "fixed"}})
    space = ParameterSpace(fixed.spec(), fixed.estimator)
    assert fixed.initial(x, space)[1].mean[0] == 33.0  # the speed limit, whatever the car drives


@pytest.mark.parametrize("name", ["highway", "onramp", "closure"])
def test_the_example_scenes_sample_a_start_on_their_road(name):
    scene = load_scene(str(ROOT / "deploy" / "scenes" / f"{name}.toml"))
    sc = sample_scene(scene, 3)
    low, _ = sc.spec.road.lower(sc.x0[:, 0])
    r = np.asarray(sc.spec.radii)
    assert np.all(sc.x0[:, 1] - r >= low - 0.25) and np.all(sc.x0[:, 1] + r <= sc.spec.road.y_max + 0.25)
    if name == "onramp":
        assert sc.x0[1, 1] < 0  # a car on the acceleration lane


def _wait_for_line(proc, marker: str, timeout_s: float) -> None:
    """Until the process prints `marker` (it listens from then on), or fail with its stderr."""
    import select

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the coordinator exited: {proc.stderr.read()}")
        ready, _, _ = select.select([proc.stdout], [], [], 0.2)
        if ready and marker in proc.stdout.readline():
            return
    pytest.fail(f"no {marker!r} within {timeout_s} s")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["closure", "highway", "onramp"])
def test_coordinator_on_a_scene_file_answers_json_observations_from_a_plain_client(name):
    """`lucidgames coordinator --scene-file` over real Zenoh with a real worker, on each example
    scene; the observations are JSON with plain lists and ids, from a client that uses no
    project code."""
    ns, ep = unique_namespace(), free_endpoint()
    scene = ROOT / "deploy" / "scenes" / f"{name}.toml"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.Popen([sys.executable, "-m", "lucidgames.services.cli", "coordinator", "--scene-file", str(scene),
                             "--method", "lucidgames", "--namespace", ns, "--listen", ep,
                             # what is tested is the protocol and the estimate, not the machine's
                             # speed: no step deadline (2 shared cores may be busy with others)
                             "--deadline", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        _wait_for_line(proc, "lucidgames: coordinator for scene", 60.0)
        with workers(1, ns, ep):
            c = zenoh.Config()
            c.insert_json5("mode", '"client"')
            c.insert_json5("connect/endpoints", f'["{ep}"]')
            c.insert_json5("scouting/multicast/enabled", "false")
            with zenoh.open(c) as s:
                controls, reports = [], []
                sub = s.declare_subscriber(keys.control(ns, "demo"), lambda smp: controls.append(decode_control(smp.payload.to_bytes())))
                sub_r = s.declare_subscriber(keys.step_report(ns, "demo"),
                                             lambda smp: reports.append(msgpack.unpackb(smp.payload.to_bytes())))
                predictions = []
                sub_p = s.declare_subscriber(keys.prediction(ns, "demo"),
                                             lambda smp: predictions.append(codec.unpack(smp.payload.to_bytes())))
                x = np.array([[1050.0, 5.25, 0.0, 20.0], [1030.0, 1.75, 0.0, 22.0], [1075.0, 1.75, 0.0, 19.0]])
                if name == "closure":
                    x[:, 0] -= 950.0  # before the closure
                ids = ["ego", "car 1", "car 2"]  # onramp's robot is "ego"; the others take the first row
                for k in range(4):
                    obs = {"v": 1, "kind": "observation", "scene": "demo", "step": k, "t": 0.15 * k, "x": x.tolist(),
                           "ids": ids}
                    deadline = time.monotonic() + 60.0
                    while not any(ct.step == k for ct in controls) and time.monotonic() < deadline:
                        s.put(keys.observation(ns, "demo"), json.dumps(obs).encode(),
                              encoding=zenoh.Encoding("application/json"))
                        time.sleep(0.5 if k == 0 else 0.2)
                    assert any(ct.step == k for ct in controls), proc.stderr.read() if proc.poll() is not None else ""
                    x[:, 0] += x[:, 3] * 0.15
                sub.undeclare()
                # the report and the prediction follow the control, after the update
                deadline = time.monotonic() + 60.0
                while time.monotonic() < deadline and not (any(r["step"] == 3 for r in reports) and predictions
                                                          and predictions[-1]["step"] == 3):
                    time.sleep(0.05)
                sub_r.undeclare()
                sub_p.undeclare()
                reply = next(iter(s.get(keys.belief(ns, "demo") + "?format=json", timeout=10)))
                belief = json.loads(reply.ok.payload.to_bytes())
        # the prior came from the first observation: each car is believed to want about its speed
        assert belief["agents"] == ["car 1", "car 2"]
        speeds = np.array(belief["mean"]).reshape(2, 3)[:, 0]
        np.testing.assert_allclose(speeds, [22.0, 19.0], atol=2.0)
        # every step reported what it did, in plain values
        by_step = {r["step"]: r for r in reports}
        assert set(by_step) >= {0, 1, 2, 3}
        assert all(r["schema"] == "lucidgames.status/1" and r["players"] == 3 for r in reports)
        assert by_step[0]["update"].startswith("none: the first observation")
        assert all(by_step[k]["update"] == "done" and by_step[k]["games"] >= 7 for k in (1, 2, 3)), \
            [(r["step"], r["update"], r["games"]) for r in reports]
        # and how far to trust it: per vehicle in the game but the robot, its NIS and the share
        # of each parameter's variance the update removed
        for k in (1, 2, 3):
            r = by_step[k]
            assert len(r["nis"]) == len(r["information"]) == 2 and all(v >= 0 for v in r["nis"])
            assert all(len(row) == 3 and all(0.0 <= v <= 1.0 for v in row) for row in r["information"])
        assert by_step[0]["nis"] == [] and by_step[0]["information"] == []
        # the scene's default mixture prediction says how much of each row is the game's
        last = predictions[-1]
        assert last["hypotheses"] == ["game", "constant-velocity", "fading-acceleration"]
        assert last["weights"].shape == (3, 3)
        assert np.all(np.isnan(last["weights"][0])) and np.allclose(last["weights"][1:].sum(1), 1.0)
    finally:
        proc.terminate()
        proc.wait(10)


def test_tracked_vehicles_come_and_go_and_the_game_holds_the_robot_and_its_nearest():
    from lucidgames.protocol.messages import Observation
    from lucidgames.services.coordinator.tracking import TrackedCoordinator

    solve_batch = solve_in_process

    scene = parse_scene({"road": {"lanes": 3, "lane_width": 3.5}, "robot": {"id": "ego"}, "game": {"players": 3}})
    tc = TrackedCoordinator(scene, "lucidgames", solve_batch, drop_after_s=0.5)
    cars = {"ego": [0.0, 5.25, 0.0, 25.0], "a": [15.0, 1.75, 0.0, 24.0], "b": [-20.0, 8.75, 0.0, 27.0],
            "far": [200.0, 5.25, 0.0, 30.0], "ditch": [5.0, -6.0, 0.0, 0.0]}
    seen = []
    for k in range(12):
        t = 0.15 * k
        now = {vid: s for vid, s in cars.items() if not (vid == "a" and k >= 6)}  # a leaves at step 6
        if k >= 3:
            now["c"] = [8.0 + 26.0 * (t - 0.45), 5.25 + 3.5, 0.0, 26.0]  # c enters at step 3, close by
        ids = tuple(now)
        x = np.array([[s[0] + s[3] * t if vid != "c" else s[0], *s[1:]] for vid, s in now.items()])
        out = tc.step(Observation("demo", k, t, x, ids=ids))
        seen.append((out.in_game, dict(out.out_of_game)))
        assert np.all(np.isfinite(out.u)) and out.prediction.shape[0] == len(out.in_game)
        other_ids, X_others = out.others  # every plausible vehicle left out, at constant velocity
        assert set(other_ids) == {v for v, why in out.out_of_game if not why.startswith("implausible")}
        assert X_others.shape == (len(other_ids), 21, 4)
    assert seen[0][0] == ("ego", "a", "b")  # the two nearest on the road
    assert seen[0][1] == {"far": "beyond the game's 3 vehicles", "ditch": "off the described road"}
    assert "c" in seen[3][0] and "a" not in seen[6][0]
    ids, names, mean, cov = tc.belief_view()
    # a was forgotten 0.5 s after it left; the vehicles never in the game have no estimate
    assert ids == ["b", "c"]
    assert names[:3] == [f"{ids[0]}.speed", f"{ids[0]}.lane", f"{ids[0]}.aggressiveness"]
    assert mean.shape == (3 * len(ids),) and np.all(np.linalg.eigvalsh(cov) >= 0)
    with pytest.raises(ValueError, match="the robot 'ego' is not among"):
        tc.step(Observation("demo", 12, 1.8, np.zeros((1, 4)), ids=("zz",)))


def test_the_sigma_mean_prediction_is_the_weighted_mean_of_the_sigma_points_games_from_the_observation():
    """With estimator.game_prediction = "sigma-mean" each other vehicle's row is the UKF
    mean-weighted sum of the sigma points' trajectories of the step's update, moved to start
    at the observed position (checked against a plain loop over the sigma points); the
    robot's row stays its plan, and a step without an update keeps the game's at the mean (the
    mixture, off here, would blend the row with constant velocity's)."""
    from lucidgames.protocol.messages import GameResult, Observation
    from lucidgames.services.dispatch.report import BatchReport
    from lucidgames.services.coordinator.tracking import TrackedCoordinator
    from lucidgames.workers.solver import solve_game

    def solve_batch(jobs, deadline=None):
        res = {j.id: GameResult.from_solution(j.id, solve_game(j.problem, j.warm_start, j.options, j.warm_duals))
               for j in jobs}
        return BatchReport(res, len(jobs), 0, 0, 0.0)

    data = {"road": {"lanes": 3, "lane_width": 3.5}, "robot": {"id": "ego"}, "game": {"players": 2},
            "estimator": {"game_prediction": "sigma-mean", "prediction": "game"}}
    tc = TrackedCoordinator(parse_scene(data), "lucidgames", solve_batch)
    for k in range(4):
        t = 0.15 * k
        x = np.array([[25.0 * t, 5.25, 0.0, 25.0], [12.0 + 22.0 * t, 1.75 + 0.1 * t, 0.02, 22.0]])
        out = tc.step(Observation("demo", k, t, x, ids=("ego", "a")))
        if out.sigma_trajectories is None:
            continue
        S, w = out.sigma_trajectories, out.sigma_weights
        expect = sum(w[i] * S[i, 1] for i in range(S.shape[0]))
        expect[:, :2] += x[1, :2] - expect[0, :2]
        np.testing.assert_allclose(out.prediction[1], expect, atol=1e-12)
        np.testing.assert_array_equal(out.prediction[0], out.plan)
        np.testing.assert_allclose(out.prediction[1, 0, :2], x[1, :2], atol=1e-12)
    assert k == 3 and out.sigma_trajectories is not None
    with pytest.raises(SceneError, match="estimator.game_prediction: 'median'"):
        parse_scene({**data, "estimator": {"game_prediction": "median"}})
