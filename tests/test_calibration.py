"""Estimator settings by name, and the calibration that chooses them on seeds the study never sees."""

import json
from dataclasses import replace

import numpy as np
import pytest

from lucidgames.services.estimation.estimator import EstimatorOptions
from lucidgames.services.estimation.settings import apply_settings, describe, parse_settings
from lucidgames.services.scene.scene_file import SceneError, parse_scene
from lucidgames.services.tools.calibration import OVERCONFIDENT_SHARE, CalibrationConfig, choose, claims_met, objective


def test_settings_by_name_change_only_what_they_name():
    s = parse_settings("alpha=0.5 gate=off process_std=0.1,0.02,0.03")
    assert describe(s) == "alpha=0.5 gate=off process_std=0.1,0.02,0.03" and parse_settings(describe(s)) == s
    d = EstimatorOptions()
    o = apply_settings(d, s)
    assert d.ukf.alpha != 0.5 and o.ukf.alpha == 0.5 and o.ukf.beta == d.ukf.beta and o.ukf.kappa == d.ukf.kappa
    assert o.nis_quantile is None and o.process_std == (0.1, 0.02, 0.03)
    assert o.measurement_std == d.measurement_std and o.prior_std == d.prior_std
    assert apply_settings(d, ()) == d and describe(()) == "defaults"
    b = parse_settings("box=off")
    assert describe(b) == "box=off" and apply_settings(d, b) == replace(d, sigma_box=False) and d.sigma_box
    assert apply_settings(apply_settings(d, b), parse_settings("box=on")) == d
    a = parse_settings("alphas=1,0.3,0.5")
    assert describe(a) == "alphas=1,0.3,0.5" and d.alphas is None
    per = apply_settings(d, a)
    assert per == replace(d, alphas=(1.0, 0.3, 0.5))
    f = apply_settings(d, parse_settings("forgetting=0.9"))
    assert f == replace(d, forgetting=0.9) and d.forgetting != 0.9
    assert apply_settings(f, parse_settings("forgetting=off")) == replace(d, forgetting=None)
    assert describe(parse_settings("forgetting=off")) == "forgetting=off"
    c = apply_settings(d, parse_settings("sigma_iterations=4"))
    assert c == replace(d, sigma_iterations=4) and apply_settings(c, parse_settings("sigma_iterations=off")) == d
    r = apply_settings(d, parse_settings("relinearize=off"))
    assert r == replace(d, relinearizations=0) and apply_settings(r, parse_settings(f"relinearize={d.relinearizations}")) == d
    assert describe(parse_settings("relinearize=1")) == "relinearize=1"
    # one alpha after them is one spread for all again
    assert apply_settings(per, parse_settings("alpha=0.4")) == replace(d, ukf=replace(d.ukf, alpha=0.4))


@pytest.mark.parametrize("text, match", [
    ("alpha", "write name=value"), ("alpha=x", "not a number"), ("speed=3", "unknown estimator setting 'speed'"),
    ("prior_std=1,2", "needs 3 numbers, got 2"), ("alpha=1.5", r"alpha: need \(0, 1\]"),
    ("measurement_std=0.1,0.1,0,0.1", "finite and > 0"), ("gate=1.5", "nis_quantile"),
    ("box=1", "box: on or off"), ("alphas=1,0.3", "needs 3 numbers"), ("alphas=1,0,0.3", r"alphas: need 3 spreads in \(0, 1\]"),
    ("alphas=1,1.2,0.3", "alphas: need"), ("forgetting=1", r"forgetting: need a factor in \(0, 1\)"),
    ("sigma_iterations=0", "sigma_iterations: need a whole number"), ("sigma_iterations=2.5", "whole number"),
    ("relinearize=6", "relinearize: need a whole number 0 to 5"), ("relinearize=0.5", "relinearize: need")])
def test_a_bad_setting_is_an_error_that_names_it(text, match):
    with pytest.raises(ValueError, match=match):
        apply_settings(EstimatorOptions(), parse_settings(text))


def test_a_scene_file_sets_the_spread_and_the_gate():
    scene = parse_scene({"road": {"lanes": 3}, "estimator": {"alpha": 0.4, "kappa": 1.0, "gate": "off"}})
    assert scene.estimator.ukf.alpha == 0.4 and scene.estimator.ukf.kappa == 1.0 and scene.estimator.nis_quantile is None
    assert parse_scene({"road": {"lanes": 3}, "estimator": {"gate": 0.99}}).estimator.nis_quantile == 0.99
    with pytest.raises(SceneError, match="estimator.alpha"):
        parse_scene({"road": {"lanes": 3}, "estimator": {"alpha": 2.0}})
    per = parse_scene({"road": {"lanes": 3}, "estimator": {"alphas": [1, 0.3, 0.3], "box": "on",
                                                           "forgetting": 0.98}}).estimator
    assert per.alphas == (1.0, 0.3, 0.3) and per.sigma_box and per.forgetting == 0.98
    assert parse_scene({"road": {"lanes": 3}, "estimator": {"forgetting": "off"}}).estimator.forgetting is None
    with pytest.raises(SceneError, match="estimator.forgetting"):
        parse_scene({"road": {"lanes": 3}, "estimator": {"forgetting": 1.0}})
    assert parse_scene({"road": {"lanes": 3}, "estimator": {"sigma_iterations": 4}}).estimator.sigma_iterations == 4
    with pytest.raises(SceneError, match="estimator.sigma_iterations"):
        parse_scene({"road": {"lanes": 3}, "estimator": {"sigma_iterations": 0}})
    assert parse_scene({"road": {"lanes": 3}, "estimator": {"relinearize": 1}}).estimator.relinearizations == 1
    assert parse_scene({"road": {"lanes": 3}, "estimator": {"relinearize": "off"}}).estimator.relinearizations == 0
    with pytest.raises(SceneError, match="estimator.relinearize"):
        parse_scene({"road": {"lanes": 3}, "estimator": {"relinearize": 9}})
    for bad in ([1, 0.3], [1, 2, 0.3]):
        with pytest.raises(SceneError, match="estimator.*alphas"):
            parse_scene({"road": {"lanes": 3}, "estimator": {"alphas": bad}})
    with pytest.raises(SceneError, match="estimator.gate"):
        parse_scene({"road": {"lanes": 3}, "estimator": {"gate": "sometimes"}})


def test_calibration_keeps_its_seeds_apart_from_the_held_out_and_the_studys():
    with pytest.raises(ValueError, match="both calibration and held-out"):
        CalibrationConfig(candidates=((),), seeds=(1000, 1001), held_out=(1001,))
    with pytest.raises(ValueError, match="0-49 are the study's"):
        CalibrationConfig(candidates=((),), seeds=(3, 1000))
    with pytest.raises(ValueError, match="at least one candidate"):
        CalibrationConfig(candidates=())


def _scored(ratios, beyond=0.0, speed_fall=50.0):
    return {"scenarios": {f"s{i}": {"ratio_at": {"1": r, "2": r, "3": None}, "beyond_3_std": beyond,
                                    "fall": {"speed": speed_fall, "lane": None, "aggressiveness": 1.5}}
                          for i, r in enumerate(ratios)}, "objective": objective(
        {f"s{i}": {"ratio_at": {"1": r, "2": r, "3": None}} for i, r in enumerate(ratios)})}


def test_the_choice_is_the_lowest_mean_log_ratio_that_is_not_overconfident():
    base, better, best_but_overconfident = _scored([8.0, 4.0]), _scored([2.0, 1.5]), _scored([1.1, 1.0], 0.2)
    assert np.isclose(better["objective"], np.mean(np.log([2.0, 2.0, 1.5, 1.5])))
    assert 0.2 > OVERCONFIDENT_SHARE and choose([base, better, best_but_overconfident]) == 1
    assert choose([base, best_but_overconfident]) == 0


def test_a_setting_that_meets_more_of_the_papers_claims_is_chosen_over_a_better_prediction():
    predicts, claims = _scored([2.0, 1.5]), _scored([3.0, 2.0], speed_fall=120.0)
    assert claims_met(claims["scenarios"]) == 2 and claims_met(predicts["scenarios"]) == 0
    assert choose([predicts, claims]) == 1
    # ...but not when it is overconfident
    assert choose([predicts, _scored([3.0, 2.0], 0.2, speed_fall=120.0)]) == 0


@pytest.mark.slow
def test_calibrate_runs_candidates_on_its_seeds_and_the_choice_on_held_out_ones(tmp_path):
    """Real workers, two 4.5 s merges per setting: the tables say what was run where."""
    from lucidgames.services.tools.calibration import run_calibration, write_calibration
    from tests.zenoh_helpers import free_endpoint, unique_namespace

    cfg = CalibrationConfig(candidates=(parse_settings("alpha=1"), parse_settings("alpha=0.3")), seeds=(1000,),
                            held_out=(2000,), scenarios=("merging",), players=2, duration_s=4.5,
                            namespace=unique_namespace(), listen=(free_endpoint(),))
    seen = []
    result = run_calibration(cfg, progress=lambda *a: seen.append(a))
    path = write_calibration(result, str(tmp_path))
    assert [r["settings"] for r in result["calibration"]] == ["alpha=1", "alpha=0.3"]
    assert result["chosen"] in ("alpha=1", "alpha=0.3")
    assert {r["settings"] for r in result["held_out"]} == {"alpha=1", result["chosen"]}
    assert {a[1] for a in seen if a[1] != 2000} == {1000} and sum(a[1] == 2000 for a in seen) >= 2
    for r in result["calibration"]:
        x = r["scenarios"]["merging"]
        assert x["ratio_at"]["1"] is not None and x["ratio_at"]["1"] > 0 and np.isfinite(r["objective"])
    text = open(path).read()
    assert "Chosen: `" in text and "alpha=0.3" in text
    assert json.load(open(tmp_path / "calibration.json"))["chosen"] == result["chosen"]


def test_calibration_by_position_alone_runs_its_episodes_so_and_a_built_in_scenario_gets_the_papers_filter():
    from lucidgames.services.estimation.estimator import PAPER_FILTER
    from lucidgames.services.sim.episode import POSITION_RECOVERY_KNOTS, episode_scenario
    from lucidgames.services.tools.calibration import episode_config

    cfg = CalibrationConfig(candidates=((),), observe="positions", position_noise_m=0.1)
    for settings, method in ((parse_settings("alpha=0.5"), "lucidgames"), (None, "oracle")):
        ec = episode_config(cfg, "merging", 1003, settings)
        assert (ec.observe, ec.position_noise_m, ec.method, ec.seed) == ("positions", 0.1, method, 1003)
    assert episode_config(CalibrationConfig(candidates=((),)), "merging", 1003, ()).observe == "full"
    assert episode_scenario("merging", 3, 0, observe="positions")[1] == {"estimator": PAPER_FILTER}
    assert episode_scenario("merging", 3, 0)[1] == {} and PAPER_FILTER != EstimatorOptions()
    # ...and games in which a tracked car may start a little past a road edge; the full state's are exact
    by_position, full = episode_scenario("merging", 3, 0, observe="positions")[0], episode_scenario("merging", 3, 0)[0]
    assert by_position.spec.recovery_knots == POSITION_RECOVERY_KNOTS > 0 and full.spec.recovery_knots == 0
    assert np.array_equal(by_position.x0, full.x0) and np.array_equal(by_position.theta, full.theta)
    # the settings still go over it, as over any default
    assert apply_settings(PAPER_FILTER, parse_settings("alpha=0.3")).ukf.alpha == 0.3
