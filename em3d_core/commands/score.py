"""``em3d score``: score a reconstruction against the truth of its simulation."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from em3d_core.boundaries import TOLERANCE_PX
from em3d_core.io import check_complete, prepare_out_dir, write_json
from em3d_core.metrics import as_float
from em3d_core.metrics import score as score_dirs


def format_metrics(m: dict) -> str:
    """A few lines for people: the depth, normal, azimuth and per-object numbers of ``m``."""
    d = m["depth"]
    lines = [f"depth: normalized error {100 * as_float(d['normalized_error']):.3f} %  AbsRel {as_float(d['abs_rel']):.5f}  "
             f"RMSE {as_float(d['rmse_mm']):.2f} mm  completeness {100 * as_float(d['completeness']):.1f} % "
             f"({d['n_valid']}/{d['n_scored']} px)  paper's section error "
             f"{100 * as_float(d.get('paper_section_error')):.3f} %"]
    if "shape" in m:
        sh = m["shape"]
        claimed = as_float(sh["azimuth_claimed"])
        lines.append(f"shape: relief error {as_float(sh['relief_error_mm']):.2f} mm "
                     f"({100 * as_float(sh['relief_error_rel']):.1f} % of the {as_float(sh['depth_range_mm']):.1f} mm "
                     f"depth range; level offsets removed)  normal error median "
                     f"{as_float(sh['normal_error_median_deg']):.2f} deg, <11.25deg "
                     f"{100 * as_float(sh['normal_within_11.25_deg']):.1f} %  azimuth "
                     + (f"claimed resolved on {100 * claimed:.0f} %, right on {100 * as_float(sh['azimuth_accuracy_claimed']):.1f} % of those"
                        if claimed > 0 else "not resolved (no claim)"))
    if "normals" in m:
        n = m["normals"]
        within = "  ".join(f"<{k[7:-4]}deg {100 * as_float(v):.1f} %" for k, v in n.items() if k.startswith("within_"))
        lines.append(f"normals: mean {as_float(n['mean_deg']):.2f} deg  median {as_float(n['median_deg']):.2f} deg  {within}")
        lines.append(f"azimuth disambiguation: {100 * as_float(m['azimuth']['accuracy']):.1f} % of "
                     f"{m['azimuth']['n']} px")
    if "boundaries" in m and np.isfinite(as_float(m["boundaries"]["precision"])):
        b = m["boundaries"]
        lines.append(f"depth discontinuities: precision {100 * as_float(b['precision']):.1f} %  recall "
                     f"{100 * as_float(b['recall']):.1f} %  F {100 * as_float(b['f_score']):.1f} % "
                     f"({b['n_detected_px']} detected, {b['n_truth_px']} truth boundary px; within {TOLERANCE_PX:g} px)")
    for o in (o for o in m.get("objects", []) if o.get("score", True)):
        dolp = (f", its DoLP's Eq.-2 index {as_float(o['n_s_dolp']):.3f}" if np.isfinite(as_float(o.get("n_s_dolp")))
                else "")
        lines.append(f"object {o['name']!r} ({o['material']}, ior {as_float(o['ior']):.3f}{dolp}): "
                     f"n_s {as_float(o['n_s']):.4f} "
                     f"(error {as_float(o['n_s_error']):.4f}), guess {o['material_guess']} -> {o['material_verdict']}, "
                     f"depth error {100 * as_float(o['normalized_depth_error']):.3f} %")
    return "\n".join(lines)



@click.command("score")
@click.argument("recon_dir", type=click.Path(path_type=Path))
@click.option("--truth", "truth_dir", required=True, type=click.Path(path_type=Path),
              help="Simulation directory (em3d simulate output: truth.exr, meta.json).")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="Where to write metrics.json (default: RECON_DIR/metrics.json).")
@click.option("--force", is_flag=True, help="Overwrite an existing metrics.json.")
@click.option("--json", "as_json", is_flag=True, help="Print metrics.json itself instead of the summary.")
def score(recon_dir: Path, truth_dir: Path, out: Path | None, force: bool, as_json: bool) -> None:
    """Score the reconstruction in RECON_DIR against the truth in --truth; write and print metrics.json.

    Depth errors are over the scored pixels of the truth mask (metres; RMSE in mm); the normalized depth
    error is the paper's mean |dz| / mean z. The truth is area-averaged onto the reconstruction's grid
    when the two differ. Depth discontinuities: the segment boundaries against the truth's, precision,
    recall and F-score within a tolerance of 2 sensor pixels.
    """
    check_complete(recon_dir, "reconstruct")
    check_complete(truth_dir, "simulate")
    m = score_dirs(recon_dir, truth_dir)
    target = (out or recon_dir) / "metrics.json"
    prepare_out_dir(target.parent, [target.name], force=force)
    write_json(target, m)
    click.echo(target.read_text().rstrip() if as_json else format_metrics(m))
    click.echo(f"wrote {target}", err=as_json)
