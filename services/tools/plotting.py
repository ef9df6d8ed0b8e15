"""PNG figures of an episode: road, trajectories, safety ellipses, estimates over time."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse as EllipsePatch  # noqa: E402

from lucidgames.protocol.game import PARAM_NAMES  # noqa: E402

COLOURS = ["tab:orange", "tab:blue", "tab:green", "tab:purple"]


def draw_road(ax, spec, x_lo: float, x_hi: float):
    """The road of `spec` between x_lo and x_hi [m]: its surface, edges and lane lines; returns
    the surface's outline, to clip what should not spill beyond the road."""
    xs = np.linspace(x_lo, x_hi, 400)
    low, _ = spec.road.lower(xs)
    surface = ax.fill_between(xs, low, spec.road.y_max, color="0.93", zorder=0)
    ax.plot(xs, low, "k-", lw=1.5)
    ax.plot([x_lo, x_hi], [spec.road.y_max] * 2, "k-", lw=1.5)
    w = spec.road.lane_width
    for y in np.arange(max(spec.road.y_base, 0.0) + w, spec.road.y_max - 1e-6, w):
        ax.plot([x_lo, x_hi], [y, y], color="0.6", lw=0.8, ls="--")
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(spec.road.lowest() - 1.0, spec.road.y_max + 1.0)
    return surface.get_paths()[0]


def plot_episode(ep, path: str) -> None:
    """A PNG of the episode `ep` (`services.sim.episode.Episode`) at `path`."""
    fig = episode_figure(ep)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def episode_figure(ep):
    """The episode's figure: the road with every vehicle's path, the first robust plan and its
    safety ellipses (clipped to the road), and the estimates' errors over time."""
    spec = ep.spec
    xs = np.stack([r["x"] for r in ep.truth])  # (T, M, 4)
    fig, axes = plt.subplots(2, 1, figsize=(11, 8), gridspec_kw={"height_ratios": [1.1, 1]})
    ax = axes[0]
    road = draw_road(ax, spec, xs[..., 0].min() - 5, xs[..., 0].max() + 10)
    for p in range(spec.n_players):
        ax.plot(xs[:, p, 0], xs[:, p, 1], "-", color=COLOURS[p % 4], lw=2,
                label="robot" if p == 0 else f"agent {p}")
        ax.add_patch(plt.Circle(xs[0, p, :2], spec.radii[p], color=COLOURS[p % 4], alpha=0.4))
    # safety ellipses of the first step that had them
    for o in ep.outputs:
        if o.ellipses is not None:
            e = o.ellipses
            for a in range(e.centers.shape[0]):
                for k in range(0, e.centers.shape[1], 4):
                    V = e.axes[a, k]
                    ang = np.degrees(np.arctan2(V[1, 1], V[0, 1]))
                    patch = EllipsePatch(e.centers[a, k], 2 * e.semi_axes[a, k, 1], 2 * e.semi_axes[a, k, 0],
                                         angle=ang, fill=False, color=COLOURS[(a + 1) % 4], lw=0.8, alpha=0.7,
                                         label=f"agent {a + 1}'s safety ellipses at {o.t:.2f} s (every 4th knot)"
                                         if k == 0 else None)
                    ax.add_patch(patch)
                    patch.set_clip_path(road, transform=ax.transData)  # what lies off the road is no constraint
            ax.plot(o.plan[:, 0], o.plan[:, 1], ".", color=COLOURS[0], ms=3, label="first robust plan")
            break
    ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]")
    ax.set_title(f"{ep.config.scenario}, {spec.n_players} players, method {ep.config.method}, seed {ep.config.seed} "
                 "(y stretched: axes not to scale)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax = axes[1]
    rows = [r for r in ep.rows if r["belief_mean"] is not None]
    if rows:
        t = np.array([r["t"] for r in rows])
        mean = np.array([r["belief_mean"] for r in rows])
        true = np.array(rows[0]["theta_true"])
        for i, name in enumerate(rows[0]["param_names"]):
            kind = name.split(".")[-1]
            agent = int(name.split(".")[0].replace("agent", ""))
            scale = spec.road.lane_width if kind == "lane" else abs(true[i])
            err = np.abs(mean[:, i] - true[i]) / scale
            ax.semilogy(t, np.maximum(err, 1e-6), color=COLOURS[agent % 4],
                        ls=["-", "--", ":"][PARAM_NAMES.index(kind)], label=name)
        ax.set_xlabel("t [s]"); ax.set_ylabel("relative error of the estimate")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    else:
        sp = np.array([r["robot_speed_mps"] for r in ep.rows])
        ax.plot([r["t"] for r in ep.rows], sp)
        ax.set_xlabel("t [s]"); ax.set_ylabel("robot speed [m/s]")
    fig.tight_layout()
    return fig
