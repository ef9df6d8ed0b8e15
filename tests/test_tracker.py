"""Vehicles seen by position alone: the tracking filter against least squares, and what the
coordinator does with such observations."""

from dataclasses import replace

import numpy as np
import pytest

from lucidgames.protocol.codec import DecodeError
from lucidgames.protocol.messages import Observation, decode_observation, encode_observation
from lucidgames.services.estimation.tracker import StateTracker, TrackerOptions


def _car(t, x0=5.0, y0=2.0, v=25.0, heading=0.05):
    return np.array([x0 + v * np.cos(heading) * t, y0 + v * np.sin(heading) * t])


def test_with_no_process_noise_the_filter_is_the_least_squares_line_through_the_detections():
    """White acceleration noise near 0 and a velocity prior near flat: the Kalman filter's
    velocity is the least-squares slope of the positions over time, and its position the
    fitted line at the last time (numpy's polynomial fit, an independent method)."""
    rng = np.random.default_rng(4)
    tr = StateTracker(TrackerOptions(accel_psd=(1e-12, 1e-12), manoeuvre_psd=None, initial_speed_std=1e6))
    t = 0.15 * np.arange(12)
    z = np.array([_car(tk) for tk in t]) + rng.normal(0.0, 0.1, (t.size, 2))
    for tk, zk in zip(t, z):
        tr.update("c", float(tk), np.array([zk[0], zk[1], np.nan, np.nan]), 0.1)
    s = tr.tracks["c"].s
    for axis in (0, 1):
        slope, icpt = np.polyfit(t, z[:, axis], 1)
        # the velocity prior is near flat, not flat (1e12 m^2/s^2, which also costs digits in P)
        assert s[2 + axis] == pytest.approx(slope, rel=1e-5, abs=1e-6)
        assert s[axis] == pytest.approx(slope * t[-1] + icpt, abs=1e-4)


def _feed(tr, path, noise, rng, mu=None):
    """Positions (K, 2) every 0.15 s with noise [m] into tracker tr; its (x, y, heading, speed)
    rows (K, 4). The manoeuvring model's probability after each goes to the list mu, if given."""
    out = []
    for k, p in enumerate(path):
        out.append(tr.update("c", 0.15 * k, np.array([*(p + rng.normal(0.0, noise, 2)), np.nan, np.nan]), noise))
        if mu is not None:
            mu.append(tr.tracks["c"].mu[-1])
    return np.array(out)


def test_an_imm_of_two_equal_models_is_the_single_model_filter():
    """Two copies of one model mix to that model whatever the chain does: the IMM's moments are
    the Kalman filter's, detections and misses alike."""
    rng = np.random.default_rng(8)
    path = np.array([_car(0.15 * k) for k in range(30)])
    path = np.delete(path, [10, 11, 12], axis=0)
    one = StateTracker(TrackerOptions(manoeuvre_psd=None))
    two = StateTracker(TrackerOptions(manoeuvre_psd=TrackerOptions().accel_psd, switch_rate=3.0))
    for k, p in enumerate(path):
        t = 0.15 * (k + 3 * (k >= 10))
        z = np.array([*(p + rng.normal(0.0, 0.1, 2)), np.nan, np.nan])
        np.testing.assert_allclose(two.update("c", t, z, 0.1), one.update("c", t, z, 0.1), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(two.tracks["c"].P, one.tracks["c"].P, rtol=1e-10, atol=1e-14)
    assert two.tracks["c"].mu.sum() == pytest.approx(1.0)


def _lane_change(k):
    """A car at 25 m/s that moves 3.5 m across the road over 3 s from 1.5 s (a smooth S-curve)."""
    t = 0.15 * k
    s = np.clip((t - 1.5) / 3.0, 0.0, 1.0)
    return np.array([25.0 * t, 1.75 + 3.5 * (s - np.sin(2 * np.pi * s) / (2 * np.pi))])


def test_the_imm_follows_a_lane_change_the_lane_keeping_filter_lags_and_keeps_a_steady_car_steadier_than_one_noisy_model():
    """Against the truth of an S-curve lane change under 0.1 m noise, over 20 noise draws: the
    manoeuvring model takes over during the change, and the IMM's worst position across the
    road is nearer than its lane-keeping model's alone; on a straight car its heading is
    steadier than the one model of the manoeuvring noise that would follow the change too."""
    imm = TrackerOptions()
    keeping, noisy = replace(imm, manoeuvre_psd=None), replace(imm, accel_psd=imm.manoeuvre_psd, manoeuvre_psd=None)
    change = np.array([_lane_change(k) for k in range(50)])
    straight = np.array([_car(0.15 * k, heading=0.0) for k in range(50)])
    worst, jitter, mu_rise = {}, {}, []
    for name, opts in (("keeping", keeping), ("noisy", noisy), ("imm", imm)):
        worst[name], jitter[name] = [], []
        for seed in range(20):
            tr = StateTracker(opts)
            rows = _feed(tr, change, 0.1, np.random.default_rng(seed), mu := [])
            worst[name].append(np.max(np.abs(rows[10:, 1] - change[10:, 1])))
            if name == "imm":
                mu_rise.append(max(mu[10:35]) - mu[9])
            jitter[name].append(np.std(_feed(StateTracker(opts), straight, 0.1, np.random.default_rng(100 + seed))[10:, 2]))
    assert np.median(mu_rise) > 0.3  # the lane change moves the chain to the manoeuvring model
    assert np.median(worst["imm"]) < 0.5 * np.median(worst["keeping"])
    assert np.median(jitter["imm"]) < 0.5 * np.median(jitter["noisy"])


def test_tracker_options_refuse_what_they_cannot_mean():
    for bad in (dict(manoeuvre_psd=(0.1,)), dict(manoeuvre_psd=(0.1, -1.0)), dict(switch_rate=0.0),
                dict(initial_manoeuvre_prob=1.0), dict(accel_psd=(0.1, np.nan))):
        with pytest.raises(ValueError, match="TrackerOptions"):
            TrackerOptions(**bad)
    with pytest.raises(TypeError):
        TrackerOptions(manoeuvre_rate=1.0)


def test_a_car_seen_by_position_alone_gets_its_heading_and_speed_and_a_full_row_passes_through():
    rng = np.random.default_rng(5)
    tr = StateTracker()
    for k in range(15):
        t = 0.15 * k
        full = np.array([0.0 + 20.0 * t, 1.75, 0.0, 20.0])
        obs = Observation("s", k, t, np.array([full, [*(_car(t) + rng.normal(0, 0.1, 2)), np.nan, np.nan]]),
                          position_std=np.array([0.05, 0.1]))
        out = tr.complete(obs)
        np.testing.assert_array_equal(out.x[0], full)  # the robot's row, measured, as it came
    assert out.x[1, 3] == pytest.approx(25.0, abs=0.8)
    assert out.x[1, 2] == pytest.approx(0.05, abs=0.03)
    assert np.all(np.isfinite(out.x))


def test_an_observation_the_tracks_cannot_take_is_refused_and_leaves_them_alone():
    tr = StateTracker()
    x = np.array([[0.0, 1.75, 0.0, 20.0], [10.0, 5.25, np.nan, np.nan]])
    tr.complete(Observation("s", 0, 0.0, x))
    before = dict(tr.tracks)
    with pytest.raises(ValueError, match="robot's own heading and speed"):
        tr.complete(Observation("s", 1, 0.15, x[::-1].copy()))
    with pytest.raises(ValueError, match="not after"):
        tr.complete(Observation("s", 1, 0.0, x))
    assert tr.tracks == before
    with pytest.raises(ValueError, match="refused"):
        with tr.kept_if_refused():
            tr.complete(Observation("s", 1, 0.15, x))
            raise ValueError("refused further on")
    assert tr.tracks == before


def test_an_observation_by_position_reads_as_json_nulls_or_msgpack_nans_and_nothing_else_may_be_missing():
    x = np.array([[0.0, 1.75, 0.0, 20.0], [10.0, 5.25, np.nan, np.nan]])
    o = Observation("s", 3, 0.45, x, position_std=np.array([0.02, 0.2]))
    for fmt in ("msgpack", "json"):
        d = decode_observation(encode_observation(o, fmt))
        np.testing.assert_array_equal(d.x, x)
        np.testing.assert_array_equal(d.position_std, o.position_std)
        assert d.positions_only.tolist() == [False, True]
    text = b'{"v": 1, "kind": "observation", "scene": "s", "step": 0, "t": 0.0, "x": [[0, 1.75, 0, 20], [10, null, 0, 20]]}'
    with pytest.raises(DecodeError, match="columns"):
        decode_observation(text)
    for std in ([0.1], [-0.1, 0.1], [0.1, 50.0]):
        with pytest.raises(DecodeError, match="position_std"):
            decode_observation(encode_observation(Observation("s", 0, 0.0, x, position_std=np.array(std))))


def _merge(observe: str, steps: int = 40):
    from lucidgames.services.coordinator.core import CoordinatorCore
    from lucidgames.services.sim.episode import episode_scenario, relative_errors
    from lucidgames.services.sim.simulator import World, WorldOptions
    from tests.inprocess import solve_in_process

    sc, options = episode_scenario("merging", 3, 3, observe=observe)  # by position, the paper's filter, as episodes have it
    core = CoordinatorCore(sc.spec, sc.theta[0], "lucidgames", solve_in_process, theta_true=sc.theta, **options)
    world = World(sc, 3, WorldOptions(observe=observe, position_noise_m=0.1))
    updates = []
    for _ in range(steps):
        obs = world.observe()
        out = core.step(obs)
        assert np.all(np.isfinite(out.u)) and np.all(np.isfinite(out.prediction))
        updates.append(out.update)
        world.advance(out.u)
    return relative_errors(core.belief.mean, sc.theta[1:].ravel(), sc.spec.road.lane_width), updates


@pytest.mark.slow
def test_a_merge_seen_by_position_alone_is_estimated_about_as_well_as_one_seen_in_full():
    """The merging scenario for 6 s, the others observed by position alone with 0.1 m of noise:
    the estimator measures every step (the tracked heading and speed count as unmeasured), and
    its desired-speed and lane errors stay near the full-state run's."""
    full, _ = _merge("full")
    pos, updates = _merge("positions")
    assert sum(u == "done" for u in updates) >= 0.8 * (len(updates) - 1), updates
    # [-] the speed and lane from positions alone: within a few per cent of the road's speed
    # and a quarter of a lane of the full-state estimate (one seed; the study measures the rest)
    assert pos["speed"] <= full["speed"] + 0.1
    assert pos["lane"] <= full["lane"] + 0.25


@pytest.mark.slow
def test_a_car_missed_for_a_while_comes_back_without_a_jump_and_is_measured_again():
    """On a scene file's highway, by position alone: car "b" is not detected for 0.9 s (behind
    a truck, say) and comes back. Its belief does not jump by more than its standard deviation,
    and the step after it is back updates it."""
    import os

    from lucidgames.services.coordinator.tracking import TrackedCoordinator
    from lucidgames.services.scene.scene_file import load_scene
    from tests.inprocess import solve_in_process

    scene = load_scene(os.path.join(os.path.dirname(__file__), "..", "deploy", "scenes", "highway.toml"))
    scene = replace(scene, players=3)
    tc = TrackedCoordinator(scene, "lucidgames", solve_in_process)
    rng = np.random.default_rng(6)
    away = range(10, 16)  # 6 knots of 0.15 s unseen
    outs, before = {}, None
    for k in range(20):
        t = 0.15 * k
        rows = {"robot": [28.0 * t, 5.625, 0.0, 28.0], "a": [30.0 + 24.0 * t, 5.625, np.nan, np.nan],
                "b": [-20.0 + 31.0 * t, 9.375, np.nan, np.nan]}
        if k in away:
            rows.pop("b")
        ids = tuple(rows)
        x = np.array([rows[v] for v in ids], float)
        x[1:, :2] += rng.normal(0.0, 0.1, (len(ids) - 1, 2))
        outs[k] = tc.step(Observation("s", k, t, x, ids=ids, position_std=np.full(len(ids), 0.1)))
        if k == away[0] - 1:
            before = tc.store["b"]
        if k == away[-1] + 1:
            returned = tc.store["b"]
    mean0, cov0 = before
    mean1, _ = returned
    assert np.all(np.abs(mean1 - mean0) <= np.sqrt(np.diag(cov0)) + 1e-9), (mean0, mean1)
    back = away[-1] + 1
    assert "b" in outs[back].in_game and "b" in outs[back + 1].in_game
    assert outs[back + 1].update == "done", outs[back + 1].update


def test_the_replays_sensor_misses_rows_at_random_never_the_robots_and_gives_positions_alone():
    from lucidgames.services.tools.replay import LogWorld, Sensing
    from lucidgames.services.tools.replay_log import Recording

    n = 200
    ids = tuple(["ego"] + [f"c{i}" for i in range(n)])
    x = np.c_[np.arange(n + 1.0), np.full(n + 1, 1.75), np.zeros(n + 1), np.full(n + 1, 20.0)]
    rec = Recording("log", "ego", np.array([0.0]), (ids,), (x,), {})
    obs = LogWorld(rec, 1.2, Sensing("positions", 0.2, 0.3, seed=1)).observe()
    assert obs.ids[0] == "ego" and np.all(np.isfinite(obs.x[0]))
    assert 0.6 * n < len(obs.ids) - 1 < 0.8 * n  # about 70 % of the others kept
    assert np.all(np.isnan(obs.x[1:, 2:])) and np.all(obs.position_std == 0.2)
    again = LogWorld(rec, 1.2, Sensing("positions", 0.2, 0.3, seed=1)).observe()
    np.testing.assert_array_equal(again.x, obs.x)  # seeded
    for bad in (dict(drop=1.0), dict(observe="boxes"), dict(position_noise_m=0.1)):
        with pytest.raises(ValueError, match="replay"):
            Sensing(**bad)
