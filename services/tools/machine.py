"""What a benchmark ran on, so that its figures can be compared across machines and days."""

from __future__ import annotations

import os
import platform
import time
from importlib import metadata

import numpy as np


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "?"


def reference_qp_ms(repeats: int = 15) -> float:
    """Median time [ms] of one Clarabel solve of a fixed QP: the convexified SQP subproblem
    of the 3-player merging game of seed 0 at its cold start (360 variables, 780 rows). The
    solver's figures scale with it; these machines drift by tens of percent within a day."""
    from lucidgames.workers import layout, potential, qp, solver
    from lucidgames.protocol.game import GameProblem
    from lucidgames.protocol.solution import SolverOptions

    from lucidgames.services.scene.scenarios import make_scenario

    sc = make_scenario("merging", 3, 0)
    pb = GameProblem(sc.spec, sc.x0, sc.theta)
    L = layout.layout_of(pb)
    X, U = solver.initial_guess(pb)
    lin = potential.linearise(pb, L.pack(X, U), np.zeros(L.neq), np.zeros(L.nin), 1e-4, 1e3)
    b = np.concatenate([-lin.c, lin.g])
    workspace = qp.QP(L, L.H, SolverOptions())
    workspace.solve(lin.H_convex, lin.grad, lin.A_vals, b)  # set-up, not timed
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        workspace.solve(lin.H_convex, lin.grad, lin.A_vals, b)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def describe() -> dict:
    return {
        "cpu": _cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
        "clarabel": _version("clarabel"), "eclipse-zenoh": _version("eclipse-zenoh"), "numpy": _version("numpy"),
        "reference_qp_ms": round(reference_qp_ms(), 3),
    }
