"""`lucidgames fit-mixture`: the committed SUMO logs replayed once through real workers over
Zenoh; the mixture's calls played again give what was published, and the choice reads the
calibration datasets only."""

import shutil

import numpy as np
import pytest

from lucidgames.services.estimation.hypotheses import GAME, MixtureOptions
from lucidgames.services.tools.mixture_fit import FitConfig, choose, median_ade, predictions, record_datasets
from lucidgames.services.tools.replay import score
from tests.test_replay import DATA
from tests.zenoh_helpers import free_endpoint, unique_namespace

pytestmark = pytest.mark.slow  # starts Zenoh sessions and worker processes


def _folder(tmp_path, kind: str) -> str:
    d = tmp_path / kind
    d.mkdir()
    shutil.copy(DATA / f"{kind}-000.csv", d)
    shutil.copy(DATA / f"{kind}.toml", d / "scene.toml")
    return str(d)


def test_the_calls_played_again_are_the_published_predictions_and_the_held_out_never_chooses(tmp_path):
    cal, held = _folder(tmp_path, "highway"), _folder(tmp_path, "onramp")
    cfg = FitConfig((cal,), (held,), workers=1, namespace=unique_namespace(), listen=(free_endpoint(),))
    data = record_datasets(cfg)
    for folder, (scene, recs) in data.items():
        (r,) = recs
        assert len(r.outputs) == len(r.recording.t) - 1  # every observation got its step
        again = predictions(r, scene.dt, MixtureOptions())
        for a, b in zip(again, r.outputs):
            np.testing.assert_array_equal(a.prediction, b.prediction)
        # the fit's measure is the replay's: the median over the pairs `replay.score` scores
        ade = score(r.recording, r.outputs, scene.n_knots, scene.dt, scene.spec(1).bounds)[0]
        assert median_ade(recs, scene, options=MixtureOptions()) == pytest.approx(
            float(np.median([v for row in ade for v in row])), rel=1e-12)
        # the game alone differs from the mixture where the mixture mixes
        game = predictions(r, scene.dt, alone=GAME)
        assert any(not np.array_equal(a.prediction, b.prediction) for a, b in zip(game, r.outputs))
    grid = {"learning_rate": (1.0, 100.0), "share_time_s": (5.0,), "prior_acceleration": (0.5, 0.9)}
    res = choose(cfg, data, grid)
    assert res["candidates"] == 4 and res["rank"] == min(row["rank"] for row in res["table"])
    assert res["datasets"]["onramp"]["set"] == "held out" and res["datasets"]["highway"]["set"] == "calibration"
    # other held-out traffic, the same choice
    swapped = {cal: data[cal], held: data[cal]}
    assert choose(cfg, swapped, grid)["chosen"] == res["chosen"]
    with pytest.raises(ValueError, match="both calibration and held out"):
        FitConfig((cal,), (cal,))
