"""``report.md`` of a benchmark run: the paper's numbers beside ours, tables per scene, figures."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from em3d_core.boundaries import MIN_GAP_REL, SLOPE_FACTOR, TOLERANCE_PX
from em3d_core.io import atomic_path

from benchmark.baselines import FLAT_METHODS
from benchmark.figures import METHOD_LABELS

#: the paper's quantitative claims: key -> (figure, metric, bound, threshold, paper's words)
PAPER_RUN_CLAIMS: dict[str, tuple[str, str, str, float, str]] = {
    "fig3a_cardboard_corner": ("Fig. 3a", "depth.normalized_error", "max", 0.0020, "dz/z < 0.20 %"),
    "fig3b_metal_jar": ("Fig. 3b", "depth.normalized_error", "max", 0.0020, "dz/z < 0.20 %"),
    "fig3c_glass_beaker": ("Fig. 3c", "depth.normalized_error", "max", 0.0020, "dz/z < 0.20 %"),
    "s16_glass_window": ("Fig. S16", "depth.normalized_error", "max", 0.0020, "dz/z < 0.20 %"),
    "s13_continuous_cylinder": ("Fig. S13a", "dcd", "max", 49, "continuous: DCD < 50"),
    "tilted_plane": ("Fig. S13a", "dcd", "max", 49, "continuous: DCD < 50"),
    "s13_discontinuous_steps": ("Fig. S13b", "dcd", "min", 50, "discontinuous: DCD >= 50"),
    "s13_screw": ("Fig. S13b", "dcd", "min", 50, "tiny screw: DCD >= 50"),
}
PAPER_GROUP_CLAIMS: dict[str, tuple[str, str, str, float, str]] = {
    "s17_plastic_box": ("Fig. S17b", "n_s_spread", "max", 0.01, "n_s spread < 0.01 over angle and distance"),
    "s17_cardboard_box": ("Fig. S17c", "n_s_spread", "max", 0.01, "n_s spread < 0.01 over angle and distance"),
    "fig4_materials": ("Fig. 4f", "order_correct", "min", 1.0, "iron, plastic, ceramic: distinct n_s"),
    "s18_wood_vs_cardboard": ("Fig. S18a", "order_correct", "min", 1.0, "wood vs cardboard: distinct n_s"),
    "s18_skin_vs_rubber": ("Fig. S18b", "order_correct", "min", 1.0, "skin vs rubber: distinct n_s"),
}
EM3D_METHODS = ("em3d_paper", "em3d_improved")
#: the runs of the paper's depth-continuity group (Fig. S13) start with this
S13_PREFIX = "s13_"


def _base(run_name: str) -> str:
    return run_name.split("-", 1)[0]


def _fmt(x: Any, scale: float = 1.0, digits: int = 3) -> str:
    try:
        v = float(x) * scale
    except (TypeError, ValueError):
        return "-"
    return "nan" if v != v else f"{v:.{digits}f}"


def _met(value: Any, bound: str, thr: float) -> str:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return "no value"
    if v != v:
        return "no value"
    return "yes" if (v <= thr if bound == "max" else v >= thr) else "**no**"


def _value(method_row: dict[str, Any], metric: str) -> Any:
    """A metric of one method's row: its flat metrics, else what the method reported (``dcd``)."""
    v = method_row.get("flat", {}).get(metric)
    return v if v is not None else method_row.get("info", {}).get(metric)


def claims_table(summary: dict[str, Any]) -> list[str]:
    """Markdown rows: each of the paper's claims that this suite covers, with our two EM3D methods."""
    lines = ["| paper | claim | scene / group | EM3D paper method | EM3D improved | paper method meets it | improved meets it |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for run in summary["runs"]:
        claim = PAPER_RUN_CLAIMS.get(_base(run["name"]))
        if claim and run.get("variable") is None:
            fig, metric, bound, thr, words = claim
            vals = [_value(run["methods"].get(m, {}), metric) for m in EM3D_METHODS]
            scale, unit, digits = (100, " %", 3) if metric.startswith("depth.") else (1, "", 0)
            lines.append(f"| {fig} | {words} | {run['name']} | {_fmt(vals[0], scale, digits)}{unit} | "
                         f"{_fmt(vals[1], scale, digits)}{unit} | {_met(vals[0], bound, thr)} | {_met(vals[1], bound, thr)} |")
    for name, group in summary.get("groups", {}).items():
        claim = PAPER_GROUP_CLAIMS.get(name)
        if claim:
            fig, metric, bound, thr, words = claim
            vals = [group["methods"].get(m, {}).get(metric) for m in EM3D_METHODS]
            lines.append(f"| {fig} | {words} | {name} | {_fmt(vals[0], 1, 4)} | {_fmt(vals[1], 1, 4)} | "
                         f"{_met(vals[0], bound, thr)} | {_met(vals[1], bound, thr)} |")
    return lines if len(lines) > 2 else []


def run_table(run: dict[str, Any]) -> list[str]:
    """Markdown table of one run: one row per method, the headline metrics (dz/z, relief error, median
    normal error) first, then a line naming the methods that recovered no shape."""
    lines = ["| method | dz/z (%) | relief error (mm) | relief / range (%) | normal median (deg) | "
             "< 11.25 / 22.5 / 30 deg (%) | azimuth correct (%) | azimuth claimed (%) | RMSE (mm) | "
             "completeness (%) | boundary P / R / F (%) | n_s per object | time (s) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m, row in run["methods"].items():
        f = row["flat"]
        ns = ", ".join(f"{o['name']} {_fmt(o.get('n_s'), 1, 3)} (true {_fmt(o.get('ior'), 1, 3)}, "
                       f"{o.get('material_verdict')})" for o in row["metrics"].get("objects", [])
                       if o.get("score") and m in EM3D_METHODS)
        within = " / ".join(_fmt(f.get(k), 100, 1) for k in ("normals.within_11.25_deg", "normals.within_22.5_deg",
                                                             "normals.within_30_deg"))
        lines.append(f"| {METHOD_LABELS.get(m, m)} | {_fmt(f.get('depth.normalized_error'), 100)} | "
                     f"{_fmt(f.get('shape.relief_error_mm'), 1, 2)} | {_fmt(f.get('shape.relief_error_rel'), 100, 1)} | "
                     f"{_fmt(f.get('shape.normal_error_median_deg'), 1, 1)} | {within} | "
                     f"{_fmt(f.get('shape.azimuth_accuracy'), 100, 1)} | {_fmt(f.get('shape.azimuth_claimed'), 100, 0)} | "
                     f"{_fmt(f.get('depth.rmse_mm'), 1, 2)} | {_fmt(f.get('depth.completeness'), 100, 1)} | "
                     f"{_boundary_prf(f)} | {ns or '-'} | {_fmt(row.get('seconds'), 1, 2)} |")
    flat = [m for m, row in run["methods"].items() if row["flat"].get("shape.beats_flat") == 0.0
            and m not in FLAT_METHODS]
    if flat:
        lines += ["", "No shape recovered (relief error not below the flat plane at the true level): "
                  + ", ".join(METHOD_LABELS.get(m, m) for m in flat) + "."]
    return lines


def _boundary_prf(flat: dict[str, Any]) -> str:
    """``P / R / F`` of the depth discontinuities in percent (nan for a method without a label map)."""
    return " / ".join(_fmt(flat.get(f"boundaries.{k}"), 100, 0) for k in ("precision", "recall", "f_score"))


def discontinuity_table(summary: dict[str, Any]) -> list[str]:
    """Markdown rows: the S13 runs (depth continuity, paper Fig. S13: names starting ``s13_``), per EM3D
    method the DCD it reported and its depth-discontinuity precision, recall and F-score against the
    truth (:func:`em3d_core.metrics.boundary_metrics`), with the truth's boundary pixels."""
    runs = [r for r in summary["runs"] if r["name"].startswith(S13_PREFIX) and not r.get("error")]
    if not runs:
        return []
    lines = ["| scene | method | DCD | truth boundary px | detected px | precision (%) | recall (%) | F (%) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for run in runs:
        for m in EM3D_METHODS:
            row = run["methods"].get(m)
            if row is None:
                continue
            f = row.get("flat", {})
            lines.append(f"| {run['name']} | {METHOD_LABELS.get(m, m)} | {_fmt(_value(row, 'dcd'), 1, 0)} | "
                         f"{_fmt(f.get('boundaries.n_truth_px'), 1, 0)} | {_fmt(f.get('boundaries.n_detected_px'), 1, 0)} | "
                         f"{_fmt(f.get('boundaries.precision'), 100, 1)} | {_fmt(f.get('boundaries.recall'), 100, 1)} | "
                         f"{_fmt(f.get('boundaries.f_score'), 100, 1)} |")
    return lines


def statistics_table(summary: dict[str, Any]) -> list[str]:
    """Markdown rows: per method, the median and 90th percentile of the headline metrics over the suite's
    runs and the share of runs where it recovered shape (:func:`benchmark.groups.suite_statistics`)."""
    stats = summary.get("statistics") or {}
    if not stats:
        return []
    lines = ["| method | runs | dz/z median / p90 (%) | relief error median / p90 (mm) | "
             "normal median: median / p90 (deg) | runs with shape (%) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for m, st in stats.items():
        cols = []
        for metric, scale, digits in (("depth.normalized_error", 100, 3), ("shape.relief_error_mm", 1, 2),
                                      ("shape.normal_error_median_deg", 1, 1)):
            cols.append(f"{_fmt(st.get('median.' + metric), scale, digits)} / {_fmt(st.get('p90.' + metric), scale, digits)}")
        lines.append(f"| {METHOD_LABELS.get(m, m)} | {_fmt(st.get('n_runs'), 1, 0)} | {' | '.join(cols)} | "
                     f"{_fmt(st.get('share_beats_flat'), 100, 0) if m not in FLAT_METHODS else '-'} |")
    return lines


def write_report(path: Path, summary: dict[str, Any]) -> None:
    """Write ``report.md`` for ``summary`` (see :func:`benchmark.runner.run_suite`)."""
    s = summary
    verdicts = s.get("gates", [])
    failed = [v for v in verdicts if not v["passed"]]
    out = [f"# EM3D benchmark: suite `{s['suite']}`", "",
           f"{s.get('description', '')}", "",
           f"- versions: em3d {s['versions'].get('em3d')}, simulator {s['versions'].get('simulator')}, "
           f"python {s['versions'].get('python')}, numpy {s['versions'].get('numpy')}",
           f"- {len(s['runs'])} runs, {s['seconds_total']:.1f} s in all "
           f"({s.get('simulated', 0)} simulated, {s.get('cached', 0)} from the cache)",
           f"- gates: {len(verdicts) - len(failed)} of {len(verdicts)} passed"
           + (f", **{len(failed)} failed** (below)" if failed else ""),
           f"- errors: {'; '.join(e['run'] + ': ' + e['error'] for e in s.get('errors', []))}" if s.get("errors") else "",
           ""]
    if failed:
        out += ["## Failed gates", ""] + [f"- `{v['gate']}`: value {_fmt(v['value'], 1, 5)}" for v in failed] + [""]
    stats = statistics_table(s)
    if stats:
        out += ["## Over the suite", "",
                "Median and 90th percentile over the runs; a run where a method gives no value counts as an "
                "infinite error. The relief error is the RMS depth error after removing each object's mean "
                "offset; the flat plane at the true level scores the truth's own relief.", ""] + stats + [""]
    claims = claims_table(s)
    if claims:
        out += ["## The paper's numbers beside ours", "",
                "dz/z is the paper's normalized depth error, mean |Z - Z_true| / mean Z_true over the scored "
                "pixels. The paper measured real frames; ours are simulated frames of scenes made to resemble "
                "its figures.", ""] + claims + [""]
    disc = discontinuity_table(s)
    if disc:
        out += ["## Depth discontinuities (Fig. S13)", "",
                f"The segment boundaries of each method against the truth's depth discontinuities (a depth "
                f"jump of over {100 * MIN_GAP_REL:g} % and {SLOPE_FACTOR:g} times what the local slope predicts), "
                f"matched within {TOLERANCE_PX:g} sensor pixels. Precision is 100 % where nothing is cut; "
                "recall is nan on a scene without a discontinuity.", ""] + disc + [""]
    if s.get("groups"):
        out += ["## Groups (n_s over poses and materials)", "",
                "| group | kind | method | n_s spread | n_s by material | separation | order correct | material accuracy |",
                "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for name, g in s["groups"].items():
            for m, v in g["methods"].items():
                if m not in EM3D_METHODS:      # only the fusion estimates n_s
                    continue
                by = v.get("n_s_by_material")
                by_s = ", ".join(f"{k} {_fmt(x, 1, 3)}" for k, x in by.items()) if by else _fmt(v.get("n_s_mean"), 1, 3)
                out.append(f"| {name} | {g['kind']} | {METHOD_LABELS.get(m, m)} | {_fmt(v.get('n_s_spread'), 1, 4)} | "
                           f"{by_s} | {_fmt(v.get('separation_min'), 1, 3)} | {_fmt(v.get('order_correct'), 1, 0)} | "
                           f"{_fmt(v.get('material_accuracy'), 100, 0)} |")
        out.append("")
    for sweep, fig in s.get("sweep_figures", {}).items():
        out += [f"## Sweep: {sweep}", "", f"![{sweep}]({fig})", ""]
    out += ["## Scenes", ""]
    for run in s["runs"]:
        sim = "cached" if run.get("cached") else f"{run.get('seconds_simulate', 0.0):.1f} s"
        out += [f"### {run['name']}", "", f"{run.get('description', '')}", "",
                f"window {run.get('roi')}, {run.get('spp')} spp; changes {run.get('changes') or 'none'}; "
                f"simulation {sim}; "
                f"DCD {run.get('dcd', '-')}, raw-depth coverage {_fmt(run.get('coverage'), 100, 1)} %", ""]
        if run.get("error"):
            out += [f"**failed:** {run['error']}", ""]
            continue
        out += run_table(run) + [""]
        for fig in run.get("figures", []):
            out.append(f"![{run['name']} {fig}](scenes/{run['name']}/{fig})")
        out.append("")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(out) + "\n")
