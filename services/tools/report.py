"""Figures and the markdown report of a Monte Carlo study (see `services.tools.evaluation`)."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COL = {"lucidgames": "tab:orange", "robust": "tab:red", "oracle": "tab:green", "prior": "tab:blue",
       "constant-velocity": "tab:gray"}
KINDS = ("speed", "lane", "aggressiveness")


def _arr(v):
    return np.array([np.nan if x is None else x for x in v], float)


def _band(ax, t, q, colour, label, log=False):
    m, lo, hi = _arr(q["median"]), _arr(q["q1"]), _arr(q["q3"])
    ax.plot(t, m, color=colour, label=label, marker="o", ms=2)
    ax.fill_between(t, lo, hi, color=colour, alpha=0.2)
    if log:
        ax.set_yscale("log")


def write_figures(summary: dict, out: str) -> dict:
    figs = {}
    scen = summary["scenarios"]
    # parameter errors over time, every scenario, estimating method lucidgames
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for name, s in scen.items():
        m = s["methods"].get("lucidgames")
        if not m or "speed_rel_error" not in m:
            continue
        t = np.array(s["t"])
        for ax, k in zip(axes, KINDS):
            _band(ax, t, m[f"{k}_rel_error"], {"overtaking": "tab:blue", "merging": "tab:orange",
                                               "obstacle": "tab:green"}.get(name, "k"), name, log=True)
            ax.set_ylabel(f"{k} rel. error")
    axes[0].legend()
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("LUCIDGames parameter estimation error (median, quartile band)")
    fig.tight_layout()
    figs["parameter_error"] = "parameter_error.png"
    fig.savefig(os.path.join(out, figs["parameter_error"]), dpi=110)
    plt.close(fig)
    # prediction error per scenario
    for name, s in scen.items():
        fig, ax = plt.subplots(figsize=(9, 4))
        t = np.array(s["t"])
        for meth in ("lucidgames", "prior", "constant-velocity", "oracle"):
            if meth in s["methods"]:
                _band(ax, t, s["methods"][meth]["prediction_error_m"], COL[meth], meth)
        ax.set_xlabel("t [s]"); ax.set_ylabel("prediction error [m]")
        ax.set_title(f"{name}: trajectory prediction error over the 3 s horizon")
        ax.legend(); ax.grid(alpha=0.3)
        fig.tight_layout()
        figs[f"prediction_{name}"] = f"prediction_{name}.png"
        fig.savefig(os.path.join(out, figs[f"prediction_{name}"]), dpi=110)
        plt.close(fig)
    # robust planner in the obstacle scenario: robot speed with and without ellipses
    if "obstacle" in scen:
        s = scen["obstacle"]
        fig, ax = plt.subplots(figsize=(9, 4))
        t = np.array(s["t"])
        for meth in ("robust", "lucidgames", "oracle", "constant-velocity"):
            if meth in s["methods"]:
                _band(ax, t, s["methods"][meth]["robot_speed_mps"], COL[meth],
                      {"robust": "robust (ellipses)", "lucidgames": "lucidgames (no ellipses)"}.get(meth, meth))
        ax.set_xlabel("t [s]"); ax.set_ylabel("robot speed [m/s]")
        ax.set_title("obstacle: the robot's speed profile")
        ax.legend(); ax.grid(alpha=0.3)
        fig.tight_layout()
        figs["robust_obstacle_speed"] = "robust_obstacle_speed.png"
        fig.savefig(os.path.join(out, figs["robust_obstacle_speed"]), dpi=110)
        plt.close(fig)
    return figs


def _fall(q) -> float | None:
    """First over last median; None when either is 0 (say, a prior already right for most
    agents: the overtaking road's centre, the prior lane, is the middle lane's centre)."""
    m = _arr(q["median"])
    m = m[np.isfinite(m)]
    if m.size < 2 or m[-1] <= 0 or m[0] <= 0:
        return None
    return float(m[0] / m[-1])


def _ratio_after(a, b, t, t0=1.0) -> float | None:
    a, b, t = _arr(a["median"]), _arr(b["median"]), np.array(t)
    k = (t >= t0) & np.isfinite(a) & np.isfinite(b)
    if not np.any(k):
        return None
    return float(np.mean(a[k]) / np.mean(b[k]))


def _ratio_end(a, b) -> float | None:
    a, b = _arr(a["median"]), _arr(b["median"])
    k = np.flatnonzero(np.isfinite(a) & np.isfinite(b))
    return None if k.size == 0 else float(a[k[-1]] / b[k[-1]])


# the paper's claims on the parameters: each error's fall over an episode, first over last median
PAPER_FALLS = {"speed": 100, "lane": 20, "aggressiveness": 2}


def checks(summary: dict) -> list[tuple[str, str, str, bool | None]]:
    """(what, target, measured, passed) for the paper's claims."""
    out = []
    fmt = lambda v: "n/a" if v is None else f"{v:.3g}"  # noqa: E731
    for name, s in summary["scenarios"].items():
        ms = s["methods"]
        lg = ms.get("lucidgames")
        if lg and "speed_rel_error" in lg:
            for k, target in PAPER_FALLS.items():
                v = _fall(lg[f"{k}_rel_error"])
                out.append((f"{name}: {k} error falls", f">= {target}x", fmt(v), None if v is None else v >= target))
        if lg and "oracle" in ms:
            v = _ratio_after(lg["prediction_error_m"], ms["oracle"]["prediction_error_m"], s["t"])
            out.append((f"{name}: prediction error vs oracle after 1 s", "<= 1.25x", fmt(v), None if v is None else v <= 1.25))
        if lg and "prior" in ms:
            v = _ratio_end(lg["prediction_error_m"], ms["prior"]["prediction_error_m"])
            out.append((f"{name}: prediction error vs prior at the end", "<= 0.5x", fmt(v), None if v is None else v <= 0.5))
        if lg and "constant-velocity" in ms and name in ("merging", "obstacle"):
            v = _ratio_after(lg["prediction_error_m"], ms["constant-velocity"]["prediction_error_m"], s["t"])
            out.append((f"{name}: prediction error vs constant velocity after 1 s", "< 1x", fmt(v), None if v is None else v < 1.0))
        if "robust" in ms:
            c = ms["robust"]["collisions"]
            out.append((f"{name}: robust runs with a collision", "0", str(c), c == 0))
    s = summary["scenarios"].get("obstacle")
    if s and "robust" in s["methods"] and "lucidgames" in s["methods"]:
        t = np.array(s["t"])
        k = t <= 2.0
        r = np.nanmean(_arr(s["methods"]["robust"]["robot_speed_mps"]["median"])[k])
        l = np.nanmean(_arr(s["methods"]["lucidgames"]["robot_speed_mps"]["median"])[k])
        out.append(("obstacle: robust slows down under initial uncertainty (mean of the median speed, first 2 s)",
                    "< lucidgames'", f"{r:.2f} vs {l:.2f} m/s", bool(r < l)))
    return out


def oracle_timing(summary: dict, factor: float = 1.25) -> dict:
    """Per scenario: the time [s] from which the median prediction error of lucidgames stays
    within `factor` times the oracle's (None if it never does), their ratio at 1, 2, 3 s, and
    the two errors there [m] (in the paper's world the oracle's is the noise floor, so a large
    ratio can be a small gap)."""
    out = {}
    for name, s in summary["scenarios"].items():
        ms = s["methods"]
        if "lucidgames" not in ms or "oracle" not in ms:
            continue
        t = np.array(s["t"])
        a, b = _arr(ms["lucidgames"]["prediction_error_m"]["median"]), _arr(ms["oracle"]["prediction_error_m"]["median"])
        k = np.flatnonzero(np.isfinite(a) & np.isfinite(b) & (b > 0))
        ratio = a[k] / b[k]
        outside = np.flatnonzero(ratio > factor)
        if k.size == 0 or (outside.size and outside[-1] == k.size - 1):
            since = None
        else:
            since = float(t[k[outside[-1] + 1]]) if outside.size else float(t[k[0]])
        at, errors = {}, {}
        step = float(t[1] - t[0]) if t.size > 1 else 1.0
        for t0 in (1.0, 2.0, 3.0):
            # the knot nearest t0 (1.05 s for 0.15 s knots), if its prediction was scored
            j = k[np.abs(t[k] - t0) <= 0.5 * step + 1e-9] if k.size else k
            at[f"{t0:g}"] = float(a[j[0]] / b[j[0]]) if j.size else None
            errors[f"{t0:g}"] = (float(a[j[0]]), float(b[j[0]])) if j.size else None
        out[name] = {"time_to_oracle_s": since, "ratio_at": at, "errors_m_at": errors}
    return out


def _prior_text() -> str:
    from lucidgames.services.estimation.estimator import EstimatorOptions

    o = EstimatorOptions()
    return (f"The estimator's prior for every driver: desired speed {o.prior_speed:g} +- {o.prior_std[0]:g} m/s, "
            f"lane the road's centre +- {o.prior_std[1]:g} m, aggressiveness {o.prior_gamma:g} +- {o.prior_std[2]:g}; "
            "a fall is the median error at the start over the median error at the end.")


METRIC_TEXT = ("The prediction error is the mean distance, over the other vehicles and the horizon's knots, from the "
               "3 s prediction to the true positions (the paper's ground-truth trajectory), not to the noisy observed ones.")


WORLD_TEXT = {
    "paper": "the paper's world: every step one joint game at every player's true parameters, each driver "
             "applying its own first control, with dynamics noise",
    "noisy-beliefs": "the harder world: each driver solves a game of its own with noisy estimates of the others' "
                     "objectives, which the estimator's model does not know",
}


def _world_section(world: str, summary: dict) -> list[str]:
    cfg = summary["config"]
    lines = [f"## World `{world}`", "",
             f"{WORLD_TEXT.get(world, world).capitalize()}. {cfg['runs']} runs per scenario, {cfg['players']} players, "
             f"{cfg['duration_s']} s, base seed {cfg['seed']}, {cfg['workers']} local workers. Medians over runs; "
             "bands are the 1st to 3rd quartiles. Figures in "
             f"[{world}/]({world}/).", "",
             "### The paper's claims beside ours", "", "| claim | paper / target | measured | |",
             "| --- | --- | --- | --- |"]
    for what, target, got, ok in checks(summary):
        mark = "n/a" if ok is None else ("pass" if ok else "**fail**")
        lines.append(f"| {what} | {target} | {got} | {mark} |")
    fmt = lambda v: "never" if v is None else f"{v:.2f}"  # noqa: E731
    lines += ["", "### Prediction against the oracle over time", "",
              "The time from which the median prediction error of lucidgames stays within 1.25x of the oracle's "
              "(the paper: about 1 s), and the ratio of the two at 1, 2 and 3 s, with the two errors (lucidgames / "
              "oracle, in metres): the oracle's is the world's noise floor, so a large ratio can be a small gap.", "",
              "| scenario | within 1.25x from [s] | ratio at 1 s | at 2 s | at 3 s | errors at 1 s [m] | at 2 s | at 3 s |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    gap = lambda e: "n/a" if e is None else f"{e[0]:.3f} / {e[1]:.3f}"  # noqa: E731
    for name, o in oracle_timing(summary).items():
        r, e = o["ratio_at"], o["errors_m_at"]
        lines.append(f"| {name} | {fmt(o['time_to_oracle_s'])} | {fmt(r['1'])} | {fmt(r['2'])} | {fmt(r['3'])} | "
                     f"{gap(e['1'])} | {gap(e['2'])} | {gap(e['3'])} |")
    lines += ["", "### Per method", "",
              "A collision is the robot overlapping an agent; runs in which two simulated agents overlapped "
              "each other are counted apart.", "",
              "| scenario | method | runs | failed runs | runs with collision | runs with agent-agent collision | progress [m] | step mean [ms] |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, s in summary["scenarios"].items():
        for m, e in s["methods"].items():
            prog = "n/a" if e["progress_m"] is None else f"{e['progress_m']:.1f}"
            st = "n/a" if e["step_mean_ms"] is None else f"{e['step_mean_ms']:.1f}"
            lines.append(f"| {name} | {m} | {e['runs']} | {e['failed_runs']} | {e['collisions']} | "
                         f"{e.get('agent_collisions', 0)} | {prog} | {st} |")
    lines += ["", "### Figures", ""]
    for key, f in summary.get("figures", {}).items():
        lines += [f"![{key}]({world}/{f})", ""]
    return lines


def write_report(summaries: dict[str, dict], out: str) -> None:
    """One report.md in `out` for the studies of every world in `summaries` (world -> summary)."""
    lines = ["# LUCIDGames Monte Carlo study", "", f"{_prior_text()} {METRIC_TEXT}",
             "The paper's timing (16-core machine): 132 Hz (2 players), 38 Hz (3), 11.4 Hz (4); see "
             "`lucidgames bench step` for ours. What the figures say and why: [findings.md](findings.md).", ""]
    for world in sorted(summaries, key=lambda w: (w != "paper", w)):
        lines += _world_section(world, summaries[world])
    with open(os.path.join(out, "report.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n")
