"""How sure a comparison of two predictors is, trajectory by trajectory.

A rollout cell (scene x split) compares two horizon means over the same few test
trajectories (8 a split at the default scale). Where the two are within a few per cent,
which one wins can turn on one trajectory; a paired comparison says so. For each
trajectory both predictors rolled out, a and b are its horizon-mean Chamfer distances:
the ratio of their means over the trajectories, how many trajectories a wins, and a
percentile bootstrap interval of the ratio (trajectories drawn with replacement, the
pairs kept together).
"""

from __future__ import annotations

import math

import numpy as np

RESAMPLES = 10_000
"""Bootstrap draws. Over 20 seeds the interval's ends moved by up to 0.003 (FluidCubeShake
InD, a ratio near 1) and 0.04 (FluidPour InD, whose interval spans 0.25-1.85)."""


def paired_values(ids_a: list[str], a: list[float | None], ids_b: list[str], b: list[float | None]
                  ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The (a, b) values of the trajectories both name with a finite value, in ``ids_a``'s order."""
    if len(ids_a) != len(a) or len(ids_b) != len(b):
        raise ValueError("paired_values: each list of values needs one trajectory id per value")
    other = dict(zip(ids_b, b, strict=True))
    pairs = [
        (x, other[i])
        for i, x in zip(ids_a, a, strict=True)
        if i in other and x is not None and other[i] is not None and math.isfinite(x) and math.isfinite(other[i])
    ]
    arr = np.array(pairs, np.float64).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def paired_ratio(a: np.ndarray, b: np.ndarray, resamples: int = RESAMPLES, seed: int = 0) -> dict:
    """mean(a) / mean(b) over paired trajectories, its 95% percentile bootstrap interval
    (``low``, ``high``), the trajectories where a < b (``wins``) and their count. All
    None but the count when there is nothing to compare."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired_ratio: a {a.shape} and b {b.shape} must be paired 1-D arrays")
    n = len(a)
    if n == 0 or b.sum() <= 0:
        return {"ratio": None, "low": None, "high": None, "wins": None, "trajectories": n}
    rows = np.random.default_rng(seed).integers(0, n, (resamples, n))
    num, den = a[rows].sum(1), b[rows].sum(1)
    ratios = num[den > 0] / den[den > 0]
    low, high = np.quantile(ratios, [0.025, 0.975])
    return {
        "ratio": float(a.sum() / b.sum()),
        "low": float(low),
        "high": float(high),
        "wins": int((a < b).sum()),
        "trajectories": n,
    }


def paired_ratio_naive(a: np.ndarray, b: np.ndarray, resamples: int = RESAMPLES, seed: int = 0) -> dict:
    """``paired_ratio`` one draw at a time (the reference)."""
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, len(a), (resamples, len(a)))
    ratios = []
    for r in rows:
        den = sum(b[i] for i in r)
        if den > 0:
            ratios.append(sum(a[i] for i in r) / den)
    return {"ratio": sum(a) / sum(b), "low": float(np.quantile(ratios, 0.025)),
            "high": float(np.quantile(ratios, 0.975)), "wins": sum(x < y for x, y in zip(a, b, strict=True)),
            "trajectories": len(a)}  # fmt: skip


def compare(summary_a: dict, key_a: str, summary_b: dict, key_b: str, target: str = "truth",
            seed: int = 0) -> dict | None:  # fmt: skip
    """``paired_ratio`` of predictor ``key_a`` of one split's rollout summary (as
    ``summarise_curves`` writes it, with ``trajectory_ids``) against ``key_b`` of
    another (or the same) split's, on ``target``; None when either lacks the
    per-trajectory values (metrics written before they were)."""
    try:
        ia, va = summary_a["trajectory_ids"], summary_a[key_a][target]["per_trajectory"]
        ib, vb = summary_b["trajectory_ids"], summary_b[key_b][target]["per_trajectory"]
    except (KeyError, TypeError):
        return None
    return paired_ratio(*paired_values(ia, va, ib, vb), seed=seed)
