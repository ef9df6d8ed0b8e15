"""Recorded traffic logs: reading the CSV and resampling it as the robot's sensors would see it.

CSV: a header, one row per vehicle per sample, columns `t` [s], `id`, `x`, `y` [m] (in the scene
file's coordinates), `heading` [rad], `speed` [m/s]; optional `length`, `width` [m] and
`desired_speed` [m/s] (ground truth, scored when present); other columns are ignored.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass

import numpy as np

REQUIRED = ("t", "id", "x", "y", "heading", "speed")
# a log whose vehicles are this far off a scene's road [lane widths], this often, is not of it
OFF_ROAD_LANES = 0.25
OFF_ROAD_SHARE = 0.01
OPTIONAL = ("length", "width", "desired_speed")


class LogError(ValueError):
    """A log that cannot be replayed; the message names the file and the row."""


@dataclass(frozen=True)
class Track:
    """One vehicle's samples: t (K,) [s] increasing, states (K, 4) [m, m, rad, m/s]."""

    id: str
    t: np.ndarray
    x: np.ndarray
    desired_speed: float | None = None  # [m/s], the log's ground truth

    def at(self, times: np.ndarray) -> np.ndarray:
        """(len(times), 4) states linearly interpolated at `times` (within the track's span);
        the heading is interpolated unwrapped."""
        h = np.unwrap(self.x[:, 2])
        cols = [np.interp(times, self.t, self.x[:, 0]), np.interp(times, self.t, self.x[:, 1]),
                np.interp(times, self.t, h), np.interp(times, self.t, self.x[:, 3])]
        return np.stack(cols, -1)


@dataclass(frozen=True)
class Log:
    name: str
    first_id: str  # the id of the first row: the robot when nothing else says
    tracks: dict[str, Track]


@dataclass(frozen=True)
class Recording:
    """A log resampled at the scene's period over the robot's span: at each time t[k] the ids of
    the vehicles the log has then (the robot first) and their states."""

    log: str
    robot: str
    t: np.ndarray  # (T,) [s]
    ids: tuple[tuple[str, ...], ...]  # (T,) of (M_k,)
    x: tuple[np.ndarray, ...]  # (T,) of (M_k, 4)
    desired_speed: dict[str, float]  # the log's ground truth, where it has one

    def state(self, k: int, vid: str) -> np.ndarray | None:
        ids = self.ids[k]
        return self.x[k][ids.index(vid)] if vid in ids else None


def record(log: Log, robot: str, dt: float) -> Recording:
    """Every vehicle of the log as the robot's sensors would see it every dt over its span."""
    if robot not in log.tracks:
        raise LogError(f"{log.name}: no vehicle {robot!r} (robot); ids: {sorted(log.tracks)[:10]}...")
    ego = log.tracks[robot]
    times = ego.t[0] + dt * np.arange(int(np.floor((ego.t[-1] - ego.t[0]) / dt + 1e-9)) + 1)
    order = [robot] + sorted(v for v in log.tracks if v != robot)
    ids, xs = [], []
    for t in times:
        here = [v for v in order if log.tracks[v].t[0] - 1e-9 <= t <= log.tracks[v].t[-1] + 1e-9]
        ids.append(tuple(here))
        xs.append(np.stack([log.tracks[v].at(np.array([t]))[0] for v in here]))
    truth = {v: tr.desired_speed for v, tr in log.tracks.items() if tr.desired_speed is not None}
    return Recording(log.name, robot, times, tuple(ids), tuple(xs), truth)


def read_log(path: str) -> Log:
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror}") from None
    if not rows:
        raise LogError(f"{path}: no rows")
    missing = [c for c in REQUIRED if c not in rows[0]]
    if missing:
        raise LogError(f"{path}: missing column(s) {missing}; a log needs {list(REQUIRED)}")
    by_id: dict[str, list] = {}
    for n, r in enumerate(rows, start=2):
        try:
            vals = [float(r[c]) for c in ("t", "x", "y", "heading", "speed")]
            ds = float(r["desired_speed"]) if r.get("desired_speed") not in (None, "") else None
        except (TypeError, ValueError):
            raise LogError(f"{path}: row {n}: not a number in {dict((c, r.get(c)) for c in REQUIRED)}") from None
        if not np.all(np.isfinite(vals)):
            raise LogError(f"{path}: row {n}: NaN or infinite value")
        by_id.setdefault(r["id"], []).append((*vals, np.nan if ds is None else ds))
    tracks = {}
    for vid, samples in by_id.items():
        a = np.array(sorted(samples, key=lambda s: s[0]))
        if np.any(np.diff(a[:, 0]) <= 0):
            raise LogError(f"{path}: vehicle {vid!r} has two samples at one time")
        ds = a[:, 5][np.isfinite(a[:, 5])]
        tracks[vid] = Track(vid, a[:, 0], a[:, 1:5], float(ds[-1]) if ds.size else None)
    return Log(os.path.splitext(os.path.basename(path))[0], rows[0]["id"], tracks)


def check_fits(log: Log, road, scene: str) -> None:
    """Raises LogError when the log's vehicles drive off the scene's road (a `protocol.game.Road`):
    a folder of on-ramp logs against a scene without the on-ramp, say."""
    x = np.concatenate([tr.x[:, 0] for tr in log.tracks.values()])
    y = np.concatenate([tr.x[:, 1] for tr in log.tracks.values()])
    off = np.maximum(road.lower(x)[0] - y, y - road.y_max)
    bad = off > OFF_ROAD_LANES * road.lane_width
    if np.mean(bad) > OFF_ROAD_SHARE:
        i = int(np.argmax(off))
        raise LogError(f"{log.name}: {100 * np.mean(bad):.0f}% of its samples lie off the road of scene {scene!r} "
                       f"(the worst {off[i]:.1f} m off, at x = {x[i]:.1f} m, y = {y[i]:.1f} m): is that the scene "
                       f"file of this log?")


def log_files(path: str) -> list[str]:
    """A CSV file, or the CSV files of a folder (one scene each), sorted."""
    if os.path.isdir(path):
        files = sorted(os.path.join(path, f) for f in os.listdir(path) if f.endswith(".csv"))
        if not files:
            raise LogError(f"{path}: no .csv files")
        return files
    return [path]
