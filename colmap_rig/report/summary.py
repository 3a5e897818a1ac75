"""Short human summaries of reports for the terminal (the full report is JSON)."""

from __future__ import annotations

import math


def _fmt(x, spec: str = ".3g") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


def _three(values, spec: str) -> str:
    return "-" if not values or any(v is None or not math.isfinite(v) for v in values) else " ".join(format(v, spec) for v in values)


def _angle_deg(quat_wxyz: list[float]) -> float:
    w = min(1.0, abs(quat_wxyz[0]))
    return math.degrees(2.0 * math.acos(w))


def grouping_summary(report: dict) -> str:
    """Counts, grouping and the per-sensor averaging table of an ``inspect`` / ``group`` report."""
    c = report["counts"]
    g = report["grouping"]
    a = report["averaging"]
    lines = [
        f"model {report['model']}",
        f"images {c['images']} ({c['registered_images']} registered) · rigs {c['rigs']} · sensors {c['sensors']} · "
        f"exposures {c['exposures']} · points {c['points']} · image points {c['image_points']}",
        f"grouping from {g['source']}: unmatched images {len(g['unmatched_images'])} · "
        f"exposures missing sensors {len(g['exposures_missing_sensors'])}",
    ]
    if g.get("camera_splits"):
        lines.append("cameras split per sensor: " + ", ".join(f"{k} → {v}" for k, v in g["camera_splits"].items()))
    if report.get("scale") is not None:
        lines.append(f"model → rig scale {report['scale']:.6g} (from the rig config's lever arms)")
    if a.get("units"):
        lines.append(f"centre dispersion in {a.get('dispersion_units', 'model')} units, lever arms in {a['units']} units")
    rows = []
    for gs, s in zip(g["sensors"], a["sensors"]):
        rot, ctr = s.get("rotation_dispersion_arcsec") or {}, s.get("centre_dispersion") or {}
        rows.append([
            s["name"], str(s["rig"]), "*" if s["reference"] else "", str(gs["camera_id"]),
            str(len(s.get("exposures_used", []))), str(len(s.get("exposures_rejected", []))),
            f"{_fmt(rot.get('median'), '.1f')}/{_fmt(rot.get('max'), '.1f')}",
            f"{_fmt(ctr.get('median'))}/{_fmt(ctr.get('max'))}",
            " ".join(f"{v:+.4f}" for v in s["lever_arm"]),
        ])
    lines += ["", _table(["sensor", "rig", "ref", "camera", "used", "rejected", 'rot. disp. med/max ["]',
                          "centre disp. med/max", "lever arm (x y z)"], rows)]
    return "\n".join(lines)


def iterations_text(report: dict) -> str:
    """"N iterations", with the adjustments when the convergence rounds ran more than one
    (``iterations`` alone is the last adjustment's)."""
    conv = report.get("convergence") or {}
    if conv.get("adjustments", 1) > 1:
        return f"{conv['iterations_total']} iterations in {conv['adjustments']} adjustments"
    return f"{report['iterations']} iterations"


def refine_summary(report: dict, truth_errors: list[dict] | None = None) -> str:
    """σ0, RMSRE, counts, termination and the per-sensor table of a ``refine`` report.

    ``truth_errors``: per sensor {rotation_arcsec, lever_arm_error} against a known truth (demo).
    """
    c = report["counts"]
    t = report["termination"]
    lines = [
        f"mode {report['mode']} · images {c['images']} · exposures {c['exposures']} · sensors {c['sensors']} · "
        f"points {c['points']}",
        f"ℓ = {c['observations']} observations · p = {c['parameters']} unknowns · d = {c['datum_defect']} · "
        f"r = {c['redundancy']}",
        f"σ0 = {_fmt(report['sigma0'], '.4f')} (σ0_px = {_fmt(report['sigma0_px'], '.4f')} px) · "
        f"RMSRE {_fmt(report['initial_rmsre_px'], '.4f')} → {_fmt(report['rmsre_px'], '.4f')} px",
        f"{iterations_text(report)}, {t['status']}: {t['message']} · "
        f"{report['timing_s']['total']:.2f} s ({report['solver']['linear_solver']}, "
        f"{report['solver']['reduced_unknowns']} reduced unknowns)",
    ]
    bc = report.get("behind_camera", {})
    if bc.get("initial") or bc.get("final"):
        lines.append(f"observations behind their camera: {bc['initial']} at start, {bc['final']} at the end")
    lines += convergence_lines(report.get("convergence") or {})
    out = report.get("outliers")
    if out:
        lines.append(f"outlier test per image point (χ²₂, α = {out['alpha']:g}, threshold {out['threshold']:.3g}): "
                     f"{out['num_flagged']} of {out['num_testable']} testable flagged"
                     + (f"; {len(out['removed'])} removed in {max(r['round'] for r in out['removed'])} rounds"
                        if out.get("removed") else "")
                     + (f", {len(out['removed_after_tests'])} more after them (inconsistent with the robustly "
                        f"re-triangulated point, or untestable)" if out.get("removed_after_tests") else "")
                     + (f", {len(out['readmitted'])} re-admitted (plausible at the solution)"
                        if out.get("readmitted") else ""))
    header = ["sensor", "rig", "ref", "obs", "rms [px]", "angle [deg]", "lever arm (x y z)", 'σ rot. x y z ["]',
              "σ lever arm x y z"]
    if truth_errors is not None:
        header += ['Δrot vs truth ["]', "Δlever arm"]
    rows = []
    for k, s in enumerate(report["sensors"]):
        row = [s["name"], str(s["rig_id"]), "*" if s["is_reference"] else "", str(s["num_observations"]),
               _fmt(s["rms_px"], ".4f"), f"{_angle_deg(s['sensor_from_rig']['rotation_wxyz']):.4f}",
               " ".join(f"{v:+.4f}" for v in s["lever_arm"]),
               _three(s.get("sensor_from_rig_std", {}).get("rotation_arcsec"), ".2f"),
               _three(s.get("lever_arm_std"), ".1e")]
        if truth_errors is not None:
            e = truth_errors[k]
            row += [_fmt(e.get("rotation_arcsec"), ".2f"), _fmt(e.get("lever_arm_error"), ".2e")]
        rows.append(row)
    lines += ["", _table(header, rows)]
    lines += _camera_lines(report.get("cameras") or [], report.get("camera_write_back") or [])
    lines += _control_lines(report.get("control") or {})
    points = report.get("points") or {}
    for key, label in (("adjustment", "adjustment datum"), ("inner_constraint", "inner constraint")):
        entry = points.get(key)
        if entry:
            lines.append(f"point σ x/y/z median ({label}): {_fmt(entry['std_x']['median'], '.3g')} / "
                         f"{_fmt(entry['std_y']['median'], '.3g')} / {_fmt(entry['std_z']['median'], '.3g')}")
    vc = report.get("variance_components")
    if vc:
        lines.append(f"image σ per sensor from variance components ({len(vc['rounds'])} rounds): "
                     + ", ".join(f"{c['name']} {c['sigma_px']:.3f} px" for c in vc["sensors"]))
    lines += [f"warning: {w}" for w in report.get("warnings") or []]
    return "\n".join(lines)


def convergence_lines(conv: dict) -> list[str]:
    """What the set-aside / re-admission policy did (nothing when nothing was set aside)."""
    obs = conv.get("observations") or {}
    lines = []
    start = conv.get("retriangulated_at_start")
    if start:
        lines.append(f"re-triangulated robustly at the start: {start['triangulated']} of {start['points']} points "
                     f"(inlier bound {start['inlier_bound_px']:.3g} px), {start['kept_as_given']} kept as given")
    if not obs.get("set_aside"):
        return lines
    lines.append(f"convergence: {obs['set_aside']} image points set aside, {obs['readmitted']} re-admitted, "
                 f"{obs['excluded']} excluded; {obs['image_points_adjusted']} of {obs['image_points_total']} in the "
                 f"final adjustment · {conv['adjustments']} adjustments, {conv['iterations_total']} iterations")
    for stage in conv.get("stages") or []:
        kind = stage["stage"]
        if kind == "set_aside":
            text = f"set aside {stage['observations']} image points of {stage['points']} points ({stage['reason']})"
        elif kind == "adjust":
            text = (f"adjusted on {stage['observations_in_cost']} image points: {stage['iterations']} iterations, "
                    f"{stage['status']}, σ0 {stage['sigma0']:.4g}")
        elif kind == "retriangulate":
            text = (f"re-triangulated {stage['triangulated']} of {stage['points']} points ({stage['moved']} moved, "
                    f"inlier bound {stage['inlier_bound_px']:.3g} px)")
        elif kind == "readmit":
            text = f"re-admitted {stage['observations']} image points of {stage['points']} points"
        else:
            continue
        lines.append(f"  round {stage.get('round', '')}: {text}")
    if conv.get("excluded_by_reason"):
        lines.append("  excluded: " + ", ".join(f"{n} {why}" for why, n in conv["excluded_by_reason"].items()))
    return lines


def _camera_lines(cameras: list[dict], fits: list[dict]) -> list[str]:
    """One row per adjusted camera: its calibration, the refined values ± σ, flags."""
    if not cameras:
        return []
    fit = {f["camera_id"]: f for f in fits}
    rows = []
    for c in cameras:
        values = "  ".join(f"{n} {c['values'][n]:.6g}±{_fmt(c['std'][n], '.2g')}" for n in c["refined"][:3])
        more = len(c["refined"]) - 3
        flags = [f"|ρ|>0.95: {len(c['high_correlations'])}"] if c["high_correlations"] else []
        insignificant = [t["parameter"] for t in c["significance"]["tests"] if not t["significant"]]
        if insignificant:
            flags.append("not significant: " + ",".join(insignificant))
        if c["camera_id"] in fit:
            flags.append(f"as {fit[c['camera_id']]['model']} (fit {fit[c['camera_id']]['fit_rms_px']:.1e} px)")
        rows.append([str(c["camera_id"]), c["calibration"].split("(")[0].ljust(15),
                     values + (f"  (+{more})" if more > 0 else ""), "; ".join(flags)])
    return ["", _table(["camera", "model", "refined (value ± σ)", "notes"], rows)]


def _control_lines(control: dict) -> list[str]:
    """RMS per axis of control points, exposure priors and check points (control units)."""
    rows = []
    for key, label in (("control_points", "control points"), ("exposure_priors", "exposure priors"),
                       ("check_points", "check points")):
        if key in control:
            rms = control[key]["rms"]
            rows.append([label, str(len(control[key]["points"])), _fmt(rms["x"], ".4f"), _fmt(rms["y"], ".4f"),
                         _fmt(rms["z"], ".4f")])
    if not rows:
        return []
    a = control.get("alignment", {})
    head = f"control frame: similarity from {a.get('from')} (scale {a.get('scale', float('nan')):.6g}, " \
           f"rms {a.get('rms', float('nan')):.3g})" if a else "control frame"
    return ["", head, _table(["residuals (adjusted − given)", "n", "rms x", "rms y", "rms z"], rows)]


def compare_rows(doc: dict) -> list[list[str]]:
    """Rows [figure, colmap-rig, COLMAP, difference] of a compare document, formatted."""
    ours, theirs = doc["colmap_rig"], doc["colmap"]
    rows = []
    for label, key, spec in (("σ0 (unit weight)", "sigma0", ".5f"), ("σ0_px [px]", "sigma0_px", ".5f"),
                             ("RMSRE [px]", "rmsre_px", ".5f"), ("cost ½Σ‖v‖² [px²]", "cost_px2", ".6f"),
                             ("observations behind a camera", "behind_camera", "d"),
                             ("iterations", "iterations", "d"), ("solver wall time [s]", "wall_time_s", ".3f")):
        a, b = ours.get(key), theirs.get(key)
        diff = "-" if a is None or b is None else _fmt(a - b, "+.2e")
        rows.append([label, _fmt(a, spec), _fmt(b, spec), diff])
    return rows


def compare_summary(doc: dict) -> str:
    """The side-by-side table of ``colmap-rig compare`` (colmap-rig vs COLMAP's rig bundle adjustment)."""
    theirs = doc["colmap"]
    c = doc["counts"]
    rows = compare_rows(doc)
    lines = [f"model {doc['model']} · mode {doc['mode']} · ℓ = {c['observations']}, p = {c['parameters']}, "
             f"d = {c['datum_defect']}, r = {c['redundancy']}",
             "", _table(["", "colmap-rig", "COLMAP", "difference"], rows),
             f"COLMAP: {theirs['termination']} ({theirs['linear_solver']})",
             "", _table(["sensor", "ref", 'Δ rotation ["]', "Δ lever arm"],
                        [[s["name"], "*" if s["is_reference"] else "", f"{s['rotation_difference_arcsec']:.4f}",
                          f"{s['lever_arm_difference']:.3e}"] for s in doc["sensors"]]),
             "", doc["definition"]]
    return "\n".join(lines)


def sfm_summary(report: dict) -> str:
    """The SfM stages of ``colmap-rig sfm``: database, the mapper's models, stage times."""
    db = report.get("database", {})
    lines = [f"SfM of {report['num_images']} images ({report['images']}): {db.get('cameras', '-')} cameras, "
             f"{db.get('rigs', '-')} rigs, {db.get('frames', '-')} frames, {db.get('verified_pairs', '-')} verified pairs"
             + (f"; rig extrinsics {report['rig_extrinsics']}" if "rig_extrinsics" in report else "; no rigs in the database")]
    rows = [[str(m["index"]), f"{m['registered_images']}/{report['num_images']}", str(m["frames"]), str(m["points3D"]),
             _fmt(m["mean_reprojection_error_px"], ".3f"),
             "refined" if any(r["model"] == m["index"] for r in report.get("refined", [])) else "-"]
            for m in report.get("models", [])]
    lines += ["", _table(["model", "registered", "frames", "points", "mean reproj. error px", ""], rows)]
    lines.append(f"mapper's final global BA: {report.get('mapper_final_ba', '-')}")
    split = report.get("exposures_split_across_models", {})
    if split:
        shown = ", ".join(f"{frame} in models {'/'.join(map(str, ks))}" for frame, ks in list(split.items())[:3])
        lines.append(f"warning: {len(split)} exposures have heads registered in different models ({shown}"
                     f"{', …' if len(split) > 3 else ''}); each model is adjusted with the heads it has")
    times = report.get("timing_s", {})
    lines.append("time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
    return "\n".join(lines)
