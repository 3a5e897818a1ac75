"""report.html: one self-contained page (inline CSS, figures as data: URIs, no scripts, no links)
summarising an adjustment — counts, σ0, RMSRE, termination, warnings, per-sensor table,
grouping, averaging, figures. Every text is escaped. Figures as defined in DESIGN.md "Counting".
"""

from __future__ import annotations

import base64
import html
import logging
import math
from pathlib import Path

from colmap_rig.report import figures
from colmap_rig.report.figure_data import FigureData
from colmap_rig.report.summary import compare_rows, iterations_text

log = logging.getLogger(__name__)

_LIST_MAX = 20   # names listed in full before "… and N more"
_DELTA_ROWS = 100   # image-variant groups listed per camera
_PRIOR_ROWS = 10    # exposure priors listed (largest residuals)
_CORRELATION_THRESHOLD = 0.95   # stats.intrinsics.intrinsics_report's default, for entries that do not carry it

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0 auto;max-width:1250px;
padding:16px 24px;color:#1d1d1f;background:#fff;line-height:1.4}
h1{font-size:1.6em;margin:.2em 0 .1em}h2{font-size:1.25em;border-bottom:2px solid #d0d4da;padding-bottom:3px;
margin-top:1.6em}h3{font-size:1.05em;margin:1.2em 0 .3em}
.sub{color:#555;margin:0 0 1em}
table{border-collapse:collapse;margin:.4em 0 1em;font-size:.88em}
th,td{border:1px solid #d0d4da;padding:3px 8px;vertical-align:top}
th{background:#f1f3f6;text-align:left;font-weight:600}
td.n{text-align:right;font-family:ui-monospace,Menlo,Consolas,monospace;white-space:nowrap}
table.kv th{width:17em}td.v{font-family:ui-monospace,Menlo,Consolas,monospace}
.scroll{overflow-x:auto}table.wide{font-size:.8em}
.warn{background:#fff4e5;border-left:4px solid #e69500;padding:6px 12px;margin:.6em 0}
.ok{background:#eaf6ec;border-left:4px solid #2e8b57;padding:6px 12px;margin:.6em 0}
.warn ul{margin:.2em 0;padding-left:1.2em}
figure{margin:1em 0 2em}figure img,figure svg{max-width:100%;height:auto;border:1px solid #e3e6ea}figure svg{background:#fff}
figcaption{color:#444;font-size:.9em;max-width:60em}
.note{color:#555;font-size:.88em}
.figrow{display:flex;flex-wrap:wrap;gap:0 24px;align-items:flex-start}
.figrow>figure{margin:.3em 0 1.5em;flex:1 1 360px;min-width:0;max-width:560px}
tr.held td{color:#777}td.no{color:#a04000}
.camera{border-top:1px solid #e3e6ea;margin-top:1.4em}
.thumbs>figure{flex:0 1 370px}
"""


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _fmt(x, spec: str = ".4g") -> str:
    """A number formatted with ``spec``; "–" for None / NaN."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return format(x, spec)


def _names(items: list, limit: int = _LIST_MAX) -> str:
    if not items:
        return "–"
    head = ", ".join(str(x) for x in items[:limit])
    return head + (f" … and {len(items) - limit} more" if len(items) > limit else "")


def _table(header: list[str], rows: list[list[tuple[str, bool]]], cls: str = "") -> str:
    """Rows of (already escaped html, numeric) cells."""
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f'<td class="n">{c}</td>' if num else f"<td>{c}</td>" for c, num in r)
                   + "</tr>" for r in rows)
    cls_attr = f' class="{cls}"' if cls else ""
    return f'<div class="scroll"><table{cls_attr}><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'


def _kv(rows: list[tuple[str, str, str | None]]) -> str:
    """Key/value table: (label, escaped value html, element id or None)."""
    out = []
    for label, value, ident in rows:
        id_attr = f' id="{_e(ident)}"' if ident else ""
        out.append(f'<tr><th>{_e(label)}</th><td class="v"{id_attr}>{value}</td></tr>')
    return '<table class="kv"><tbody>' + "".join(out) + "</tbody></table>"


def _angle_deg(q_wxyz) -> float:
    return math.degrees(2.0 * math.acos(min(1.0, abs(float(q_wxyz[0])))))


def _vec(v, spec: str = "+.5f") -> str:
    return " ".join(format(float(x) + 0.0, spec) for x in v)   # + 0.0: no "-0.00000"


# ---------------------------------------------------------------- sections


def _warnings(report: dict) -> list[str]:
    out = []
    t = report["termination"]
    if not t["converged"]:
        out.append(f"The solver did not converge ({t['status']}): {t['message']}")
    excluded = ((report.get("convergence") or {}).get("observations") or {}).get("excluded")
    if excluded:
        out.append(f"{excluded} image points were set aside (behind a camera or a runaway point) and could not be "
                   "re-admitted: they are not in the adjustment (see Convergence).")
    bc = report.get("behind_camera", {})
    if bc.get("initial") or bc.get("final"):
        out.append(f"Observations with their point behind the camera: {bc.get('initial')} at the start, "
                   f"{bc.get('final')} at the end.")
    sol = report["solver"]
    if sol.get("cheirality_rejections"):
        out.append(f"{sol['cheirality_rejections']} trial steps were rejected for moving points behind a camera.")
    datum = report.get("datum") or {}
    if datum.get("consistent") is False:
        named = "; ".join(", ".join(e["parameters"]) for e in datum.get("null_space", []))
        out.append(f"The reduced normal system is rank deficient by {datum['numerical_rank_deficiency']} at the "
                   f"solution where the datum leaves {datum['expected_rank_deficiency']}: not determined by the "
                   f"observations: {named or 'not named (sparse system)'}.")
    if report["counts"]["redundancy"] <= 0:
        out.append(f"Redundancy r = {report['counts']['redundancy']} ≤ 0: σ0 is undefined.")
    if report.get("sigma0_px") is None:
        out.append("The a-priori image σ is not uniform: σ0_px is not defined (σ0 is unit weight).")
    g = report.get("grouping") or {}
    if g.get("unmatched_images"):
        out.append(f"{len(g['unmatched_images'])} images matched no sensor/exposure: {_names(g['unmatched_images'])}")
    if g.get("exposures_missing_sensors"):
        out.append(f"{len(g['exposures_missing_sensors'])} exposures miss some of their rig's sensors.")
    out += [str(w) for w in report.get("warnings") or []]
    a = report.get("averaging") or {}
    rejected = [(s["name"], len(s.get("exposures_rejected", []))) for s in a.get("sensors", [])
                if s.get("exposures_rejected")]
    if rejected:
        out.append("Averaging rejected exposures: " + ", ".join(f"{n} {k}" for n, k in rejected) + ".")
    if a.get("frames_unposed"):
        out.append(f"{len(a['frames_unposed'])} exposures have no pose: {_names(a['frames_unposed'])}")
    return out


def _summary(report: dict) -> str:
    c = report["counts"]
    t = report["termination"]
    sol = report["solver"]
    rows = [
        ("mode", _e(report["mode"]), "mode"),
        ("images · exposures · sensors · points",
         _e(f"{c['images']} · {c['exposures']} · {c['sensors']} · {c['points']}"), None),
        ("image points (2-D observations)", _e(c["image_points"]), "image-points"),
        ("ℓ scalar observations", _e(c["observations"]), "count-l"),
        ("p unknowns", _e(c["parameters"]), "count-p"),
        ("d datum defect", _e(c["datum_defect"]), "count-d"),
        ("r = ℓ − p + d redundancy", _e(c["redundancy"]), "count-r"),
        ("gauge", _e("; ".join(c["gauge"]) if isinstance(c.get("gauge"), list) else _fmt(c.get("gauge"), "")), None),
        ("σ0 (unit weight)", _e(_fmt(report["sigma0"], ".4f")), "sigma0"),
        ("σ0_px = σ0 · image σ [px]", _e(_fmt(report["sigma0_px"], ".4f")), "sigma0-px"),
        ("a-priori image σ [px]", _e(_fmt(report.get("image_sigma_px"), ".4g")), None),
        ("σ0 definition", _e(report.get("sigma0_definition", "")), None),
        ("RMSRE per coordinate [px], initial → final",
         _e(f"{_fmt(report['initial_rmsre_px'], '.4f')} → {_fmt(report['rmsre_px'], '.4f')}"), "rmsre"),
        ("iterations", _e(iterations_text(report).removesuffix(" iterations")), "iterations"),
        ("termination", _e(f"{t['status']}: {t['message']}"), "termination"),
        ("cost of the final adjustment (½Σρ(r²) whitened), start → end",
         _e(f"{_fmt(sol['initial_cost'], '.6g')} → {_fmt(sol['final_cost'], '.6g')}"), None),
        ("linear solver · reduced unknowns · rejected steps",
         _e(f"{sol['linear_solver']} · {sol['reduced_unknowns']} · {sol['rejected_steps']}"), None),
        ("loss (scale [px]) · inliers initial → final",
         _e(f"{sol['loss']} ({_fmt(sol['loss_scale_px'], '.3g')}) · {sol['inliers_initial']} → "
            f"{sol['inliers_final']} of {c['image_points']}"), None),
        ("rank deficiency at the solution", _e(_fmt(sol.get("rank_deficiency"), "d")), None),
    ]
    for key in ("input", "output"):
        if key in report:
            rows.append((key, _e(report[key]), None))
    return _kv(rows)


def _point_precision(report: dict) -> str:
    """Median / RMS / max of the points' standard deviations per axis, in each datum given."""
    points = report.get("points")
    if not points:
        return ""
    rows = []
    for key, label in (("adjustment", "adjustment datum"), ("inner_constraint", "inner constraint")):
        entry = points.get(key)
        if not entry:
            continue
        for axis in ("std_x", "std_y", "std_z", "std_3d"):
            s = entry[axis]
            rows.append([(_e(label), False), (_e(axis.replace("std_", "σ ")), False),
                         (_e(_fmt(s["median"])), True), (_e(_fmt(s["rms"])), True), (_e(_fmt(s["max"])), True)])
    datums = "".join(f"<li>{_e(points[k]['datum'])}</li>" for k in ("adjustment", "inner_constraint") if points.get(k))
    return "".join([
        '<h2 id="points">Point precision</h2>',
        f'<p class="note">{_e(points.get("definition", ""))}; {_e(points.get("units", ""))}.</p>',
        f"<ul>{datums}</ul>",
        _table(["datum", "", "median", "rms", "max"], rows, cls="point-precision"),
    ])


def _timings(report: dict) -> str:
    tm = report.get("timing_s") or {}
    stages = [(k, v) for k, v in tm.items() if not isinstance(v, dict)]
    solve_stages = tm.get("solve_stages") or {}
    rows = [[(_e(k), False), (_e(_fmt(v, ".3f")), True)] for k, v in stages]
    rows += [[(_e(f"solve: {k}"), False), (_e(_fmt(v, ".3f")), True)] for k, v in solve_stages.items()]
    return _table(["stage", "seconds"], rows) if rows else '<p class="note">no timings</p>'


def _outliers(report: dict) -> str:
    """The outlier-test section (empty when the tests were not run)."""
    out = report.get("outliers")
    if not out:
        return ""
    summary = _kv([
        ("test", _e(out["definition"]), None),
        ("α · threshold", _e(f"{out['alpha']:g} · {out['threshold']:.4g}"), None),
        ("testable · flagged (σ0 · a priori)", _e(f"{out['num_testable']} of {out['num_observations']} · "
                                                 f"{out['num_flagged']} · {out['num_flagged_apriori']}"), None),
        ("Σ redundancy numbers · counted r", _e(f"{out['redundancy_sum']['total']:.2f} · "
                                               f"{out['redundancy_sum']['counted']}"), None),
        ("removed (re-adjusted)", _e(len(out.get("removed", []))), None),
        ("removed after the tests · re-admitted", _e(f"{len(out.get('removed_after_tests', []))} · "
                                                    f"{len(out.get('readmitted', []))}"), None)])

    def rows(items):
        return [[(_e(r.get("round", "")), True), (_e(r["image_name"]), False), (_e(r["point_id"]), True),
                 (_e(_vec(r["residual_px"], "+.3f")), True), (_e(_fmt(r["statistic"], ".4g")), True),
                 (_e(_fmt(r["p_value"], ".2e")), True), (_e(_vec(r["redundancy_numbers"], ".3f")), True)]
                for r in items]
    header = ["round", "image", "point", "residual [px]", "statistic", "p-value", "redundancy numbers"]
    parts = ['<h2 id="outliers">Outlier tests</h2>', summary]
    if out.get("removed"):
        parts += ["<h3>Removed</h3>", _table(header, rows(out["removed"][:200]))]
    parts += ["<h3>Largest statistics above the threshold (after the adjustment)</h3>",
              _table(header, rows(out["rows"])) if out["rows"] else '<p class="note">none</p>']
    return "".join(parts)


def _convergence(report: dict) -> str:
    """The set-aside / re-admission section (empty when nothing was set aside or re-triangulated)."""
    conv = report.get("convergence") or {}
    obs = conv.get("observations") or {}
    start = conv.get("retriangulated_at_start")
    if not obs.get("set_aside") and not start:
        return ""
    parts = ['<h2 id="convergence">Convergence: set aside, re-triangulated, re-admitted</h2>',
             f'<p class="note">{_e(conv["policy"])}</p>',
             _kv([("image points: total · in the final adjustment",
                   _e(f"{obs['image_points_total']} · {obs['image_points_adjusted']}"), None),
                  ("set aside · re-admitted · excluded",
                   _e(f"{obs['set_aside']} · {obs['readmitted']} · {obs['excluded']}"), None),
                  ("adjustments · iterations in all", _e(f"{conv['adjustments']} · {conv['iterations_total']}"), None)]
                 + ([("re-triangulated at the start", _e(f"{start['triangulated']} of {start['points']} points, inlier "
                                                         f"bound {start['inlier_bound_px']:.3g} px"), None)]
                    if start else []))]
    rows = []
    for st in conv.get("stages") or []:
        what = ", ".join(f"{k} {_fmt(v) if isinstance(v, float) else v}" for k, v in st.items()
                         if k not in ("stage", "round"))
        rows.append([(_e(st.get("round", "")), True), (_e(st["stage"]), False), (_e(what), False)])
    parts.append(_table(["round", "stage", "what"], rows))
    if conv.get("excluded"):
        parts += ["<h3>Finally excluded</h3>", _table(
            ["image", "point", "reason", "residual [px]"],
            [[(_e(x["image"]), False), (_e(x["point3D_id"]), True), (_e(x["reason"]), False),
              (_e(_fmt(x["residual_px"], ".4g")), True)] for x in conv["excluded"][:200]])]
    return "".join(parts)


def _compare(report: dict) -> str:
    """The side-by-side section of ``refine --compare-colmap`` (empty without it)."""
    doc = report.get("compare_colmap")
    if not doc:
        return ""
    theirs = doc["colmap"]
    rows = [[(_e(label), False)] + [(_e(cell), True) for cell in cells] for label, *cells in compare_rows(doc)]
    sensors = [[(_e(x["name"]), False), (_e(_fmt(x["rotation_difference_arcsec"], ".4f")), True),
                (_e(_fmt(x["lever_arm_difference"], ".3e")), True)] for x in doc["sensors"]]
    return "".join([
        '<h2 id="compare">colmap-rig and COLMAP side by side</h2>',
        _table(["", "colmap-rig", "COLMAP", "difference"], rows),
        f'<p class="note">COLMAP: {_e(theirs["termination"])} ({_e(theirs["linear_solver"])}). '
        f'{_e(doc["definition"])}</p>',
        _table(["sensor", 'Δ rotation ["]', "Δ lever arm"], sensors)])


def _std(values, spec: str) -> str:
    """Three standard deviations, or a dash (reference sensor, unconstrained mode)."""
    if not values or any(v is None or not math.isfinite(v) for v in values):
        return "–"
    return " ".join(format(v, spec) for v in values)


def _sensors(report: dict) -> str:
    rows = []
    for s in report["sensors"]:
        q = s["sensor_from_rig"]["rotation_wxyz"]
        rows.append([
            (_e(s["name"]), False), (_e(s["rig_id"]), True), (_e("ref" if s["is_reference"] else ""), False),
            (_e(s["camera_id"]), True), (_e(_vec(q, "+.7f")), True), (_e(f"{_angle_deg(q):.4f}"), True),
            (_e(_vec(s["lever_arm"])), True),
            (_e(_std(s.get("sensor_from_rig_std", {}).get("rotation_arcsec"), ".2f")), True),
            (_e(_std(s.get("lever_arm_std"), ".2e")), True),
            (_e(s["num_observations"]), True), (_e(_fmt(s["rms_px"], ".4f")), True),
            (_e(_fmt(s["median_residual_px"], ".4f")), True), (_e(_fmt(s["mad_sigma_px"], ".4f")), True),
        ])
    table = _table(["sensor", "rig", "", "camera", "sensor_from_rig q (w x y z)", "angle [°]",
                    "lever arm −Rᵀt (rig frame)", 'σ rotation x y z ["]', "σ lever arm x y z",
                    "obs", "rms [px]", "med ‖v‖ [px]",
                    "MAD σ [px]"], rows, "wide")
    return table + ('<p class="note">rms: per coordinate, raw (no observation dropped); median ‖v‖: median '
                    "2-D residual length; MAD σ: 1.4826 · median absolute deviation of both coordinates pooled. "
                    "Lengths in model units (rig units when a metric rig config gave the scale); "
                    "the translation t of sensor_from_rig is in report.json. σ: posterior standard deviations "
                    "σ0²·(JᵀPJ)⁻¹ of the relative rotation (left perturbation, sensor axes) and of the lever "
                    "arm; rotations are datum-invariant, lever arms are in the gauge datum of the free "
                    "network (report.json covariance.datum).</p>")


def _grouping(report: dict) -> str:
    g = report.get("grouping")
    if not g:
        return '<p class="note">no grouping report</p>'
    rigs = _table(["rig", "reference sensor", "sensors", "exposures"],
                  [[(_e(r["rig_id"]), True), (_e(r["ref_sensor"]), False), (_e(", ".join(r["sensors"])), False),
                    (_e(r["num_exposures"]), True)] for r in g["rigs"]])
    sensors = _table(["sensor", "rig", "", "camera", "images"],
                     [[(_e(s["name"]), False), (_e(s["rig_id"]), True), (_e("ref" if s["is_reference"] else ""),
                                                                          False),
                       (_e(s["camera_id"]), True), (_e(s["num_images"]), True)] for s in g["sensors"]])
    missing = [f"{m['frame']} (missing {', '.join(m['missing'])})" for m in g.get("exposures_missing_sensors", [])]
    splits = [f"camera {k} → {v}" for k, v in (g.get("camera_splits") or {}).items()]
    kv = _kv([
        ("source", _e(g["source"]), "grouping-source"),
        ("rigs · sensors · exposures", _e(f"{len(g['rigs'])} · {len(g['sensors'])} · {g['num_exposures']}"), None),
        ("unmatched images", _e(f"{len(g.get('unmatched_images', []))}: {_names(g.get('unmatched_images', []))}"),
         None),
        ("exposures missing sensors", _e(f"{len(missing)}: {_names(missing)}"), None),
        ("images joined to a sensor", _e(len(g.get("joined_images", []))), None),
        ("camera splits", _e(_names(splits)), None),
        ("camera merges", _e(_names([f"{m['sensor']}: cameras {m['old_camera_ids']} → {m['camera_id']} "
                                     f"({m['num_images']} images, median intrinsics)"
                                     for m in g.get("camera_merges", [])])), None),
        ("replaced intrinsics", _e(_names([f"{m['sensor']}: camera {m['camera_id']} {m['old_model']} → {m['model']}"
                                           for m in g.get("replaced_intrinsics", [])])), None),
    ])
    return kv + rigs + sensors


def _averaging(report: dict) -> str:
    a = report.get("averaging")
    if not a:
        return '<p class="note">no averaging report</p>'
    rows = []
    for s in a["sensors"]:
        rot, ctr = s.get("rotation_dispersion_arcsec") or {}, s.get("centre_dispersion") or {}
        rot_all, ctr_all = s.get("rotation_dispersion_all_arcsec") or {}, s.get("centre_dispersion_all") or {}
        rows.append([
            (_e(s["name"]), False), (_e("ref" if s["reference"] else ("given" if s.get("given") else "")), False),
            (_e(len(s.get("exposures_used", []))), True),
            (_e(f"{len(s.get('exposures_rejected', []))}: {_names(s.get('exposures_rejected', []), 8)}"
                if s.get("exposures_rejected") else "0"), False),
            (_e(_names(s.get("images_rejected", []), 8) if s.get("images_rejected") else "–"), False),
            (_e(f"{_fmt(rot.get('median'), '.1f')} / {_fmt(rot.get('max'), '.1f')}"), True),
            (_e(f"{_fmt(rot_all.get('median'), '.1f')} / {_fmt(rot_all.get('max'), '.1f')}"), True),
            (_e(f"{_fmt(ctr.get('median'), '.3g')} / {_fmt(ctr.get('max'), '.3g')}"), True),
            (_e(f"{_fmt(ctr_all.get('median'), '.3g')} / {_fmt(ctr_all.get('max'), '.3g')}"), True),
            (_e(_vec(s["lever_arm"])), True),
        ])
    table = _table(["sensor", "", "exposures used", "exposures rejected", "images rejected",
                    'rot. disp. kept med / max ["]', 'rot. disp. all med / max ["]', "centre disp. kept med / max",
                    "centre disp. all med / max", "averaged lever arm"], rows, "wide")
    head = _kv([
        ("units of the lever arms", _e(a.get("units")), None),
        ("units of the centre dispersions", _e(a.get("dispersion_units", "model")), None),
        ("model → rig scale", _e(_fmt(a.get("scale"), ".6g")), None),
        ("outlier probability · min exposures for the test",
         _e(f"{_fmt(a.get('outlier_probability'), 'g')} · {a.get('min_exposures')}"), None),
        ("exposures posed from other members", _e(_names(a.get("frames_from_other_members", []))), None),
        ("exposures without pose", _e(_names(a.get("frames_unposed", []))), None),
    ])
    return head + table + ('<p class="note">Dispersion: angle (arcsec) and centre distance of each exposure\'s '
                           "implied relative orientation from the averaged one, over the kept and over all "
                           "exposures (raw and after the outlier test, with the bounds in report.json).</p>")


def _figure_tag(ident: str, heading: str, svg: str | None, caption: str) -> str:
    """One ``<figure>`` with its heading, the inline SVG drawing (none when ``svg`` is None) and caption."""
    body = svg.replace("<svg ", f'<svg aria-label="{_e(heading)}" ', 1) if svg is not None else ""
    return (f'<figure id="{_e(ident)}"><h3>{_e(heading)}</h3>{body}'
            f"<figcaption>{_e(caption)}</figcaption></figure>")


def _camera_parameters(c: dict) -> str:
    """Every parameter of one camera: value, σ, unit, refined or held, and its significance test."""
    tests = {t["parameter"]: t for t in c["significance"]["tests"]}
    refined = set(c["refined"])
    rows = []
    for name, unit in zip(c["param_names"], c["units"]):
        t = tests.get(name)
        status = "refined" if name in refined else "held"
        cells = [("", name), ("n", _fmt(c["values"][name], ".7g")), ("n", _fmt(c["std"][name], ".3g")), ("", unit),
                 ("", status)]
        if t is None:
            cells += [("n", "–")] * 3
        else:
            cells += [("n", _fmt(t["t"], "+.3f")), ("n", _fmt(t["p_value"], ".3g")),
                      ("" if t["significant"] else "no", "yes" if t["significant"] else "no")]
        row = "".join(f'<td class="{cls}">{_e(v)}</td>' if cls else f"<td>{_e(v)}</td>" for cls, v in cells)
        rows.append(f'<tr class="{status}">{row}</tr>')
    head = "".join(f"<th>{_e(h)}</th>" for h in ("parameter", "value", "σ", "unit", "", "t", "p-value",
                                                   "significant"))
    return (f'<div class="scroll"><table id="camera-{_e(c["camera_id"])}-parameters"><thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(rows)}</tbody></table></div>")


def _camera_variant(c: dict, warnings: list[str]) -> str:
    """The image-variant deltas of one camera: per group delta ± σ of each varying parameter."""
    iv = c.get("image_variant")
    if not iv:
        return ""
    params = iv["parameters"]

    def cell(g, n):
        if n not in g["delta"]:
            return "–"
        return f"{g['delta'][n]:+.4g} ± {_fmt(g['std'].get(n), '.2g')}"
    rows = [[(_e(g["group"]), False)] + [(_e(cell(g, n)), True) for n in params] for g in iv["groups"]]
    warn = "".join(f'<div class="warn">{_e(w)}</div>' for w in warnings if "image-variant" in w)
    return (f"<h4>Image-variant deltas ({len(iv['groups'])} groups)</h4>" + warn
            + _table(["group"] + [f"Δ{n} ± σ" for n in params], rows[:_DELTA_ROWS])
            + (f'<p class="note">… and {len(rows) - _DELTA_ROWS} more groups in report.json.</p>'
               if len(rows) > _DELTA_ROWS else "")
            + '<p class="note">Per group, the delta added to the block value above (the group\'s value is block '
              '+ delta), with its posterior σ (– when not computed).</p>')


def _cameras(report: dict) -> str:
    """The self-calibration section (empty when no camera was adjusted or converted)."""
    cams = report.get("cameras")
    if not cams:
        return ""
    fits = {f["camera_id"]: f for f in report.get("camera_write_back") or []}
    warnings = list(report.get("warnings") or [])
    parts = ['<h2 id="cameras">Cameras (self-calibration)</h2>',
             '<p class="note">Posterior σ = σ0·sqrt(diag (JᵀPJ)⁻¹) over the camera\'s intrinsics columns; the '
             "tests of H0 \"parameter = 0\" for the distortion, affinity and extra terms use Student's t with r "
             "degrees of freedom (two-sided); focal length and principal point are not tested. Units as "
             "docs/camera_models.md: photogrammetric cameras in mm about the image centre, K in mm⁻²ⁱ and P in mm⁻¹ "
             "(backward formulation), COLMAP cameras in px. A photogrammetric camera is written to cameras.bin as the "
             "closest COLMAP camera, fitted over a 30 × 20 pixel grid (rms and max of the 2-D pixel distance).</p>"]
    for c in cams:
        cid = c["camera_id"]
        threshold = c.get("correlation_threshold", _CORRELATION_THRESHOLD)
        pairs = ", ".join(f"{h['parameters'][0]}–{h['parameters'][1]} {h['rho']:+.3f}" for h in c["high_correlations"])
        flags = (f'<div class="warn" id="camera-{_e(cid)}-correlations">|ρ| &gt; {threshold:g}: {_e(pairs)}</div>'
                 if pairs else f'<p class="note" id="camera-{_e(cid)}-correlations">No pair of refined intrinsics '
                               f"with |ρ| &gt; {threshold:g}.</p>")
        fit = fits.get(cid)
        write_back = (f"{fit['model']}, fit rms {_fmt(fit['fit_rms_px'], '.3g')} px, "
                      f"max {_fmt(fit['fit_max_px'], '.3g')} px" if fit else "as it is (a COLMAP model)")
        kv = _kv([("refined · held", _e(f"{len(c['refined'])} · {len(c['param_names']) - len(c['refined'])}"), None),
                  ("tests t = value / σ", _e(f"α = {c['significance']['alpha']:g}, r = {c['significance']['dof']} "
                                             "degrees of freedom"), None),
                  ("written to cameras.bin", _e(write_back), f"camera-{cid}-write-back")])
        correlation = _figure_tag(
            f"fig-camera-{cid}-correlation", f"Camera {cid}: correlation of the intrinsics",
            figures.intrinsics_correlation(c, threshold=threshold),
            f"Correlation ρ of the refined intrinsics (held ones left out), |ρ| > {threshold:g} boxed "
            "(paper 000 Fig. 9 style).")
        distortion = _figure_tag(
            f"fig-camera-{cid}-distortion", f"Camera {cid}: distortion", figures.distortion(c),
            "Left: displacement d = projection by the adjusted camera − projection by its ideal pinhole (the same "
            "principal distance, or focal lengths, and principal point; no distortion, no affinity) of the same ray, "
            "drawn at the ideal pixel: distortion and affinity together; magnitude [px] in colour, arrows "
            "exaggerated by the stated factor, principal point +, image y down. Right: radial and tangential "
            "(perpendicular) components of d against the distance from the principal point, mean and range over "
            "the directions that stay inside the image (towards the corners fewer and fewer).")
        parts += [f'<div class="camera" id="camera-{_e(cid)}"><h3>Camera {_e(cid)}: {_e(c["calibration"])}, '
                  f'{_e(c["width"])} × {_e(c["height"])} px</h3>',
                  f'<div class="figrow"><div>{kv}{_camera_parameters(c)}{flags}</div>{correlation}</div>',
                  _camera_variant(c, warnings), distortion, "</div>"]
    return "".join(parts)


def _xyz(v, spec: str = "+.4f") -> str:
    return " ".join(_fmt(x, spec) for x in v)


def _control_table(table: dict, ident: str, what: str = "point") -> str:
    """Per point: label, adjusted position, residual adjusted − given per axis (– not given), its norm."""
    rows = []
    for p in table["points"]:
        given = [x for x in p["residual"] if x is not None]
        norm = math.sqrt(sum(x * x for x in given)) if given else None
        rows.append([(_e(p["label"]), False), (_e(_xyz(p["adjusted"], ".4f")), True)]
                    + [(_e(_fmt(x, "+.4f")), True) for x in p["residual"]] + [(_e(_fmt(norm, ".4f")), True)])
    return f'<div id="{_e(ident)}">' + _table([what, "adjusted x y z", "Δx", "Δy", "Δz",
                                               "‖Δ‖ (given axes)"], rows) + "</div>"


def _control(report: dict) -> str:
    """The georeference section: alignment, residual RMS per kind, per-point tables, plan-view figure
    (empty without control points and exposure priors)."""
    ctl = report.get("control")
    if not ctl:
        return ""
    parts = ['<h2 id="control">Control points, check points and exposure priors</h2>']
    a = ctl.get("alignment")
    if a:
        R = a.get("rotation")
        angle = (math.degrees(math.acos(max(-1.0, min(1.0, (R[0][0] + R[1][1] + R[2][2] - 1.0) / 2.0))))
                 if R else None)
        parts.append(_kv([
            ("initial alignment", _e(f"similarity model → control frame fitted to {a.get('from')} "
                                     f"({a.get('num_positions')} positions with x, y and z)"), "control-alignment"),
            ("scale", _e(_fmt(a.get("scale"), ".7g")), None),
            ("rotation angle [°]", _e(_fmt(angle, ".5f")), None),
            ("translation", _e(_xyz(a.get("translation") or [], ".4f")), None),
            ("rms of the fit (before the adjustment)", _e(_fmt(a.get("rms"), ".4g")), None)]))
    kinds = (("control_points", "control points (weighted or fixed)"), ("exposure_priors", "exposure priors"),
             ("check_points", "check points (not in the adjustment)"))
    rows = [[(_e(label), False), (_e(ctl[k]["source"]), False), (_e(len(ctl[k]["points"])), True)]
            + [(_e(_fmt(ctl[k]["rms"][ax], ".4f")), True) for ax in "xyz"] for k, label in kinds if k in ctl]
    parts.append('<div id="control-summary">' + _table(["", "file", "n", "rms Δx", "rms Δy", "rms Δz"], rows)
                 + "</div>")
    parts.append('<p class="note">Residuals Δ = adjusted − given in the control file\'s units and axes; RMS over '
                 "the points that give the axis; an axis not given (empty in the file) is shown as –. Exposure "
                 "priors: the adjusted antenna position (the exposure's rig pose applied to the antenna lever arm) "
                 "against the prior position.</p>")
    if "control_points" in ctl:
        parts += ["<h3>Control points</h3>", _control_table(ctl["control_points"], "control-points")]
    if "check_points" in ctl:
        parts += ["<h3>Check points</h3>", f'<p class="note">{_e(ctl["check_points"].get("note", ""))}</p>',
                  _control_table(ctl["check_points"], "check-points")]
    if "exposure_priors" in ctl:
        ep = ctl["exposure_priors"]
        worst = sorted(ep["points"], key=lambda p: -sum((x or 0.0) ** 2 for x in p["residual"]))[:_PRIOR_ROWS]
        parts += [f"<h3>Exposure priors: the {len(worst)} largest residuals of {len(ep['points'])}</h3>",
                  _control_table({"points": worst}, "exposure-priors", "exposure")]
    if "control_points" in ctl or "check_points" in ctl:
        parts.append(_figure_tag("fig-control-residuals", "Control and check point residuals (plan view)",
                              figures.control_residuals(ctl),
                              "Control and check points at their adjusted positions (control frame, x right, y "
                              "up); arrows: the xy residual adjusted − given exaggerated by the stated factor, "
                              "with a scale bar in control units; colour: the z residual (hollow grey: z not "
                              "given); grey dots: the exposure positions. Each panel has its own scales."))
    return "".join(parts)


# ---------------------------------------------------------------- figures


def _figure_data(report: dict, data: FigureData) -> list[tuple[str, str, str | None, str]]:
    """(element id, heading, SVG markup or None, caption) per figure."""
    names = list(data.sensor_name)
    units = (report.get("averaging") or {}).get("units", "model")
    out = [
        ("fig-residual-histograms", "Residual histograms per sensor",
         figures.residual_histograms(data.v_px, data.obs_sensor, names, report.get("sigma0_px")),
         "Final residuals v = measured − projected [px], x and y, with the normal density N(0, σ0_px) scaled to "
         "each sensor's count; values beyond the range are gathered in the end bins."),
        ("fig-residual-vectors", "Residual vectors over the image plane",
         figures.residual_vectors(data.obs_xy, data.v_px, data.obs_sensor, names, data.sensor_size),
         "Final residual vectors at the measured points, exaggerated by the stated factor (image y down); "
         "large sensors are shown as mean vectors per grid cell."),
    ]
    if data.has_offsets:
        svg = figures.orientation_offsets(data.offset_sensor, data.offset_rotation_arcsec, data.offset_centre,
                                          names, data.sensor_is_ref, units=units)
        caption = ("Per exposure, the relative orientation implied by the initial (unconstrained) images, "
                   "cam_from_world(sensor) ∘ cam_from_world(reference)⁻¹ — what averaging saw — minus the adjusted "
                   "sensor_from_rig: rotation vector of R_implied·R_adjustedᵀ [arcsec] and projection-centre "
                   f"(lever arm) difference [{units} units], norm and components (paper 000 Fig. 13).")
    else:
        svg, caption = None, "Not drawn: the input scene was not passed to the report."
    out.append(("fig-orientation-offsets", "Per-exposure relative-orientation offsets", svg, caption))
    out.append(("fig-matches-matrix", "Matches distribution",
                figures.matches_matrix(data.scene_obs_image, data.scene_obs_point, data.image_sensor,
                                       data.image_frame, names),
                "Cell (i, j): number of points observed in both images i and j (log colour, white = none); "
                "images sorted by sensor then exposure, sensor boundaries in red (paper 000 Figs. 4 and 11)."))
    out.append(("fig-network", "Network geometry",
                figures.network_geometry(report.get("network") or {}),
                "Rays per point; the largest angle between two rays of each point (weak intersections below "
                "a few degrees are poorly determined in depth); the fraction of an 8 × 8 grid over each image "
                "that holds an observation, mean and minimum per sensor."))
    out.append(("fig-cost-history", "Cost per LM iteration",
                figures.cost_history(data.cost_history),
                "Cost ½Σρ(‖r‖²) + ½‖r_prior‖² of the whitened residuals at the start and after every accepted "
                "step."))
    return out


def _figures_html(items) -> str:
    return "".join(_figure_tag(*item) for item in items)


def _thumbnails(thumbnails, scale: float, threshold: float) -> str:
    """The residuals drawn on the images: one figure per thumbnail (imagetools.thumbnails.Thumbnail)."""
    parts = ['<h2 id="image-residuals">Residuals on the images</h2>',
             f'<p class="note">Residual vectors v = measured − projected at the measured points, ×{_e(_fmt(scale, "g"))} '
             f"(one factor for every image). Green: passed the outlier test; red and circled: flagged "
             f"(T &gt; {_e(_fmt(threshold, '.3g'))}); yellow: not tested (tests skipped or the point's redundancy too "
             "small). RMS per coordinate of the image's points.</p>", '<div class="figrow thumbs">']
    for t in thumbnails:
        drawn = f" ({t.num_drawn} drawn: every flagged one, one per cell of the others)" \
            if t.num_drawn < t.num_points else ""
        body = (f'<img alt="{_e(t.image_name)}" src="data:image/jpeg;base64,{base64.b64encode(t.jpeg).decode("ascii")}">'
                if t.jpeg is not None else f'<p class="warn">{_e(t.note)}</p>')
        parts.append(
            f'<figure id="img-{_e(t.image_name)}"><h3>{_e(t.image_name)}</h3>{body}<figcaption>{_e(t.reason)} · '
            f"RMS {_e(_fmt(t.rms_px, '.3f'))} px · {t.num_points} points{drawn} · {t.num_flagged} flagged · "
            f"{t.num_untested} untested</figcaption></figure>")
    parts.append("</div>")
    return "".join(parts)


# ---------------------------------------------------------------- page


def render_report_html(report: dict, data: FigureData, *, title: str | None = None, thumbnails=None) -> str:
    """The report page of an adjustment as one self-contained HTML string, from its report dict and
    the arrays its figures are drawn from (``figure_data.figure_data(outcome)`` or a saved
    report_data.npz); ``thumbnails``: (list of imagetools.thumbnails.Thumbnail, vector scale) to show."""
    title = title or f"colmap-rig adjustment report ({report['mode']})"
    warnings = _warnings(report)
    warn_html = ('<div class="warn" id="warnings"><strong>Warnings</strong><ul>'
                 + "".join(f"<li>{_e(w)}</li>" for w in warnings) + "</ul></div>") if warnings else \
        '<div class="ok" id="warnings">No warnings: converged, no point behind a camera.</div>'
    sub = (f"σ0 {_fmt(report['sigma0'], '.4f')} · RMSRE {_fmt(report['initial_rmsre_px'], '.4f')} → "
           f"{_fmt(report['rmsre_px'], '.4f')} px · {iterations_text(report)} · "
           f"{report['termination']['status']}")
    figs = _figures_html(_figure_data(report, data))
    log.debug("report page rendered with %d warnings", len(warnings))
    return "".join([
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">',
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1><p class=\"sub\">{_e(sub)}</p>", warn_html,
        '<h2 id="summary">Summary</h2>', _summary(report),
        '<p class="note">σ0 = sqrt(vᵀPv / r) is a unit-weight figure; σ0_px = σ0 · image σ; RMSRE = sqrt(vᵀv / '
        "ℓ_image) per scalar coordinate (paper 000 eq. 19). COLMAP's mean reprojection error (mean 2-D distance) "
        "is neither.</p>",
        '<h3 id="timings">Timings</h3>', _timings(report),
        '<h2 id="sensors">Sensors (adjusted relative orientations)</h2>', _sensors(report),
        '<h2 id="grouping">Grouping</h2>', _grouping(report),
        '<h2 id="averaging">Averaging of the initial relative orientations</h2>', _averaging(report),
        _cameras(report),
        _control(report),
        _point_precision(report),
        _convergence(report),
        _outliers(report),
        _compare(report),
        '<h2 id="figures">Figures</h2>', figs,
        _thumbnails(*thumbnails, data.outlier_threshold) if thumbnails else "",
        "</body></html>\n",
    ])


def write_report_html(path: Path, report: dict, data: FigureData, *, title: str | None = None,
                      thumbnails=None) -> None:
    """Write :func:`render_report_html` to ``path`` (UTF-8)."""
    Path(path).write_text(render_report_html(report, data, title=title, thumbnails=thumbnails), encoding="utf-8")
