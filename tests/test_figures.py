"""Figures a user can read: the road drawn, vehicles labelled, the ellipses clipped to the road
and named in a legend that covers no data, the axes said not to be to scale."""

import pathlib

import numpy as np
import pytest
from matplotlib.patches import Ellipse

from lucidgames.services.scene.scene_file import load_scene
from lucidgames.services.tools.replay import SceneScore, trajectory_figure
from lucidgames.services.tools.replay_log import read_log, record
from tests.zenoh_helpers import free_endpoint, unique_namespace

DATA = pathlib.Path(__file__).resolve().parent / "data" / "sumo"


def _legend_beside_the_data(fig, ax) -> bool:
    fig.canvas.draw()
    return ax.get_legend().get_window_extent().x0 >= ax.get_window_extent().x1


def _road_edge_drawn(ax, y: float) -> bool:
    return any(np.allclose(line.get_ydata(), y) and len(line.get_ydata()) >= 2 for line in ax.get_lines())


def test_the_replay_figure_draws_the_scenes_road_and_names_every_vehicle():
    import matplotlib.pyplot as plt

    scene = load_scene(str(DATA / "onramp.toml"))
    rec = record(read_log(str(DATA / "onramp-000.csv")), read_log(str(DATA / "onramp-000.csv")).first_id, scene.dt)
    ids = rec.ids[0]
    X = np.repeat(rec.x[0][:, None, :], scene.n_knots, axis=1)  # (M, N, 4): everyone held still
    score = SceneScore(rec, [], [], [], 0, 0, len(ids), [], [(0, ids, X)])
    spec = scene.spec(1)
    fig = trajectory_figure(score, spec)
    ax = fig.axes[0]
    assert _road_edge_drawn(ax, spec.road.y_max)
    texts = {t.get_text() for t in ax.texts}
    assert f"{rec.robot} (robot)" in texts and all(v in texts for v in ids[1:])
    assert "not to scale" in ax.get_title()
    assert _legend_beside_the_data(fig, ax)
    plt.close(fig)


@pytest.mark.slow  # a real episode: Zenoh sessions and a worker process
def test_the_episode_figure_clips_the_ellipses_to_the_road_and_names_them():
    import matplotlib.pyplot as plt

    from lucidgames.services.sim.episode import EpisodeConfig, run_episode
    from lucidgames.services.tools.plotting import episode_figure

    ep = run_episode(EpisodeConfig(scenario="merging", players=2, method="robust", seed=1, duration_s=0.6, workers=1,
                                   namespace=unique_namespace(), listen=(free_endpoint(),)))
    fig = episode_figure(ep)
    ax = fig.axes[0]
    ellipses = [p for p in ax.patches if type(p) is Ellipse]  # a Circle is an Ellipse too
    assert ellipses and all(p.get_clip_path() is not None for p in ellipses)
    labels = ax.get_legend_handles_labels()[1]
    assert any("safety ellipses" in lab for lab in labels) and "robot" in labels
    assert _road_edge_drawn(ax, ep.spec.road.y_max) and "not to scale" in ax.get_title()
    assert _legend_beside_the_data(fig, ax)
    plt.close(fig)
