"""A tiny Monte Carlo study end to end: real workers, every output written."""

import json
import os

import numpy as np

from lucidgames.services.tools.evaluation import StudyConfig, run_study
from lucidgames.services.tools.report import checks
from tests.zenoh_helpers import free_endpoint, unique_namespace
import pytest

pytestmark = pytest.mark.slow  # starts Zenoh sessions and worker or service processes


def test_study_writes_summary_figures_and_report(tmp_path):
    cfg = StudyConfig(scenarios=("obstacle",), players=2, runs=2, duration_s=0.9, workers=2,
                      namespace=unique_namespace(), listen=(free_endpoint(),))
    summary = run_study(cfg, str(tmp_path))
    s = json.loads((tmp_path / "paper" / "summary.json").read_text())
    assert s["config"]["world"] == "paper"
    assert s == json.loads(json.dumps(summary))
    sc = s["scenarios"]["obstacle"]
    assert len(sc["t"]) == 6
    for m in ("lucidgames", "robust", "oracle", "prior", "constant-velocity"):
        e = sc["methods"][m]
        assert e["runs"] == 2 and e["failed_runs"] == 0
        assert set(e["prediction_error_m"]) == {"median", "q1", "q3"}
        assert len(e["prediction_error_m"]["median"]) == 6
        assert e["step_mean_ms"] > 0 and e["progress_m"] > 0
    for k in ("speed", "lane", "aggressiveness"):
        q = sc["methods"]["lucidgames"][f"{k}_rel_error"]
        assert all(v is not None and v >= 0 for v in q["median"])
        assert "speed_rel_error" not in sc["methods"]["oracle"]
    # the horizon (3 s) is longer than the run: no prediction can be scored yet
    assert all(v is None for v in sc["methods"]["oracle"]["prediction_error_m"]["median"])
    for f in ("parameter_error.png", "prediction_obstacle.png", "robust_obstacle_speed.png", "runs.jsonl"):
        assert os.path.getsize(tmp_path / "paper" / f) > 0
    report = (tmp_path / "report.md").read_text()
    assert "| claim |" in report and "obstacle | robust | 2 | 0 | 0 |" in report
    assert "## World `paper`" in report and "desired speed 20 +- 5 m/s" in report
    assert any("robust runs with a collision" in c[0] for c in checks(s))


def test_an_error_that_starts_at_zero_has_no_fall_to_report():
    from lucidgames.services.tools.report import _fall
    assert _fall({"median": [0.5, 0.1, 0.05]}) == 10.0
    assert _fall({"median": [0.0, 0.1, 0.05]}) is None  # nothing to fall from: n/a, not a fail
    assert _fall({"median": [0.5, None, 0.0]}) is None


def _timing_summary(lg, oracle, dt=0.5):
    t = [k * dt for k in range(len(lg))]
    q = lambda m: {"median": m, "q1": m, "q3": m}  # noqa: E731
    return {"scenarios": {"s": {"t": t, "methods": {"lucidgames": {"prediction_error_m": q(lg)},
                                                     "oracle": {"prediction_error_m": q(oracle)}}}}}


def test_time_to_oracle_is_when_the_ratio_comes_within_the_factor_and_stays():
    from lucidgames.services.tools.report import oracle_timing

    # ratios 4, 2, 1.2 (in), 1.5 (out again), 1.1, 1.0, 1.2, then unknown (future not seen yet)
    lg = [4.0, 2.0, 1.2, 1.5, 1.1, 1.0, 1.2, None]
    o = oracle_timing(_timing_summary(lg, [1.0] * 7 + [None]))["s"]
    assert o["time_to_oracle_s"] == 2.0  # from t = 4 * 0.5 s on, not the first dip at 1.0 s
    assert o["ratio_at"] == {"1": 1.2, "2": 1.1, "3": 1.2}
    assert o["errors_m_at"]["1"] == (1.2, 1.0)  # the gap in metres beside the ratio
    never = oracle_timing(_timing_summary([2.0, 1.0, 3.0], [1.0, 1.0, 1.0]))["s"]
    assert never["time_to_oracle_s"] is None and never["ratio_at"]["1"] == 3.0


def test_the_robust_planner_passes_the_studys_overtaking_seed_31_without_contact():
    """The one robust collision of the paper-world study (five steps in contact, 1.65 m of
    overlap): the robot, heading down into the right lane beside driver 2, had its ellipses
    shrunk to admit braking straight ahead along that heading, into driver 2's lane. The
    ellipses now leave braking in the lane open, and the robot slows in behind driver 2."""
    from lucidgames.services.sim.episode import EpisodeConfig, run_episode

    ep = run_episode(EpisodeConfig(scenario="overtaking", players=3, method="robust", seed=31, duration_s=12.0,
                                   world="paper", namespace=unique_namespace(), listen=(free_endpoint(),)))
    assert ep.summary["collisions"] == 0 and ep.summary["steps"] == 80
    assert min(r["clearance"] for r in ep.truth) > 0.0



@pytest.mark.slow
def test_a_lockstep_plan_keeps_a_margin_from_the_road_so_the_worlds_noise_cannot_push_the_robot_off():
    """Merging, seed 0, the others seen by position alone: a plan that brought the robot's disk
    to the road's edge with no room left had the world's noise put it 0.05 m nearer, from where
    no plan kept it on the road, and it came 0.11 m past the edge. With LOCKSTEP_MARGIN_M its
    plans keep that far inside, and the disk stays on the road."""
    from lucidgames.services.planning.safety import LOCKSTEP_MARGIN_M
    from lucidgames.services.sim.episode import EpisodeConfig, run_episode

    assert LOCKSTEP_MARGIN_M > 0
    ep = run_episode(EpisodeConfig(scenario="merging", players=3, method="robust", seed=0, duration_s=3.0,
                                   observe="positions", position_noise_m=0.1, namespace=unique_namespace(),
                                   listen=(free_endpoint(),)))
    assert ep.summary["off_road_m"] < 0.0 and ep.summary["collisions"] == 0


def test_relinearised_updates_go_to_the_workers_and_are_counted_with_the_step():
    """Overtaking over real workers with narrow points and one relinearisation: some of the
    first updates land beyond their sigma points, and those steps send a second batch of 2q + 1
    games, counted in the step's games; every belief stays finite. (0.9 s: before the first
    reselection's games join a step's count.)"""
    from lucidgames.services.sim.episode import EpisodeConfig, run_episode

    settings = (("alpha", 0.3), ("box", True), ("relinearize", 1))
    ep = run_episode(EpisodeConfig(scenario="overtaking", players=3, method="lucidgames", seed=1006, duration_s=0.9,
                                   estimator=settings, namespace=unique_namespace(), listen=(free_endpoint(),)))
    q = 6
    batch = 2 * q + 1 + 1  # the sigma points' games and the plan's riding along
    games = [o.games for o in ep.outputs[1:]]
    assert all(g in (batch, batch + 2 * q + 1) for g in games), games
    assert batch + 2 * q + 1 in games
    assert all(np.all(np.isfinite(o.belief.mean)) for o in ep.outputs)


def test_the_prediction_error_is_scored_against_the_true_positions_not_the_noisy_observations():
    """The paper scores the 3 s prediction against the ground-truth trajectory: a prediction of
    the true future scores 0 however noisy the sensor, one of the observed future scores the
    noise, and a future not yet known scores None."""
    from types import SimpleNamespace

    from lucidgames.services.sim.episode import prediction_errors

    rng = np.random.default_rng(3)
    M, N, steps = 3, 5, 8
    x = np.cumsum(rng.normal(size=(steps, M, 4)), axis=0)
    noise = rng.normal(0.0, 0.1, size=x.shape)
    truth = [{"step": k, "x": x[k], "obs": x[k] + noise[k]} for k in range(steps)]
    exact = SimpleNamespace(step=1, prediction=np.stack([x[1 + k] for k in range(N)], 1))
    observed = SimpleNamespace(step=1, prediction=np.stack([x[1 + k] + noise[1 + k] for k in range(N)], 1))
    late = SimpleNamespace(step=steps - 2, prediction=exact.prediction)
    e_exact, e_obs, e_late = prediction_errors([exact, observed, late], truth, N)
    want = np.mean(np.linalg.norm(np.stack([noise[1 + k, 1:, :2] for k in range(1, N)], 1), axis=-1))
    assert e_exact == pytest.approx(0.0, abs=1e-12) and e_obs == pytest.approx(want, rel=1e-12) and e_obs > 0.05
    assert e_late is None
