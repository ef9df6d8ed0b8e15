"""Replaying recorded traffic: logs read and resampled, predictions scored, and the command on
committed SUMO logs through real workers over Zenoh."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from lucidgames.services.tools.replay import score
from lucidgames.services.tools.replay_log import LogError, read_log, record
from tests.zenoh_helpers import free_endpoint, unique_namespace

pytestmark = pytest.mark.slow  # starts Zenoh sessions and worker or service processes

DATA = pathlib.Path(__file__).resolve().parent / "data" / "sumo"


def _write(tmp_path, rows, header="t,id,x,y,heading,speed,desired_speed"):
    p = tmp_path / "log.csv"
    p.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    return str(p)


def _straight_log(tmp_path, dt=0.1, steps=60):
    """Three cars at constant speed: the robot, one 10 m ahead in the next lane, one far away."""
    rows = []
    for k in range(steps):
        t = round(k * dt, 6)
        for vid, x0, y, v in (("ego", 0.0, 1.75, 30.0), ("a", 10.0, 5.25, 25.0), ("far", 500.0, 1.75, 20.0)):
            rows.append((t, vid, x0 + v * t, y, 0.0, v, v + 1.0))
    return _write(tmp_path, rows)


def test_a_recording_resamples_the_log_at_the_knot_period(tmp_path):
    log = read_log(_straight_log(tmp_path))
    assert log.first_id == "ego"
    rec = record(log, "ego", 0.15)
    assert all(ids == ("ego", "a", "far") for ids in rec.ids)  # the robot first
    np.testing.assert_allclose(np.diff(rec.t), 0.15)
    # interpolated between the 0.1 s samples: the exact straight line
    np.testing.assert_allclose([rec.state(k, "a")[0] for k in range(len(rec.t))], 10.0 + 25.0 * rec.t, atol=1e-9)
    assert rec.desired_speed["a"] == 26.0


def test_every_vehicle_of_the_log_is_recorded_while_it_is_there(tmp_path):
    rows = [(round(0.1 * k, 6), vid, 30.0 * 0.1 * k + x0, 1.75, 0.0, 30.0, 31.0)
            for k in range(30) for vid, x0 in (("ego", 0.0), ("late", 20.0)) if vid == "ego" or k >= 10]
    rec = record(read_log(_write(tmp_path, rows)), "ego", 0.15)
    assert rec.ids[0] == ("ego",) and all(ids == ("ego", "late") for t, ids in zip(rec.t, rec.ids) if t >= 1.0)
    assert rec.state(0, "late") is None and rec.desired_speed == {"ego": 31.0, "late": 31.0}


def test_constant_velocity_scores_zero_on_straight_traffic_and_a_wrong_prediction_its_error(tmp_path):
    from types import SimpleNamespace

    rec = record(read_log(_straight_log(tmp_path)), "ego", 0.15)
    N = 21
    outputs = []
    for k in range(len(rec.t)):
        game = ("ego", "a")
        X = np.full((2, N, 4), np.nan)
        if k + N - 1 < len(rec.t):
            X = np.stack([np.stack([rec.state(k + j, v) for j in range(N)]) for v in game])
        X = X + np.array([0.0, 0.5, 0.0, 0.0])  # half a metre aside all along
        outputs.append(SimpleNamespace(in_game=game, prediction=X))
    ade, cv, _, fading = score(rec, outputs, N, 0.15)
    scored = [k for k, a in enumerate(ade) if a]
    assert scored == list(range(len(rec.t) - N + 1))  # every step whose future is logged, and only those
    np.testing.assert_allclose([cv[k][0] for k in scored], 0.0, atol=1e-9)
    np.testing.assert_allclose([fading[k][0] for k in scored], 0.0, atol=1e-9)  # no acceleration: constant velocity
    np.testing.assert_allclose([ade[k][0] for k in scored], 0.5, atol=1e-9)


@pytest.mark.parametrize("rows, header, message", [
    ([(0.0, "a", 1.0, 2.0, 0.0, 3.0)], "t,id,x,y,speed,foo", "missing column"),
    ([(0.0, "a", "one", 2.0, 0.0, 3.0, 1.0)], None, "row 2: not a number"),
    ([(0.0, "a", 1.0, 2.0, 0.0, 3.0, 1.0), (0.0, "a", 1.0, 2.0, 0.0, 3.0, 1.0)], None, "two samples at one time"),
    ([(0.0, "a", "nan", 2.0, 0.0, 3.0, 1.0)], None, "NaN"),
])
def test_a_bad_log_is_refused_naming_the_row(rows, header, message, tmp_path):
    path = _write(tmp_path, rows, header) if header else _write(tmp_path, rows)
    with pytest.raises(LogError, match=message):
        read_log(path)


@pytest.mark.parametrize("kind", ["highway", "onramp"])
def test_replay_of_a_committed_sumo_log_answers_every_step_and_scores_both_methods(kind):
    log = DATA / f"{kind}-000.csv"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-m", "lucidgames.services.cli", "replay", str(log),
                          "--scene-file", str(DATA / f"{kind}.toml"), "--workers", "1", "--json",
                          "--namespace", unique_namespace(),
                          "--listen", free_endpoint()],
                         capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    rec = record(read_log(str(log)), read_log(str(log)).first_id, 0.15)
    assert d["replay"]["logs"] == 1 and d["replay"]["vehicles"] >= 2 and d["replay"]["scored"] > 0
    assert d["replay"]["steps"] == len(rec.t) - 1  # every observation got its step
    for m in ("lucidgames", "constant-velocity"):
        assert d["ade_m"][m]["median"] is not None and 0.0 <= d["ade_m"][m]["median"] < 10.0
    assert d["games"]["solved"] > 0 and d["step_ms"]["p99"] >= d["step_ms"]["p50"] > 0
    assert d["desired_speed_rel_error_final"]["median"] is not None
    causes = d["step_ms_by_cause"]
    assert sum(c["steps"] for c in causes.values()) == d["replay"]["steps"] and causes["first steps"]["steps"] == 2
    assert max(c["max"] for c in causes.values()) == pytest.approx(d["step_ms"]["max"])
    # every step's control latency, from the observation's arrival (so a little past its step's time)
    c = d["control_ms"]
    assert 0 < c["p50"] <= c["p99"] <= c["max"] and c["p50"] >= 0.5 * d["step_ms"]["p50"]
    assert len(d["ade_by_time"]["t"]) == len(d["ade_by_time"]["lucidgames"]) == len(rec.t) - 1
    # the logs are long enough to score the 3 s prediction made 3 s in
    assert all(d["ade_at_s"]["3"][m] is not None for m in ("lucidgames", "constant-velocity"))


def test_tracked_traffic_with_its_estimator_games_solved_ahead_scores_as_with_them_solved_after():
    """A committed SUMO log through real workers, the tracked coordinator solving each step's
    sigma-point games ahead (its plans sent alone, urgent) and after the observation: the same
    predictions to the last digit."""
    from lucidgames.services.sim.episode import Infrastructure
    from lucidgames.services.tools.replay import replay_recording
    from lucidgames.services.scene.scene_file import load_scene

    scene = load_scene(str(DATA / "highway.toml"))
    log = read_log(str(DATA / "highway-000.csv"))
    rec = record(log, scene.robot.id or log.first_id, scene.dt)
    flags = []  # each batch's urgency
    with Infrastructure(1, unique_namespace(), (free_endpoint(),)) as infra:
        infra.require_workers()
        solve = infra.dispatcher.solve

        def counted(jobs, batch=None, deadline=None, urgent=False):
            flags.append(urgent)
            return solve(jobs, batch, deadline, urgent)

        infra.dispatcher.solve = counted
        after = replay_recording(infra, scene, rec, "lucidgames", "after", pipeline=False)
        n_after = sum(flags)
        ahead = replay_recording(infra, scene, rec, "lucidgames", "ahead", pipeline=True)
    assert n_after == 0 and sum(flags) > len(rec.t) // 2
    assert after.ade == ahead.ade and after.games == ahead.games


def test_a_log_off_the_scene_files_road_is_refused_before_any_replay(tmp_path):
    """The on-ramp log against the highway's scene (no on-ramp): an error naming the log, before
    a session opens; each log on its own road fits."""
    from lucidgames.services.scene.scene_file import load_scene
    from lucidgames.services.tools.replay_log import check_fits

    for kind in ("highway", "onramp"):
        check_fits(read_log(str(DATA / f"{kind}-000.csv")), load_scene(str(DATA / f"{kind}.toml")).spec(1).road, kind)
    folder = tmp_path / "logs"
    folder.mkdir()
    (folder / "onramp-000.csv").write_text((DATA / "onramp-000.csv").read_text())
    out = subprocess.run([sys.executable, "-m", "lucidgames.services.cli", "replay", str(folder),
                          "--scene-file", str(DATA / "highway.toml"), "--workers", "0"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "onramp-000: " in out.stderr and "off the road of scene" in out.stderr


def test_a_replay_step_is_named_by_the_first_cause_that_holds():
    from types import SimpleNamespace as NS

    from lucidgames.services.tools.replay import step_cause

    def out(ids=("r", "a"), unsolved=0, failed=0, status="solved"):
        return NS(in_game=ids, unsolved=unsolved, failed=failed, plan_status=status)

    assert step_cause([], out()) == step_cause([out()], out()) == "first steps"
    assert step_cause([out(), out()], out(ids=("r", "a", "b"), unsolved=3)) == "vehicles entered or left the game"
    assert step_cause([out(), out(ids=("r", "b"))], out(ids=("r", "b"))) == "vehicles entered or left the game"
    assert step_cause([out(), out()], out(failed=1, status="max_iterations")) == "a game unsolved or failed"
    assert step_cause([out(), out()], out(status="max_iterations")) == "the plan unsolved"
    assert step_cause([out(), out()], out()) == "ordinary"
