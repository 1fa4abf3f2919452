"""Metrics over groups of runs: n_s repeatability (paper Fig. S17), n_s separation (Fig. 4, S18), and
the statistics of a whole suite (median and 90th percentile of the headline metrics per method)."""
from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from em3d_core.metrics import as_float


def repeatability(objects_per_run: list[list[dict[str, Any]]]) -> dict[str, float]:
    """Spread of each scored object's n_s over the runs (poses, distances) of a group.

    Parameters
    ----------
    objects_per_run : for each run, the ``objects`` rows of its metrics (``name``, ``n_s``, ``ior``,
        ``score``).

    Returns
    -------
    dict with ``n_s_spread`` (the largest max - min over objects; NaN when any run gave no n_s for
    an object), ``n_s_std`` (largest standard deviation), ``n_s_mean`` (of the first object) and
    ``n_s_error_max`` (largest |n_s - ior| over all runs), plus ``n_runs``.
    """
    by_name: dict[str, list[float]] = {}
    ior: dict[str, float] = {}
    for rows in objects_per_run:
        for o in rows:
            if o.get("score", True):
                by_name.setdefault(o["name"], []).append(as_float(o.get("n_s")))
                ior[o["name"]] = as_float(o.get("ior"))
    if not by_name:
        return {"n_s_spread": float("nan"), "n_s_std": float("nan"), "n_s_mean": float("nan"),
                "n_s_error_max": float("nan"), "n_runs": len(objects_per_run)}
    spreads, stds, errs = [], [], []
    for name, vals in by_name.items():
        v = np.asarray(vals)
        spreads.append(float(v.max() - v.min()) if np.all(np.isfinite(v)) else float("nan"))
        stds.append(float(v.std()) if np.all(np.isfinite(v)) else float("nan"))
        errs.append(float(np.max(np.abs(v - ior[name]))) if np.all(np.isfinite(v)) else float("nan"))
    first = np.asarray(next(iter(by_name.values())))
    return {"n_s_spread": _nanmax(spreads), "n_s_std": _nanmax(stds),
            "n_s_mean": float(first.mean()), "n_s_error_max": _nanmax(errs), "n_runs": len(objects_per_run)}


def distinct(objects_per_run: list[list[dict[str, Any]]]) -> dict[str, Any]:
    """How well n_s tells the materials of a group apart.

    Returns
    -------
    dict with ``n_s_by_material`` (mean n_s per material), ``separation_min`` (smallest |difference|
    of mean n_s between two materials), ``order_correct`` (1.0 when sorting the materials by n_s
    gives the order of their true indices with no two equal, else 0.0), ``material_accuracy`` (share of objects whose
    material guess is right) and ``n_s_error_max``.
    """
    vals: dict[str, list[float]] = {}
    ior: dict[str, float] = {}
    verdicts = []
    for rows in objects_per_run:
        for o in rows:
            if not o.get("score", True):
                continue
            vals.setdefault(str(o.get("material")), []).append(as_float(o.get("n_s")))
            ior[str(o.get("material"))] = as_float(o.get("ior"))
            if o.get("material_verdict") not in (None, "n/a"):
                verdicts.append(o["material_verdict"] == "correct")
    means = {m: float(np.mean(v)) for m, v in vals.items()}
    finite = all(np.isfinite(x) for x in means.values())
    pairs = list(itertools.combinations(means, 2))
    sep = min((abs(means[a] - means[b]) for a, b in pairs), default=float("nan")) if finite else float("nan")
    # ties are no order: equal n_s (e.g. two segments stuck at a search bound) cannot rank materials
    order = (float(sep > 0 and sorted(means, key=means.get) == sorted(ior, key=ior.get))
             if finite and len(means) > 1 else 0.0)
    errs = [abs(means[m] - ior[m]) for m in means]
    return {"n_s_by_material": means, "separation_min": float(sep), "order_correct": order,
            "material_accuracy": float(np.mean(verdicts)) if verdicts else float("nan"),
            "n_s_error_max": _nanmax(errs)}



#: the headline metrics of every table and of the suite statistics: the paper's Delta z / z, the relief
#: error and the median normal error (all errors: smaller is better)
HEADLINE_METRICS = ("depth.normalized_error", "shape.relief_error_mm", "shape.normal_error_median_deg")
#: the suite statistics' percentiles, named as in the gates (``median.METRIC``, ``p90.METRIC``)
SUITE_PERCENTILES = {"median": 50.0, "p90": 90.0}


def suite_statistics(flat_per_run: list[dict[str, dict[str, float]]],
                     metrics: tuple[str, ...] = HEADLINE_METRICS) -> dict[str, dict[str, float]]:
    """Median and 90th percentile of each metric over a suite's runs, per method.

    Parameters
    ----------
    flat_per_run : for each run, ``{method: flat metrics}``.
    metrics : error metrics (smaller is better). A run where one is NaN (no depth, no normals) counts as
        an infinite error: a method that gives nothing on a run is not let off by a NaN-ignoring median.
        The percentiles are observed values (numpy's ``inverted_cdf``), so an infinity never becomes a NaN.

    Returns
    -------
    ``{method: {"median.METRIC": x, "p90.METRIC": x, ..., "share_beats_flat": share of runs whose
    shape.beats_flat is 1, "n_runs": n}}`` for every method of any run.
    """
    methods = sorted({m for run in flat_per_run for m in run})
    out: dict[str, dict[str, float]] = {}
    for m in methods:
        rows = [run[m] for run in flat_per_run if m in run]
        stats: dict[str, float] = {"n_runs": float(len(rows))}
        for metric in metrics:
            v = np.array([as_float(r.get(metric)) for r in rows])
            v = np.where(np.isfinite(v), v, np.inf)
            for name, q in SUITE_PERCENTILES.items():
                stats[f"{name}.{metric}"] = float(np.percentile(v, q, method="inverted_cdf")) if v.size else float("nan")
        flags = [as_float(r.get("shape.beats_flat")) for r in rows]
        flags = [f for f in flags if np.isfinite(f)]
        stats["share_beats_flat"] = float(np.mean(flags)) if flags else float("nan")
        out[m] = stats
    return out


def _nanmax(v: list[float]) -> float:
    a = np.asarray(v, dtype=float)
    return float(np.max(a)) if a.size and np.all(np.isfinite(a)) else float("nan")
