"""Summary statistics and the reproduction verdict of an interval.

Summaries of tidy rows (:func:`mean_std_ci`, :func:`t_critical_95`) and the intervals of
``experiment=fidelity`` (:func:`t_interval`, :func:`slope_interval`,
:func:`bootstrap_std_difference`) with the verdict of an interval against a claimed sign
(:func:`verdict`). Importing this module needs the standard library only (``lazyq-collect``
imports it without torch); :func:`bootstrap_std_difference` imports torch when called.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

# Two-sided 95% Student-t critical values by degrees of freedom (1..30); beyond, the normal 1.96.
_T95 = [
    12.706,
    4.303,
    3.182,
    2.776,
    2.571,
    2.447,
    2.365,
    2.306,
    2.262,
    2.228,
    2.201,
    2.179,
    2.160,
    2.145,
    2.131,
    2.120,
    2.110,
    2.101,
    2.093,
    2.086,
    2.080,
    2.074,
    2.069,
    2.064,
    2.060,
    2.056,
    2.052,
    2.048,
    2.045,
    2.042,
]

#: What a claim says of a quantity: > 0, < 0 or = 0.
DIRECTIONS = ("greater", "less", "equal")
#: What an interval says of a claim (:func:`verdict`).
VERDICTS = ("yes", "no", "unresolved")


def t_critical_95(dof: int) -> float:
    """Two-sided 95% critical value of Student's t with ``dof`` degrees of freedom."""
    if dof < 1:
        return float("nan")
    return _T95[dof - 1] if dof <= len(_T95) else 1.96


def mean_std_ci(values: Sequence[float]) -> dict[str, float]:
    """Mean, sample standard deviation and the half-width of the 95% t-interval of the mean."""
    n = len(values)
    mean = sum(values) / n if n else float("nan")
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    half = t_critical_95(n - 1) * std / math.sqrt(n) if n > 1 else float("nan")
    return {"n": n, "mean": mean, "std": std, "ci95": half}


def verdict(low: float, high: float, direction: str) -> str:
    """Does a 95% interval [low, high] reproduce the paper's claim about the quantity's sign?

    ``greater``: "yes" when the whole interval is above 0, "no" when it is below, else
    "unresolved"; ``less`` the mirror image; ``equal`` (the paper says there is no difference):
    "yes" when the interval contains 0, else "no". An interval that could not be computed
    (NaN: fewer than two samples) is "unresolved".
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    if not (math.isfinite(low) and math.isfinite(high)):
        return "unresolved"
    if low > high:
        raise ValueError(f"interval [{low}, {high}] has low > high")
    if direction == "equal":
        return "yes" if low <= 0.0 <= high else "no"
    if direction == "less":
        low, high = -high, -low
    return "yes" if low > 0.0 else "no" if high < 0.0 else "unresolved"


def t_interval(values: Sequence[float]) -> tuple[float, float, float, int]:
    """(mean, low, high, n): the mean and its 95% Student-t interval."""
    stats = mean_std_ci([float(v) for v in values])
    return stats["mean"], stats["mean"] - stats["ci95"], stats["mean"] + stats["ci95"], stats["n"]


def slope_interval(x: Sequence[float], y: Sequence[float]) -> tuple[float, float, float, int]:
    """(slope, low, high, n): the least-squares slope of y on x and its 95% t-interval (n - 2 dof)."""
    n = len(x)
    if n != len(y):
        raise ValueError(f"x and y must have the same length, got {n} and {len(y)}")
    if n < 2:
        return float("nan"), float("nan"), float("nan"), n
    mx, my = sum(x) / n, sum(y) / n
    sxx = sum((a - mx) ** 2 for a in x)
    if sxx == 0:
        raise ValueError("slope_interval needs at least two different x values")
    slope = sum((a - mx) * (b - my) for a, b in zip(x, y)) / sxx
    if n < 3:
        return slope, float("nan"), float("nan"), n
    residual = sum((b - my - slope * (a - mx)) ** 2 for a, b in zip(x, y))
    half = t_critical_95(n - 2) * math.sqrt(residual / (n - 2) / sxx)
    return slope, slope - half, slope + half, n


def bootstrap_std_difference(
    first: Sequence[float], second: Sequence[float], n_bootstrap: int, seed: int
) -> tuple[float, float, float, int]:
    """(std(second) - std(first), low, high, n): a paired percentile bootstrap over runs.

    Run i gives ``first[i]`` and ``second[i]`` (e.g. one memory's smallest and largest prefix on one
    world); resampling runs keeps the pairs. The resamples are drawn by a CPU ``torch.Generator``
    seeded with ``seed``.
    """
    import torch

    a = torch.tensor([float(v) for v in first], dtype=torch.float64)
    b = torch.tensor([float(v) for v in second], dtype=torch.float64)
    n = a.numel()
    if n != b.numel():
        raise ValueError(f"first and second must have the same length, got {n} and {b.numel()}")
    if n < 2:
        return float("nan"), float("nan"), float("nan"), n
    value = float(b.std() - a.std())
    generator = torch.Generator().manual_seed(int(seed))
    index = torch.randint(0, n, (int(n_bootstrap), n), generator=generator)
    draws = b[index].std(dim=1) - a[index].std(dim=1)
    low, high = torch.quantile(draws, torch.tensor([0.025, 0.975], dtype=torch.float64)).tolist()
    return value, low, high, n


__all__ = [
    "DIRECTIONS",
    "VERDICTS",
    "bootstrap_std_difference",
    "mean_std_ci",
    "slope_interval",
    "t_critical_95",
    "t_interval",
    "verdict",
]
