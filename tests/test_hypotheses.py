"""The mixture over driver hypotheses: its weights move to the hypothesis that generated the
data, from made-up predictions and from the real game on simulated and straight traffic."""

from dataclasses import replace

import numpy as np
import pytest

from lucidgames.protocol.messages import GameResult, Observation
from lucidgames.services.dispatch.report import BatchReport
from lucidgames.services.estimation.hypotheses import (CONSTANT_VELOCITY, FADING_ACCELERATION, GAME, HYPOTHESES, DriverMixture,
                                            MixtureOptions)
from lucidgames.services.scene.scenarios import Scenario
from lucidgames.services.scene.scene_file import load_scene
from lucidgames.services.sim.simulator import World
from lucidgames.services.coordinator.tracking import FADE_S, TrackedCoordinator
from lucidgames.workers.solver import solve_game

DT, N = 0.15, 21


def _accelerating(x0, v0, a, t0):
    """Positions (N, 2) from time t0 on of a car at x0 + v0 t + a t^2 / 2 in a straight lane."""
    t = t0 + DT * np.arange(N)
    return np.stack([x0 + v0 * t + 0.5 * a * t ** 2, np.full(N, 2.0)], -1)


@pytest.mark.parametrize("truth", HYPOTHESES)
def test_the_weights_move_to_the_hypothesis_that_generated_the_data(truth):
    """Three made-up hypotheses for one car: "game" says it accelerates at 1 m/s^2, constant
    velocity that it holds 20 m/s, the fading acceleration one that it brakes at 1 m/s^2. The
    car does one of them; after 3 s its hypothesis holds almost all the weight, and the blend
    is near its prediction."""
    mix = DriverMixture(DT)
    accel = {GAME: 1.0, CONSTANT_VELOCITY: 0.0, FADING_ACCELERATION: -1.0}
    for k in range(20):
        t = k * DT
        here = _accelerating(0.0, 20.0, accel[truth], t)[0]
        w = mix.observe("car", t, here)
        v_now = 20.0 + accel[truth] * t
        hyps = {h: np.c_[_accelerating(here[0], v_now, a, 0.0), np.zeros((N, 2))] for h, a in accel.items()}
        mix.remember("car", t, hyps)
    assert w[HYPOTHESES.index(truth)] > 0.95
    blended = mix.blend("car", hyps)
    assert np.max(np.abs(blended[:, :2] - hyps[truth][:, :2])) < 0.05 * np.max(np.abs(hyps[GAME] - hyps[CONSTANT_VELOCITY]))


def test_the_weights_of_a_new_car_are_the_priors_and_none_falls_below_its_share():
    # the squared loss, whose 100 m miss takes all the weight a step can take; the log loss is
    # a ratio and moves a step's weights by a bounded amount
    opts = MixtureOptions(prior_game=0.3, prior_acceleration=0.5, share_time_s=2.0, loss="squared")
    mix = DriverMixture(DT, opts)
    np.testing.assert_allclose(mix.weights("new"), [0.3, 0.2, 0.5])
    mix.observe("c", 0.0, np.zeros(2))
    mix.remember("c", 0.0, {GAME: np.zeros((N, 2)), CONSTANT_VELOCITY: np.full((N, 2), 100.0),
                            FADING_ACCELERATION: np.full((N, 2), 100.0)})
    w = mix.observe("c", DT, np.zeros(2))
    share = 1.0 - np.exp(-DT / 2.0)
    # the two far-off hypotheses lose everything but what is shared back to the prior
    assert w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(w[1:], share * opts.prior()[1:], rtol=1e-9)
    for bad in (dict(learning_rate=0.0), dict(share_time_s=-1.0), dict(prior_game=0.6, prior_acceleration=0.4),
                dict(prior_acceleration=0.0), dict(learning_rate=float("nan")), dict(loss="absolute"),
                dict(loss_floor_m2=0.0)):
        with pytest.raises(ValueError):
            MixtureOptions(**bad)


def _track(rng, steps: int):
    """A car whose acceleration switches at random, and three made-up hypotheses of it each
    step: one right but for noise, one holding its speed, one braking."""
    x, v, a = 0.0, 20.0, 0.0
    truth, preds = [], []
    for k in range(steps):
        if k % 15 == 0:
            a = float(rng.choice([-1.0, 0.0, 1.0]))
        truth.append(np.array([x, 2.0]))
        tau = DT * np.arange(N)
        right = np.stack([x + v * tau + 0.5 * a * tau ** 2 + rng.normal(0, 0.3, N), np.full(N, 2.0)], -1)
        hold = np.stack([x + v * tau, np.full(N, 2.0)], -1)
        brake = np.stack([x + v * tau - 0.5 * tau ** 2, np.full(N, 2.0)], -1)
        preds.append({GAME: right, CONSTANT_VELOCITY: hold, FADING_ACCELERATION: brake})
        x, v = x + v * DT + 0.5 * a * DT ** 2, v + a * DT
    return truth, preds


@pytest.mark.parametrize("loss", ["squared", "log"])
def test_the_weights_keep_the_hedge_bound_on_the_losses_as_they_arrive(loss):
    """The forecaster's own guarantee, checked with losses computed here from the truth (not
    the mixture's): the weights' average of each step's arriving losses adds up to at most
    any hypothesis' total plus ln(1 / prior) / eta, the fixed share's sum of ln(1 / (1 - share))
    / eta, and eta / 8 times the sum of each step's squared loss range (Hoeffding's lemma)."""
    rng = np.random.default_rng(3)
    opts = MixtureOptions(learning_rate=2.0, share_time_s=5.0, loss=loss)
    mix = DriverMixture(DT, opts)
    truth, preds = _track(rng, 120)
    horizon = (N - 1) * DT
    paid, total, range2, share_cost = 0.0, np.zeros(3), 0.0, 0.0
    for k in range(len(truth)):
        w = mix.weights("c")
        if k:  # what each earlier prediction's knot at this step costs
            step_loss = np.zeros(3)
            for j in range(max(0, k - (N - 1)), k):
                sq = np.array([(preds[j][h][k - j] - truth[k]) @ (preds[j][h][k - j] - truth[k]) for h in HYPOTHESES])
                if loss == "log":  # each knot's squared error against the best one's, in log
                    sq = np.log((sq + opts.loss_floor_m2) / (sq.min() + opts.loss_floor_m2))
                step_loss += DT * DT / horizon * sq
            paid += float(w @ step_loss)
            total += step_loss
            range2 += float(np.ptp(step_loss)) ** 2
            share_cost += -np.log(np.exp(-DT / opts.share_time_s))
        mix.observe("c", k * DT, truth[k])
        mix.remember("c", k * DT, preds[k])
    eta = opts.learning_rate
    bound = np.min(total + np.log(1.0 / opts.prior()) / eta) + share_cost / eta + eta * range2 / 8.0
    assert paid <= bound
    assert paid < np.max(total)  # the bound has something to bound: the hypotheses differ


def test_the_log_loss_learns_the_same_from_centimetres_as_from_metres():
    """The same car and hypotheses with every error a hundred times smaller (its hypotheses'
    deviations scaled about the truth): the log loss' weights are the same to the floor's
    effect, the squared loss' learn far less from the small errors."""
    rng = np.random.default_rng(5)
    truth, preds = _track(rng, 60)
    # no hypothesis exact (holding the speed is, between accelerations), so the floor stays far
    # below every error at both scales
    preds = [{h: p + rng.normal(0.0, 0.05, p.shape) for h, p in step.items()} for step in preds]

    def weights(scale, loss):
        mix = DriverMixture(DT, MixtureOptions(loss=loss, loss_floor_m2=1e-12))
        for k in range(len(truth)):
            mix.observe("c", k * DT, truth[k])
            # about the truth it will reach: a hypothesis' error at a knot is scaled by `scale`
            future = np.array([truth[min(k + j, len(truth) - 1)] for j in range(N)])
            mix.remember("c", k * DT, {h: future + scale * (p - future) for h, p in preds[k].items()})
        return mix.weights("c")

    np.testing.assert_allclose(weights(0.01, "log"), weights(1.0, "log"), rtol=1e-4)  # the floor, 1e-12 m^2
    prior = MixtureOptions().prior()
    moved_small, moved_large = (np.abs(weights(s, "squared") - prior).sum() for s in (0.01, 1.0))
    assert moved_small < 0.1 * moved_large


def test_the_mixture_follows_a_driver_who_changes_what_he_does():
    """A car holds its speed for 6 s, then brakes at 1 m/s^2: the weight moves from holding to
    braking within 3 s of the change (the share back to the prior lets it)."""
    mix = DriverMixture(DT)
    x, v = 0.0, 20.0
    tau = DT * np.arange(N)
    for k in range(int(12.0 / DT)):
        t = k * DT
        a = -1.0 if t >= 6.0 else 0.0
        mix.observe("c", t, np.array([x, 2.0]))
        hold = np.stack([x + v * tau, np.full(N, 2.0)], -1)
        brake = np.stack([x + v * tau - 0.5 * np.minimum(tau, v) ** 2, np.full(N, 2.0)], -1)
        game = hold + np.array([3.0, 0.0])
        mix.remember("c", t, {GAME: game, CONSTANT_VELOCITY: hold, FADING_ACCELERATION: brake})
        if abs(t - 5.85) < 1e-6:
            assert mix.weights("c")[HYPOTHESES.index(CONSTANT_VELOCITY)] > 0.9
        x, v = x + v * DT + 0.5 * a * DT ** 2, v + a * DT
        if abs(t - 9.0) < 1e-6:
            assert mix.weights("c")[HYPOTHESES.index(FADING_ACCELERATION)] > 0.9


def _local(jobs, deadline=None):
    res = {j.id: GameResult.from_solution(j.id, solve_game(j.problem, j.warm_start, j.options, j.warm_duals))
           for j in jobs}
    return BatchReport(res, len(jobs), 0, sum(not r.solved for r in res.values()), 0.0)


def _highway(**changes):
    import os

    scene = load_scene(os.path.join(os.path.dirname(__file__), "..", "deploy", "scenes", "highway.toml"))
    return replace(scene, prediction="mixture", prior="fixed", players=2, **changes)


@pytest.mark.slow
def test_lane_keepers_win_on_steady_and_accelerating_traffic_and_the_game_on_a_lane_change():
    """The tracked coordinator with the mixture and the real game. A car that holds 24 m/s in
    its lane while the prior's desired speed is 30 m/s: the game predicts it speeds up, the lane
    keepers do not, and they win. One that brakes gently, 0.8 m/s^2: only the fading
    acceleration follows it. A car of the paper's world that wants 30 m/s from 22 m/s: the game
    (at the prior, here its true parameters) predicts its acceleration from the first step,
    before the lane keeper has read it, and the game wins within 7.5 s; so it does for a car of
    the paper's world that wants the next lane, whose lane change only the game predicts."""
    scene = _highway(estimator=replace(_highway().estimator, prior_speed=30.0))
    lane0, lane1, lane2 = scene.lane_centre(0), scene.lane_centre(1), scene.lane_centre(2)
    tc = TrackedCoordinator(scene, "lucidgames", _local)
    for k in range(25):
        t = k * DT
        x = np.array([[30.0 * t, lane0, 0.0, 30.0], [15.0 + 24.0 * t, lane1, 0.0, 24.0]])
        tc.step(Observation("s", k, t, x, ids=("robot", "steady")))
    # the two lane keepers predict it alike (its acceleration is 0): between them they win
    w = tc.mixture.weights("steady")
    assert w[HYPOTHESES.index(CONSTANT_VELOCITY)] + w[HYPOTHESES.index(FADING_ACCELERATION)] > 0.8
    tc = TrackedCoordinator(scene, "lucidgames", _local)
    for k in range(25):
        t = k * DT
        x = np.array([[30.0 * t, lane0, 0.0, 30.0], [15.0 + 24.0 * t - 0.4 * t * t, lane1, 0.0, 24.0 - 0.8 * t]])
        tc.step(Observation("s", k, t, x, ids=("robot", "braking")))
    assert tc.mixture.weights("braking")[HYPOTHESES.index(FADING_ACCELERATION)] > 0.8

    def drive(x0, theta, robot_speed, name):
        world = World(Scenario(name, scene.spec(2), x0, theta), 1)
        tc = TrackedCoordinator(replace(scene, robot=replace(scene.robot, desired_speed=robot_speed, lane=0)),
                                "lucidgames", _local)
        for _ in range(50):
            out = tc.step(replace(world.observe(), ids=("robot", name)))
            world.advance(out.u)
        return tc.mixture.weights(name)

    gamma = scene.estimator.prior_gamma
    # the game's prior weight is 0.02 and the learning rate was chosen on recorded traffic where
    # the game is seldom best: it takes several seconds to win (7.5 s here)
    w = drive(np.array([[0.0, lane0, 0.0, 30.0], [20.0, lane1, 0.0, 22.0]]),
              np.array([[30.0, lane0, 1.0], [30.0, lane1, gamma]]), 30.0, "keen")
    assert w[HYPOTHESES.index(GAME)] > 0.8
    w = drive(np.array([[0.0, lane0, 0.0, 26.0], [30.0, lane2, 0.0, 26.0]]),
              np.array([[26.0, lane0, 1.0], [26.0, lane1, gamma]]), 26.0, "changing")
    assert w[HYPOTHESES.index(GAME)] > 0.45 and np.argmax(w) == HYPOTHESES.index(GAME)


@pytest.mark.parametrize("lateral_fade_s", [np.inf, 0.7])
def test_the_fading_acceleration_line_integrates_its_speed(lateral_fade_s):
    """Against a fine Euler integration of v' = a0 exp(-t / tau), x' = v cos psi and y' = v sin
    psi exp(-t / lateral_fade_s): the knots agree to the trapezoid rule's error, a braking car
    stops at 0 m/s and stays, and the heading is the velocity's direction."""
    from lucidgames.services.planning.planner import fading_acceleration_predictions

    x = np.array([[5.0, 2.0, 0.1, 20.0], [0.0, 0.0, -0.3, 3.0]])
    a0 = np.array([1.5, -4.0])
    X = fading_acceleration_predictions(x, a0, N, DT, 2.0, 45.0, lateral_fade_s)
    h = DT / 1000.0
    for i in range(2):
        p, v = x[i, :2].copy(), x[i, 3]
        for k in range(1, N):
            for j in range(1000):
                t = (k - 1) * DT + j * h
                v_next = max(0.0, v + h * a0[i] * np.exp(-(t + 0.5 * h) / 2.0))
                fade = np.exp(-np.array([t, t + h]) / lateral_fade_s)
                p += 0.5 * h * np.array([(v + v_next) * np.cos(x[i, 2]),
                                         (v * fade[0] + v_next * fade[1]) * np.sin(x[i, 2])])
                v = v_next
            vel = v * np.array([np.cos(x[i, 2]), np.sin(x[i, 2]) * np.exp(-k * DT / lateral_fade_s)])
            assert X[i, k, 3] == pytest.approx(np.hypot(*vel), abs=1e-6)
            if v > 0:
                assert X[i, k, 2] == pytest.approx(np.arctan2(vel[1], vel[0]), abs=1e-9)
            np.testing.assert_allclose(X[i, k, :2], p, atol=0.02)  # the braking car's kink at v = 0
    assert X[1, -1, 3] == 0.0 and np.all(np.diff(X[1, :, 0]) >= 0)


def test_the_tracked_acceleration_is_read_from_the_observed_speeds():
    """A car observed accelerating at 1.2 m/s^2: its fading acceleration line starts at that
    rate; one first seen has none yet (its line is constant velocity's)."""
    scene = _highway()
    tc = TrackedCoordinator(scene, "constant-velocity", _local)
    lane0, lane1 = scene.lane_centre(0), scene.lane_centre(1)
    for k in range(8):
        t = k * DT
        x = {"robot": np.array([25.0 * t, lane0, 0.0, 25.0]),
             "car": np.array([10.0 + 20.0 * t + 0.6 * t * t, lane1, 0.0, 20.0 + 1.2 * t])}
        lines = tc._fading(x, t)
        if k == 0:
            np.testing.assert_allclose(lines["car"][:, 3], 20.0)
    v = lines["car"][:, 3]
    assert (v[1] - v[0]) / DT == pytest.approx(1.2 * np.exp(-0.5 * DT / FADE_S), rel=0.02)


def test_the_observed_acceleration_is_the_least_squares_slope_of_the_last_window():
    """Against numpy's polynomial fit of the samples in the window, from the third sample on;
    a vehicle seen twice has none."""
    from lucidgames.services.estimation.hypotheses import observed_acceleration

    rng = np.random.default_rng(3)
    t = DT * np.arange(15)
    v = 20.0 + 0.7 * t + rng.normal(0.0, 0.2, t.size)
    keep = t >= t[-1] - 1.2 - 1e-9
    slope = lambda tt, vv: observed_acceleration(tt, vv, 1.2, prior_std=None)  # noqa: E731
    assert slope(t, v) == pytest.approx(np.polyfit(t[keep], v[keep], 1)[0], rel=1e-9)
    assert slope(t[:3], v[:3]) == pytest.approx(np.polyfit(t[:3], v[:3], 1)[0], rel=1e-9)
    assert observed_acceleration(t[:2], v[:2], 1.2) == 0.0


def test_a_slope_its_samples_hardly_support_is_shrunk_toward_zero():
    """The posterior mean under a normal prior on the acceleration, against the textbook
    regression on a design matrix: the slope's variance is the residuals' variance (n - 2
    degrees of freedom) times the slope's entry of (X'X)^-1. Exact samples keep their slope."""
    from lucidgames.services.estimation.hypotheses import ACCEL_PRIOR_STD, observed_acceleration

    rng = np.random.default_rng(5)
    t = DT * np.arange(9)
    v = 20.0 + 0.7 * t + rng.normal(0.0, 0.3, t.size)
    X = np.c_[np.ones_like(t), t]
    coef, rss, *_ = np.linalg.lstsq(X, v, rcond=None)
    var = float(rss[0]) / (t.size - 2) * np.linalg.inv(X.T @ X)[1, 1]
    expected = coef[1] * ACCEL_PRIOR_STD ** 2 / (ACCEL_PRIOR_STD ** 2 + var)
    assert observed_acceleration(t, v, 2.0) == pytest.approx(expected, rel=1e-9)
    assert abs(expected) < 0.5 * abs(coef[1])  # 0.3 m/s noise over 1.2 s: most of the slope is noise
    exact = 20.0 + 0.7 * t
    assert observed_acceleration(t, exact, 2.0) == pytest.approx(0.7, rel=1e-6)
