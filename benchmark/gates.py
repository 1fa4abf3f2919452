"""Accuracy gates: per-scene (and per-group) thresholds from ``benchmark/gates.toml``.

The file is versioned with the code. Each table ``[SUITE.runs.RUN.METHOD]`` (or
``[SUITE.groups.GROUP.METHOD]``, or ``[SUITE.suite."all".METHOD]`` for the suite's statistics such as
``median.shape.relief_error_mm``) maps a metric of the flat summary (``depth.normalized_error``,
``azimuth.accuracy``, ``objects.sphere.n_s_error``, a group's ``n_s_spread``...) to ``{max = X}`` or
``{min = X}``. Thresholds are set from measurement with a margin. A failing gate is a regression to
report; a change may move individual gates only where the suite as a whole improves
(:func:`suite_rule`), and every moved gate is listed with its reason in the file's header. A gate whose
metric is missing or NaN fails.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from em3d_core.errors import InputError
from em3d_core.io import read_toml
from em3d_core.metrics import as_float

from benchmark.suites import Suite

GATES_FILE = Path(__file__).with_name("gates.toml")
#: the tables of a suite's gates: per run, per group, and over the whole suite (``suite."all"``: the
#: median and 90th percentile of the headline metrics, :func:`benchmark.groups.suite_statistics`)
GATE_KINDS = ("runs", "groups", "suite")


@dataclass(frozen=True)
class Gate:
    """One threshold: ``where`` is ``runs/RUN``, ``groups/GROUP`` or ``suite/all``."""

    suite: str
    where: str
    method: str
    metric: str
    bound: str            # "max" or "min"
    threshold: float

    @property
    def name(self) -> str:
        return f"{self.suite}:{self.where}:{self.method}:{self.metric} {'<=' if self.bound == 'max' else '>='} {self.threshold:g}"


@dataclass(frozen=True)
class Verdict:
    gate: Gate
    value: float | None
    passed: bool

    def to_dict(self) -> dict[str, Any]:
        g = self.gate
        return {"gate": g.name, "where": g.where, "method": g.method, "metric": g.metric, "bound": g.bound,
                "threshold": g.threshold, "value": self.value, "passed": self.passed}


def load_gates(suite: str, *, path: Path = GATES_FILE) -> list[Gate]:
    """The gates of ``suite`` (none when the file has no table for it).

    Raises
    ------
    InputError : a missing or unreadable file, bad TOML, a gate that is not ``{max = X}`` / ``{min = X}``.
    """
    data = read_toml(path, what="gates file")
    gates = []
    for kind in GATE_KINDS:
        for where, methods in data.get(suite, {}).get(kind, {}).items():
            for method, metrics in methods.items():
                for metric, spec in metrics.items():
                    if not (isinstance(spec, dict) and len(spec) == 1 and next(iter(spec)) in ("max", "min")):
                        raise InputError("each gate is {max = X} or {min = X}", path=path,
                                         field=f"{suite}.{kind}.{where}.{method}.{metric}")
                    bound, thr = next(iter(spec.items()))
                    gates.append(Gate(suite, f"{kind}/{where}", method, metric, bound, float(thr)))
    return gates


def suite_gates(suite: Suite, path: Path = GATES_FILE) -> list[Gate]:
    """The gates of ``suite`` and of the suites it includes (their runs are its runs)."""
    return [g for name in (suite.name,) + suite.includes for g in load_gates(name, path=path)]


def check_gates(suite: Suite, gates: list[Gate], path: Path) -> None:
    """Refuse gates that cannot fail: none for ``suite``, or none naming one of its runs or groups.

    A gate naming a run the suite lacks fails on its own (its metric is missing); this check catches
    the file that gates nothing at all, which would otherwise report "0/0 passed" and exit 0.

    Raises
    ------
    InputError : naming ``path``.
    """
    if not gates:
        raise InputError(f"holds no gate of suite {suite.name!r}"
                         + (f" or of {', '.join(map(repr, suite.includes))}" if suite.includes else ""), path=path)
    wheres = {f"runs/{r.name}" for r in suite.runs} | {f"groups/{g.name}" for g in suite.groups} | {"suite/all"}
    if not any(g.where in wheres for g in gates):
        raise InputError(f"none of its {len(gates)} gates names a run or group of suite {suite.name!r} "
                         f"(e.g. {gates[0].where}; see em3d bench --list --suite {suite.name})", path=path)


def ungated_patterns(suite: Suite, path: Path = GATES_FILE) -> tuple[str, ...]:
    """The runs of ``suite`` (and of the suites it includes) that the gates file lists as ungated:
    ``[SUITE] ungated = ["RUN", "PATTERN-*", ...]`` (shell patterns, like a group's runs)."""
    data = read_toml(path, what="gates file")
    out: list[str] = []
    for name in (suite.name,) + suite.includes:
        listed = data.get(name, {}).get("ungated", [])
        if not (isinstance(listed, list) and all(isinstance(x, str) for x in listed)):
            raise InputError("must be an array of run names or patterns", path=path, field=f"{name}.ungated")
        out += listed
    return tuple(out)


def unmatched_runs(suite: Suite, gates: list[Gate], ungated: tuple[str, ...] = ()) -> list[str]:
    """The runs of ``suite`` that no gate checks and ``ungated`` does not list.

    A run is checked by a gate of its own (``runs/RUN``) or by a gate over the statistics of a suite
    whose runs it is (``suite/all`` of ``suite`` itself covers every run; that of an included suite
    covers only that suite's runs, whose numbers it was set on).
    """
    import fnmatch

    own = {g.where[len("runs/"):] for g in gates if g.where.startswith("runs/")}
    whole = any(g.where == "suite/all" and g.suite == suite.name for g in gates)
    covered_by_included = set()
    for name in suite.includes:
        if any(g.where == "suite/all" and g.suite == name for g in gates):
            from benchmark.suites import load_suite
            covered_by_included |= {r.name for r in load_suite(name).runs}
    return [r.name for r in suite.runs
            if not whole and r.name not in own and r.name not in covered_by_included
            and not any(fnmatch.fnmatchcase(r.name, pat) for pat in ungated)]


def check_coverage(suite: Suite, gates: list[Gate], path: Path) -> tuple[str, ...]:
    """Refuse a gated suite with a run that no gate checks and the file does not list as ungated (a
    run added to a suite would otherwise pass unchecked); return the ungated patterns.

    Raises
    ------
    InputError : naming ``path``, the runs, and the line that lists them as ungated.
    """
    ungated = ungated_patterns(suite, path)
    if not gates:
        return ungated
    missing = unmatched_runs(suite, gates, ungated)
    if missing:
        shown = ", ".join(missing[:4]) + (f" and {len(missing) - 4} more" if len(missing) > 4 else "")
        raise InputError(f"{len(missing)} run(s) of suite {suite.name!r} have no gate: {shown}; gate them, or list "
                         f"them under [{suite.name}] as ungated = [\"RUN\", \"PATTERN-*\"]", path=path,
                         field=f"{suite.name}.ungated")
    return ungated


def evaluate(gates: list[Gate], values: dict[str, dict[str, dict[str, float]]]) -> list[Verdict]:
    """Check every gate against ``values[where][method][metric]`` (the flat summary)."""
    out = []
    for g in gates:
        v = values.get(g.where, {}).get(g.method, {}).get(g.metric)
        ok = v is not None and isinstance(v, (int, float)) and math.isfinite(v) and (
            v <= g.threshold if g.bound == "max" else v >= g.threshold)
        out.append(Verdict(g, None if v is None else float(v), bool(ok)))
    return out


#: what the measured gates watch, per method: metric -> (bound, relative margin, absolute margin).
#: A max-gate is set to max(value * (1 + rel), value + abs); a min-gate to value - max(abs, rel * value)
#: (never below 0). The improved method's azimuth is gated by :func:`azimuth_gate` instead.
GATED_METRICS: dict[str, dict[str, tuple[str, float, float]]] = {
    "em3d_improved": {"depth.normalized_error": ("max", 0.5, 0.0005), "depth.completeness": ("min", 0.0, 0.05),
                      "normals.mean_deg": ("max", 0.25, 1.0), "shape.relief_error_mm": ("max", 0.5, 0.1),
                      "shape.normal_error_median_deg": ("max", 0.25, 1.0),
                      "n_s_error": ("max", 0.5, 0.01), "n_s_wrong": ("max", 0.0, 0.0)},
    "em3d_paper": {"depth.normalized_error": ("max", 0.5, 0.0005), "depth.completeness": ("min", 0.0, 0.05),
                   "normals.mean_deg": ("max", 0.25, 1.0), "shape.relief_error_mm": ("max", 0.5, 0.1),
                   "shape.normal_error_median_deg": ("max", 0.25, 1.0)},
    "dh_completed": {"depth.normalized_error": ("max", 0.5, 0.0005)},
}
GATED_METRICS["em3d_paper_text"] = GATED_METRICS["em3d_paper"]
GATED_GROUP_METRICS: dict[str, tuple[str, float, float]] = {
    "n_s_spread": ("max", 0.5, 0.005), "separation_min": ("min", 0.5, 0.0), "order_correct": ("min", 0.0, 0.0),
}
#: the suite statistics gated per method (``median.M`` and ``p90.M`` of the headline metrics, each a
#: max-gate with this relative margin and absolute floor per metric)
GATED_SUITE_METRICS: dict[str, tuple[float, float]] = {
    "depth.normalized_error": (0.25, 0.0005), "shape.relief_error_mm": (0.25, 0.1),
    "shape.normal_error_median_deg": (0.15, 1.0),
}
GATED_SUITE_METHODS = ("em3d_paper", "em3d_paper_text", "em3d_improved")
#: an azimuth the method claims resolved must be right on at least this share of its pixels
AZIMUTH_CLAIM_MIN_ACCURACY = 0.9


def azimuth_gate(flat: dict[str, float]) -> tuple[str, str, float]:
    """The azimuth gate of one run of a method that claims azimuths: ``shape.azimuth_accuracy_claimed
    >= 0.9`` where it claims the azimuth resolved on some pixels, else ``shape.azimuth_claimed <= 0``
    (the run is marked "azimuth not resolved": a claim appearing there fails until it is measured and
    gated). Returns (metric, bound, threshold)."""
    if as_float(flat.get("shape.azimuth_claimed")) > 0:
        return "shape.azimuth_accuracy_claimed", "min", AZIMUTH_CLAIM_MIN_ACCURACY
    return "shape.azimuth_claimed", "max", 0.0


def _margin(value: float, bound: str, rel: float, absolute: float) -> float:
    if bound == "max":
        return max(value * (1 + rel), value + absolute)
    return max(0.0, value - max(absolute, rel * abs(value)))


def propose_gates(summary: dict[str, Any]) -> str:
    """TOML gates for ``summary``'s suite from its measured values, with the margins of
    :data:`GATED_METRICS` (``n_s_error`` and ``n_s_wrong`` stand for every scored object's
    ``objects.NAME.n_s_error`` / ``.n_s_wrong``).

    Used once to set the gates of a suite from a measurement; review the result before committing it,
    and never raise a threshold afterwards to make a regression pass.
    """
    suite = summary["suite"]
    lines = []
    for run in summary["runs"]:
        for method, spec in GATED_METRICS.items():
            flat = run.get("methods", {}).get(method, {}).get("flat", {})
            if not flat:
                continue
            rows = []
            for metric, (bound, rel, ab) in spec.items():
                keys = ([k for k in flat if k.startswith("objects.") and k.endswith("." + metric)]
                        if metric.startswith("n_s_") else [metric])
                for k in keys:
                    v = flat.get(k)
                    if isinstance(v, (int, float)) and math.isfinite(v):
                        rows.append(f'"{k}" = {{ {bound} = {_margin(float(v), bound, rel, ab):.4g} }}')
            if method == "em3d_improved" and "shape.azimuth_claimed" in flat:
                metric, bound, thr = azimuth_gate(flat)
                rows.append(f'"{metric}" = {{ {bound} = {thr:g} }}')
            if rows:
                lines += [f'[{suite}.runs."{run["name"]}".{method}]'] + rows + [""]
    for name, group in summary.get("groups", {}).items():
        for method in ("em3d_paper", "em3d_improved"):
            vals = group["methods"].get(method, {})
            rows = []
            for metric, (bound, rel, ab) in GATED_GROUP_METRICS.items():
                v = vals.get(metric)
                if isinstance(v, (int, float)) and math.isfinite(v) and not (metric == "order_correct" and v < 1):
                    rows.append(f'"{metric}" = {{ {bound} = {_margin(float(v), bound, rel, ab):.4g} }}')
            if rows:
                lines += [f'[{suite}.groups."{name}".{method}]'] + rows + [""]
    for method in GATED_SUITE_METHODS:
        stats = summary.get("statistics", {}).get(method, {})
        rows = []
        for metric, (rel, ab) in GATED_SUITE_METRICS.items():
            for q in ("median", "p90"):
                v = stats.get(f"{q}.{metric}")
                if isinstance(v, (int, float)) and math.isfinite(v):
                    rows.append(f'"{q}.{metric}" = {{ max = {_margin(float(v), "max", rel, ab):.4g} }}')
        if rows:
            lines += [f'[{suite}.suite."all".{method}]'] + rows + [""]
    return "\n".join(lines)


#: the suite rule's tolerance: a statistic within this share of its old value counts as unchanged, not
#: worse (the 90th percentile of a 10-40 run suite is one run's value, which another noise draw of the
#: same scene moves by far more; `em3d bench --suite seeds`)
SUITE_RULE_TOLERANCE = 0.01


def suite_rule(old: dict[str, dict[str, float]], new: dict[str, dict[str, float]], *,
               methods: tuple[str, ...] = GATED_SUITE_METHODS,
               tolerance: float = SUITE_RULE_TOLERANCE) -> tuple[bool, list[str]]:
    """The rule under which a change may move individual gates: over the suite, the median and the 90th
    percentile of every headline metric (:data:`benchmark.groups.HEADLINE_METRICS`) are no worse for
    each of ``methods`` (within ``tolerance`` of the old value), and at least one is better by more.

    Parameters
    ----------
    old, new : the ``statistics`` of two summaries of the same suite (before and after the change).

    Returns
    -------
    (allowed, lines): the verdict and one line per compared statistic (``method stat: old -> new``).
    """
    from benchmark.groups import HEADLINE_METRICS, SUITE_PERCENTILES

    lines, worse, better = [], False, False
    for m in methods:
        for metric in HEADLINE_METRICS:
            for q in SUITE_PERCENTILES:
                key = f"{q}.{metric}"
                a, b = as_float(old.get(m, {}).get(key)), as_float(new.get(m, {}).get(key))
                slack = tolerance * abs(a) if math.isfinite(a) else 0.0
                verdict = "better" if b < a - slack else ("same" if b <= a + slack else "WORSE")
                if not (b <= a + slack):        # (NaN: not comparable, counts as worse)
                    worse = True
                better |= b < a - slack
                lines.append(f"{m} {key}: {a:.4g} -> {b:.4g} ({verdict})")
    return (better and not worse), lines


def tighten_gates(old: dict[str, Any], proposed: dict[str, Any]) -> dict[str, Any]:
    """Merge a new measurement's proposed gates into the versioned ones, only ever tightening.

    Both arguments are parsed gate files (``{SUITE: {"runs"|"groups": {WHERE: {METHOD: {METRIC:
    {"max"|"min": X}}}}}}``). A gate in both keeps the stricter threshold (the smaller max, the larger
    min); a gate only in ``old`` stays as it was; a gate only in ``proposed`` (a metric that was NaN
    before) is added. No threshold of ``old`` is ever loosened. Non-table keys of ``old`` (``version``)
    are kept.
    """
    out: dict[str, Any] = {k: v for k, v in old.items() if not isinstance(v, dict)}
    for suite in sorted(set(old) | set(proposed)):
        o_s, p_s = old.get(suite, {}), proposed.get(suite, {})
        if not isinstance(o_s, dict) or not isinstance(p_s, dict):
            continue
        for kind in GATE_KINDS:
            o_k, p_k = o_s.get(kind, {}), p_s.get(kind, {})
            for where in list(o_k) + [w for w in p_k if w not in o_k]:
                o_w, p_w = o_k.get(where, {}), p_k.get(where, {})
                for method in list(o_w) + [m for m in p_w if m not in o_w]:
                    o_m, p_m = o_w.get(method, {}), p_w.get(method, {})
                    merged = {}
                    for metric in list(o_m) + [m for m in p_m if m not in o_m]:
                        if metric not in p_m:
                            merged[metric] = dict(o_m[metric])
                            continue
                        (pb, pv), = p_m[metric].items()
                        if metric not in o_m:
                            merged[metric] = {pb: pv}
                            continue
                        (ob, ov), = o_m[metric].items()
                        if ob != pb:
                            merged[metric] = {ob: ov}
                        else:
                            merged[metric] = {ob: min(ov, pv) if ob == "max" else max(ov, pv)}
                    out.setdefault(suite, {}).setdefault(kind, {}).setdefault(where, {})[method] = merged
    return out


def dumps_gates(gates: dict[str, Any], *, header: str) -> str:
    """TOML text of a parsed gate file, one inline table per gate, under a comment ``header``."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    lines += [f"{k} = {v!r}" for k, v in gates.items() if not isinstance(v, dict)]
    lines.append("")
    for suite, s in gates.items():
        if not isinstance(s, dict):
            continue
        for kind in GATE_KINDS:
            for where, methods in s.get(kind, {}).items():
                for method, metrics in methods.items():
                    lines.append(f'[{suite}.{kind}."{where}".{method}]')
                    for metric, spec in metrics.items():
                        (b, v), = spec.items()
                        lines.append(f'"{metric}" = {{ {b} = {v:.4g} }}')
                    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m benchmark.gates OLD/summary.json NEW/summary.json``: the suite rule's verdict (exit 0
    when the new summary may move gates, 1 when not)."""
    import sys

    from em3d_core.io import read_json

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m benchmark.gates OLD/summary.json NEW/summary.json", file=sys.stderr)
        return 2
    old, new = (read_json(a) for a in args)
    if old.get("suite") != new.get("suite"):
        print(f"the summaries are of different suites ({old.get('suite')} and {new.get('suite')})", file=sys.stderr)
        return 2
    allowed, lines = suite_rule(old.get("statistics", {}), new.get("statistics", {}))
    print("\n".join(lines))
    print(f"suite {new.get('suite')}: " + ("the suite improves: gates may move" if allowed
                                           else "the suite does not improve on every headline statistic"))
    return 0 if allowed else 1


if __name__ == "__main__":
    raise SystemExit(main())
