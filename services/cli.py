"""The `lucidgames` command line."""

from __future__ import annotations

import argparse
import json
import sys

from .scenarios import SCENARIOS


def _players_list(text: str) -> list[int]:
    try:
        vals = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not vals or any(not 2 <= v <= 4 for v in vals):
        raise argparse.ArgumentTypeError("player counts must be between 2 and 4")
    return vals


def _print_human(d: dict):
    for k, v in d.items():
        if isinstance(v, float):
            v = f"{v:.4g}"
        elif isinstance(v, list):
            v = "[" + ", ".join(f"{x:.3g}" if isinstance(x, float) else str(x) for x in v) + "]"
        print(f"{k:>20}: {v}")


def cmd_solve(a) -> int:
    from .solve_report import solve_scenario

    rep = solve_scenario(a.scenario, a.players, a.seed)
    if a.json:
        print(json.dumps(rep))
    else:
        _print_human(rep)
    return 0 if rep["status"] == "solved" else 1


def cmd_bench(a) -> int:
    from tqdm import tqdm

    if a.what == "solve":
        from .bench_solve import bench_solve

        with tqdm(total=len(a.players) * a.games, disable=a.json, desc="bench solve") as bar:
            out = bench_solve(a.players, a.games, a.scenario, progress=bar.update)
    else:
        raise SystemExit(f"unknown benchmark {a.what!r}")
    print(json.dumps(out) if a.json else json.dumps(out, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lucidgames", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("solve", help="solve one sampled game from a cold start")
    s.add_argument("--scenario", choices=SCENARIOS, default="merging")
    s.add_argument("--players", type=int, default=3, choices=(2, 3, 4))
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_solve)

    b = sub.add_parser("bench", help="benchmarks")
    b.add_argument("what", choices=("solve",))
    b.add_argument("--players", type=_players_list, default=[2, 3, 4])
    b.add_argument("--games", type=int, default=20)
    b.add_argument("--scenario", choices=SCENARIOS, default="merging")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
