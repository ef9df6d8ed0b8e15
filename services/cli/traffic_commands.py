"""What the recorded-traffic commands do (`replay`, `traffic`, `fit-mixture`), given their
parsed arguments."""

from __future__ import annotations

import json
import sys

from .commands import _pipeline


def cmd_replay(a) -> int:
    from tqdm import tqdm

    from lucidgames.services.tools.replay import ReplayConfig, Sensing, run_replay, write_replay_report

    try:
        sensing = Sensing(a.observe, a.position_noise, a.drop)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    cfg = ReplayConfig(tuple(a.logs), a.scene_file, a.robot, a.method, a.workers, a.namespace,
                       listen=tuple(a.listen) or ("tcp/127.0.0.1:7451",), connect=tuple(a.connect), config_file=a.config,
                       prediction=a.prediction, game_prediction=a.game_prediction,
                       pipeline=_pipeline(a.pipeline, False), sensing=sensing)
    with tqdm(desc="replay", unit="log", disable=a.json) as bar:
        summary, scores = run_replay(cfg, progress=lambda name: (bar.set_postfix_str(name), bar.update(1)))
    if a.out:
        from lucidgames.services.scene.scene_file import load_scene

        write_replay_report(summary, scores, a.out, load_scene(a.scene_file).spec(1))
    if a.json:
        print(json.dumps(summary))
    else:
        out = {k: v for k, v in summary.items() if k != "ade_by_time"}
        print(json.dumps(out, indent=2))
    return 0


def cmd_traffic(a) -> int:
    from lucidgames.services.tools.sumo_traffic import Drivers, SensorNoise, make_traffic

    try:
        drivers = Drivers(a.car_following, a.tau, a.sigma, a.speed_factor, a.lane_change, a.flow)
        noise = SensorNoise(*a.noise) if a.noise else SensorNoise()
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    paths = make_traffic(a.kind, a.scenes, a.out, a.seed, lanes=a.lanes, lane_width=a.lane_width, drivers=drivers,
                         noise=noise)
    print(json.dumps({"logs": len(paths), "out": a.out, "scene_file": f"{a.out}/scene.toml"}))
    return 0 if paths else 1


def cmd_fit_mixture(a) -> int:
    from tqdm import tqdm

    from lucidgames.services.tools.mixture_fit import FitConfig, choose, record_datasets, write_fit

    try:
        cfg = FitConfig(tuple(a.calibration), tuple(a.held_out), a.workers, a.namespace,
                        listen=tuple(a.listen) or ("tcp/127.0.0.1:7452",), connect=tuple(a.connect),
                        config_file=a.config)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    with tqdm(desc="fit-mixture", unit="log") as bar:
        data = record_datasets(cfg, progress=lambda name: (bar.set_postfix_str(name), bar.update(1)))
    result = choose(cfg, data)
    write_fit(result, a.out)
    print(json.dumps({k: result[k] for k in ("chosen", "rank", "datasets")}, indent=1))
    return 0
