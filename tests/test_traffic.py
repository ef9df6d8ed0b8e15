"""`lucidgames traffic`'s drivers and sensor noise: what SUMO is given, and what is refused."""

import pytest

from lucidgames.services.tools.sumo_traffic import Drivers, Road, SensorNoise, scene_text


def test_one_car_following_model_carries_its_own_reaction_time_imperfection_and_speeds():
    (v,) = Drivers("Krauss", tau=1.2, sigma=0.5, speed_factor=(1.05, 0.1)).vtypes()
    assert 'carFollowModel="Krauss"' in v and 'tau="1.2"' in v and 'sigma="0.5"' in v
    assert 'speedFactor="normc(1.05,0.1,0.75' in v
    mix = Drivers().vtypes()
    assert len(mix) == 3 and any("IDM" in t for t in mix) and any("Krauss" in t for t in mix)


@pytest.mark.parametrize("kw, message", [
    (dict(car_following="Wiedemann"), "car following"),
    (dict(lane_change="LC2025"), "lane change"),
    (dict(tau=1.0), "only with one car-following model"),
    (dict(car_following="IDM", sigma=0.3), "only with Krauss"),
    (dict(car_following="IDM", tau=0.1), "tau"),
    (dict(car_following="Krauss", speed_factor=(2.0, 0.1)), "speed factor"),
    (dict(flow=1e6), "flow"),
])
def test_drivers_out_of_range_are_refused_by_name(kw, message):
    with pytest.raises(ValueError, match=message):
        Drivers(**kw)


def test_sensor_noise_is_bounded_and_zero_by_default():
    assert not SensorNoise().any and SensorNoise(0.1, 0.0, 0.0).any
    for bad in ((-0.1, 0, 0), (float("nan"), 0, 0), (3.0, 0, 0), (0, 1.0, 0), (0, 0, 5.0)):
        with pytest.raises(ValueError, match="noise"):
            SensorNoise(*bad)


def test_the_on_ramps_scene_file_keeps_the_acceleration_lane_whole_where_sumos_is():
    """SUMO's lane ends square at 1200 m: the scene's taper starts there, so no car on it lies
    off the scene's road."""
    import tomllib

    from lucidgames.services.scene.scene_file import parse_scene

    text = scene_text("onramp", Road(3, 3.5, 2500.0, (1000.0, 1200.0), "onramp"))
    lane = tomllib.loads(text)["road"]["acceleration_lane"]
    assert lane["x_end"] - lane["taper"] == 1200.0
    road = parse_scene(tomllib.loads(text)).spec(1).road
    low, _ = road.lower(1199.0)
    assert float(low) == pytest.approx(-3.5)  # the acceleration lane's whole width, below the through lanes


def test_the_off_ramp_and_lane_drop_scene_files_are_never_narrower_than_sumos_road():
    """The off-ramp's deceleration lane is an extra lane from 1000 m, whole to 1200 m, where the
    exit leaves it, and on along the exit (its cars leave the road, they do not merge back);
    the lane drop's rightmost lane is whole to 1200 m and closed from 1260 m."""
    import tomllib

    from lucidgames.services.scene.scene_file import parse_scene

    text = scene_text("offramp", Road(3, 3.5, 2500.0, (1000.0, 1200.0), "offramp"))
    off = parse_scene(tomllib.loads(text)).spec(1).road
    assert float(off.lower(900.0)[0]) == pytest.approx(0.0)
    assert float(off.lower(1000.0)[0]) == pytest.approx(-3.5) and float(off.lower(1439.0)[0]) == pytest.approx(-3.5)
    drop = parse_scene(tomllib.loads(scene_text("lanedrop", Road(3, 3.5, 2500.0, (1200.0, 1200.0), "lanedrop"))))
    road = drop.spec(1).road
    assert float(road.lower(1199.0)[0]) == pytest.approx(0.0)
    assert float(road.lower(1261.0)[0]) == pytest.approx(3.5) and float(road.lower(2400.0)[0]) == pytest.approx(3.5)


def test_a_lane_drop_needs_two_lanes():
    from lucidgames.services.tools.sumo_traffic import make_traffic

    with pytest.raises(ValueError, match="at least 2 lanes"):
        make_traffic("lanedrop", 1, "unused", lanes=1)
