"""Replaying recorded traffic: logs read and resampled, predictions scored, and the command on
committed SUMO logs through real workers over Zenoh."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from lucidgames.services.replay import score
from lucidgames.services.replay_log import LogError, read_log, select
from tests.zenoh_helpers import free_endpoint, unique_namespace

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


def test_a_selection_is_the_robot_and_its_nearest_resampled_at_the_knot_period(tmp_path):
    log = read_log(_straight_log(tmp_path))
    assert log.first_id == "ego"
    sel = select(log, "ego", 2, 0.15)
    assert sel.ids == ("ego", "a")
    np.testing.assert_allclose(np.diff(sel.t), 0.15)
    # interpolated between the 0.1 s samples: the exact straight line
    np.testing.assert_allclose(sel.X[:, 1, 0], 10.0 + 25.0 * sel.t, atol=1e-9)
    np.testing.assert_allclose(sel.desired_speed, [31.0, 26.0])


def test_constant_velocity_scores_zero_on_straight_traffic_and_a_wrong_prediction_its_error(tmp_path):
    sel = select(read_log(_straight_log(tmp_path)), "ego", 2, 0.15)
    N = 21
    truth = [sel.X[k: k + N].transpose(1, 0, 2) for k in range(len(sel.t) - N + 1)]  # (M, N, 4) each
    off = [X + np.array([0.0, 0.5, 0.0, 0.0]) for X in truth]  # half a metre aside all along
    ade, cv = score(sel, off, N, 0.15)
    k = np.isfinite(ade[:, 0])
    assert k.sum() == len(truth)
    np.testing.assert_allclose(cv[k], 0.0, atol=1e-9)
    np.testing.assert_allclose(ade[k], 0.5, atol=1e-9)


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
    sel = select(read_log(str(log)), read_log(str(log)).first_id, 3, 0.15)
    assert d["replay"]["logs"] == 1 and d["replay"]["vehicles"] == 3
    assert d["replay"]["steps"] == len(sel.t) - 1  # every observation got its step
    for m in ("lucidgames", "constant-velocity"):
        assert d["ade_m"][m]["median"] is not None and 0.0 <= d["ade_m"][m]["median"] < 10.0
    assert d["games"]["solved"] > 0 and d["step_ms"]["p99"] >= d["step_ms"]["p50"] > 0
    assert d["desired_speed_rel_error_final"]["median"] is not None
    assert len(d["ade_by_time"]["t"]) == len(d["ade_by_time"]["lucidgames"]) == len(sel.t)
