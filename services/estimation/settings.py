"""The estimator's settings by name, as a scene file, `lucidgames evaluate --estimator` and
`lucidgames calibrate --candidate` give them: `alpha=0.3 gate=off process_std=0.05,0.02,0.02`."""

from __future__ import annotations

from dataclasses import replace
from typing import Mapping

import numpy as np

from lucidgames.services.estimation.estimator import EstimatorOptions
from lucidgames.services.estimation.ukf import UKFOptions

# name -> (how many numbers, what it is)
SETTINGS = {
    "alpha": (1, "the sigma points' spread, (0, 1]: lambda = alpha^2 (q + kappa) - q"),
    "alphas": (3, "the spread per parameter, desired speed, lane, aggressiveness, each in (0, 1] (default: alpha)"),
    "beta": (1, "the central point's covariance weight (2 for a Gaussian prior)"),
    "kappa": (1, "the secondary spread (0 usual)"),
    "process_std": (3, "per step: desired speed [m/s], lane [m], aggressiveness [-]"),
    "measurement_std": (4, "x [m], y [m], heading [rad], speed [m/s]"),
    "prior_std": (3, "the prior's: desired speed [m/s], lane [m], aggressiveness [-]"),
    "forgetting": (1, "per step, older information discounted by this factor in (0, 1), or off"),
    "gate": (1, "the innovation gate's chi-square quantile in (0, 1), or off"),
    "box": (1, "on: the sigma points brought inside the parameters' box, off: projected onto it"),
    "sigma_iterations": (1, "SQP iterations of each warm-started sigma-point game but the central one, or off"),
    "relinearize": (1, "at most this many relinearisations of an update about its posterior, where it is beyond the sigma points, or off"),
}

Settings = tuple[tuple[str, object], ...]


def parse_settings(text: str) -> Settings:
    """`name=value` pairs separated by spaces; a value of several numbers is comma-separated.
    Raises ValueError naming the first bad pair."""
    out = []
    for pair in text.split():
        name, eq, value = pair.partition("=")
        if not eq:
            raise ValueError(f"estimator setting {pair!r}: write name=value")
        if name not in SETTINGS:
            raise ValueError(f"unknown estimator setting {name!r}; known: {sorted(SETTINGS)}")
        if name in ("gate", "forgetting", "sigma_iterations", "relinearize") and value == "off":
            out.append((name, None))
            continue
        if name == "box":
            if value not in ("on", "off"):
                raise ValueError(f"estimator setting box: on or off, got {value!r}")
            out.append((name, value == "on"))
            continue
        try:
            nums = tuple(float(v) for v in value.split(","))
        except ValueError:
            raise ValueError(f"estimator setting {name}: {value!r} is not a number") from None
        need = SETTINGS[name][0]
        if len(nums) != need:
            raise ValueError(f"estimator setting {name}: needs {need} numbers, got {len(nums)}")
        out.append((name, nums[0] if need == 1 else nums))
    return tuple(out)


def apply_settings(opts: EstimatorOptions, settings: Mapping[str, object] | Settings) -> EstimatorOptions:
    """`opts` with `settings` changed; ValueError for an unknown name or a value out of range."""
    items = dict(settings)
    unknown = sorted(set(items) - set(SETTINGS))
    if unknown:
        raise ValueError(f"unknown estimator setting {unknown[0]!r}; known: {sorted(SETTINGS)}")
    for name in ("process_std", "measurement_std", "prior_std"):
        if name in items and not all(np.isfinite(v) and v > 0 for v in items[name]):
            raise ValueError(f"estimator setting {name}: every standard deviation must be finite and > 0")
    if "alpha" in items and not 0.0 < items["alpha"] <= 1.0:
        raise ValueError(f"estimator setting alpha: need (0, 1], got {items['alpha']}")
    if "alpha" in items and "alphas" not in items:
        items["alphas"] = None  # one alpha is one spread for every parameter
    ukf = {k: float(items.pop(k)) for k in ("alpha", "beta", "kappa") if k in items}
    changes = {k: v if v is None else tuple(float(x) for x in v) for k, v in items.items()
               if k not in ("gate", "box", "forgetting", "sigma_iterations", "relinearize")}
    if "forgetting" in items:
        changes["forgetting"] = None if items["forgetting"] is None else float(items["forgetting"])
    if "gate" in items:
        changes["nis_quantile"] = items["gate"]
    if "sigma_iterations" in items:
        n = items["sigma_iterations"]
        if n is not None and (float(n) != int(n) or n < 1):
            raise ValueError(f"estimator setting sigma_iterations: need a whole number >= 1 or off, got {n}")
        changes["sigma_iterations"] = None if n is None else int(n)
    if "relinearize" in items:
        n = items["relinearize"]
        if n is not None and (float(n) != int(n) or not 0 <= n <= 5):
            raise ValueError(f"estimator setting relinearize: need a whole number 0 to 5 or off, got {n}")
        changes["relinearizations"] = 0 if n is None else int(n)
    if "box" in items:
        if not isinstance(items["box"], bool):
            raise ValueError(f"estimator setting box: on or off, got {items['box']!r}")
        changes["sigma_box"] = items["box"]
    u = opts.ukf
    return replace(opts, ukf=UKFOptions(**{"alpha": u.alpha, "beta": u.beta, "kappa": u.kappa, **ukf}), **changes)


def describe(settings: Settings) -> str:
    """The settings as `parse_settings` reads them ("defaults" for none)."""
    def value(v):
        if v is None:
            return "off"
        if isinstance(v, bool):
            return "on" if v else "off"
        return ",".join(f"{x:g}" for x in v) if isinstance(v, tuple) else f"{v:g}"
    return " ".join(f"{k}={value(v)}" for k, v in settings) or "defaults"
