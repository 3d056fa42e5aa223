"""The marker-set comparison: one take, a full set and its subset, side by side.

The paper captured its 72-marker set and the vendor's 30-marker set in one take (the
larger contains the smaller) but could not finish comparing the two skeletons. This
module makes that comparison a reproducible report: both skeletons are calibrated on
the same static trial and solved on the same dynamic trial, and the report gives the
joint count, the distance between the two sets' joint centres, the marker
reconstruction error, the range of motion of each spine segment, the hip displacement,
and how many gaps each set could fill by the three-neighbour rule. Output: a Markdown
and an HTML table and PNG plots in ``out_dir``; the numbers are returned as a dict.
A set that declares ``trial_calibration`` (Plug-in Gait, CMU; not dense72 or core30)
refits its calibration on the dynamic trial before solving, so its marker error is
measured on the frames it was fitted to.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

import numpy as np

from schemas.capture import Capture
from schemas.errors import InputFileError
from schemas.markerset import MarkerSet, available_markersets, load_markerset
from schemas.motion import MotionResult
from tasks.gapfill import find_gaps, rigid_triplets
from tasks.ik import predicted_markers, solve_motion
from tasks.ingest import read_c3d
from tasks.kinematics import compose_rotations, quaternions_to_matrices
from tasks.skeleton import (
    SkeletonCalibration,
    calibrate_skeleton,
    select_markers,
    subject_measurements,
)

SPINE_JOINTS = ("lumbosacral", "thoracolumbar", "midthoracic", "upperthoracic", "cervicothoracic", "craniovertebral")


class CompareInputError(InputFileError):
    """A take the comparison cannot use (e.g. it lacks the full marker set's labels)."""

    kind = "compare-input"


def check_compare_inputs(static_path: str | Path, dynamic_path: str | Path, *, full: str = "dense72",
                         subset: str = "core30") -> None:
    """Refuse, before any solving, inputs the comparison cannot use.

    Raises ``KeyError`` for an unknown marker set, :class:`CompareInputError` naming
    the file when a trial lacks labels of either set (a Plug-in Gait take given to the
    dense72 comparison, say), and the reader's typed error when a file cannot be read.
    """
    for name in (full, subset):
        if name not in available_markersets():
            raise KeyError(f"unknown marker set {name!r}; known: {', '.join(available_markersets())}")
    wanted = list(dict.fromkeys([*load_markerset(full).labels, *load_markerset(subset).labels]))
    for path in (static_path, dynamic_path):
        labels = set(read_c3d(path).labels)
        lacking = [label for label in wanted if label not in labels]
        if lacking:
            shown = ", ".join(lacking[:6]) + (", ..." if len(lacking) > 6 else "")
            raise CompareInputError(path, f"lacks {len(lacking)} of the {len(wanted)} labels of {full} and "
                                          f"{subset} ({shown}); the comparison needs a take labelled with "
                                          "both sets (choose them with --full and --subset)")


def compare_markersets(
    static_path: str | Path,
    dynamic_path: str | Path,
    out_dir: str | Path,
    *,
    full: str = "dense72",
    subset: str = "core30",
) -> dict[str, Any]:
    """Compare two marker sets on one static + dynamic pair; write the report.

    Both C3D files must carry the full set's labels (the subset's are among them).
    Returns a JSON-serialisable dict (metres, degrees) and writes ``compare.md``,
    ``compare.html``, ``compare.json`` and ``*.png`` into ``out_dir``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    static = read_c3d(static_path)
    dynamic = read_c3d(dynamic_path)
    sets = {name: load_markerset(name) for name in (full, subset)}
    solved = {name: _solve(ms, static, dynamic) for name, ms in sets.items()}
    numbers = comparison_numbers(sets, solved, dynamic, full=full, subset=subset)
    numbers["inputs"] = {"static": str(static_path), "dynamic": str(dynamic_path),
                         "static_sha256": static.source_sha256, "dynamic_sha256": dynamic.source_sha256}
    plots = _plots(out, solved, numbers, full=full, subset=subset)
    numbers["plots"] = plots
    (out / "compare.json").write_text(json.dumps(numbers, indent=2, sort_keys=True), encoding="utf-8")
    (out / "compare.md").write_text(markdown_report(numbers), encoding="utf-8")
    (out / "compare.html").write_text(html_report(numbers), encoding="utf-8")
    return numbers


def _solve(ms: MarkerSet, static: Capture, dynamic: Capture) -> tuple[SkeletonCalibration, MotionResult]:
    calibration = calibrate_skeleton(
        np.asarray(static.positions), static.labels, ms,
        static_origin=np.asarray(static.origin), measurements=subject_measurements(static.parameters),
    )
    result = solve_motion(
        np.asarray(dynamic.positions), dynamic.labels, calibration, rate=dynamic.rate,
        origin=np.asarray(dynamic.origin), first_frame=dynamic.first_frame, markerset=ms,
    )
    return calibration, result


def _stats(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def marker_errors(calibration: SkeletonCalibration, result: MotionResult, capture: Capture) -> np.ndarray:
    """``(F, M)`` metres: predicted minus measured marker distance, NaN where a sample
    is not a measurement.

    A result solved with a calibration refitted on the trial carries that calibration;
    the markers are predicted from it, as the solver did, not from the static one.
    """
    refitted = (result.parameters or {}).get("trial_calibration", {}).get("calibration")
    if refitted is not None:
        calibration = SkeletonCalibration.from_dict(refitted)
    world_r = compose_rotations(quaternions_to_matrices(result.local_rotations), result.skeleton.parents)
    predicted = predicted_markers(calibration, result.world_positions, world_r)
    measured, codes = select_markers(np.asarray(capture.positions), capture.labels,
                                     calibration.marker_labels, np.asarray(capture.origin))
    err = np.linalg.norm(predicted - measured, axis=2)
    return np.where(codes == 0, err, np.nan)


def gap_counts(ms: MarkerSet, capture: Capture) -> dict[str, int]:
    """Gaps in the set's markers and how many the three-neighbour rule could fill.

    ``by_segment``: three other markers of the same segment (the definition's rigid
    neighbours) measured throughout the gap and its edge frames. ``by_rigidity``: the
    gap filler's own choice (``tasks.gapfill.rigid_triplets``): a non-collinear triplet
    among neighbours whose distance to the marker varied by at most the rigid fills'
    default over the trial.
    """
    markers, codes = select_markers(np.asarray(capture.positions), capture.labels, ms.labels,
                                    np.asarray(capture.origin))
    present = ~np.isnan(markers).all(axis=(0, 2))
    measured = codes == 0
    gaps = [g for g in find_gaps(~measured) if present[g.marker]]
    segment_of = np.array([m.segment for m in ms.markers])
    by_segment = 0
    for gap in gaps:
        visible = measured[gap.with_edge_frames].all(axis=0)
        mates = (segment_of == segment_of[gap.marker]) & visible
        mates[gap.marker] = False
        by_segment += int(mates.sum() >= 3)
    by_rigidity = sum(trio is not None for trio in rigid_triplets(markers, measured, gaps))
    return {"gaps": len(gaps), "fillable_by_segment": by_segment, "fillable_by_rigidity": by_rigidity,
            "markers_absent": int((~present).sum())}


def comparison_numbers(
    sets: dict[str, MarkerSet],
    solved: dict[str, tuple[SkeletonCalibration, MotionResult]],
    dynamic: Capture,
    *,
    full: str,
    subset: str,
) -> dict[str, Any]:
    """The comparison's numbers from two solved sets (metres, degrees)."""
    res_full, res_sub = solved[full][1], solved[subset][1]
    common = [n for n in res_full.skeleton.joint_names if n in res_sub.skeleton.joint_names]
    joint_diff = {}
    for name in common:
        d = np.linalg.norm(res_full.world_positions[:, res_full.skeleton.index(name)]
                           - res_sub.world_positions[:, res_sub.skeleton.index(name)], axis=1)
        joint_diff[name] = _stats(d)
    all_diff = np.concatenate([
        np.linalg.norm(res_full.world_positions[:, res_full.skeleton.index(n)]
                       - res_sub.world_positions[:, res_sub.skeleton.index(n)], axis=1) for n in common
    ]) if common else np.array([])

    shared_markers = [lab for lab in sets[subset].labels if lab in sets[full].labels]
    per_set: dict[str, Any] = {}
    for name, (calibration, result) in solved.items():
        err = marker_errors(calibration, result, dynamic)
        on_shared = err[:, [calibration.marker_labels.index(lab) for lab in shared_markers]]
        with np.errstate(invalid="ignore"):
            rms_shared = np.sqrt(np.nanmean(on_shared**2, axis=1))
        spine = {}
        for joint in SPINE_JOINTS:
            if joint in result.skeleton.joint_names:
                e = result.euler_deg[:, result.skeleton.index(joint)]
                with np.errstate(invalid="ignore"):
                    rom = np.nanmax(e, axis=0) - np.nanmin(e, axis=0)
                spine[joint] = {"order": result.skeleton.rotation_orders[result.skeleton.index(joint)],
                                "range_deg": [float(v) for v in rom]}
        per_set[name] = {
            "joint_count": result.skeleton.n_joints,
            "marker_count": len(calibration.marker_labels),
            "marker_rms": _stats(result.marker_rms),
            "marker_rms_overall": float(np.sqrt(np.nanmean(result.marker_rms**2))),
            "marker_rms_shared_markers": _stats(rms_shared),
            "spine_range_of_motion": spine,
            "hip_displacement": {"left": _stats(result.hip_displacement[:, 0]),
                                 "right": _stats(result.hip_displacement[:, 1])},
            "hip_target_from_capsule": result.parameters["hip_target_from_capsule"],
            "joints_unsolved_fraction": float((result.joint_origin == 255).mean()),
            "gaps": gap_counts(sets[name], dynamic),
        }
    return {
        "full": full,
        "subset": subset,
        "frames": int(dynamic.n_frames),
        "rate": float(dynamic.rate),
        "common_joints": common,
        "shared_markers": shared_markers,
        "joint_centre_difference": joint_diff,
        "joint_centre_difference_all": _stats(all_diff),
        "sets": per_set,
    }


def _mm(v: float) -> str:
    return "n/a" if not np.isfinite(v) else f"{1000 * v:.1f}"


def _rows(numbers: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    full, subset = numbers["full"], numbers["subset"]
    a, b = numbers["sets"][full], numbers["sets"][subset]
    header = ["quantity", full, subset]
    rows = [
        ["joints", str(a["joint_count"]), str(b["joint_count"])],
        ["markers", str(a["marker_count"]), str(b["marker_count"])],
        ["marker RMS, median / p95 (mm)",
         f"{_mm(a['marker_rms']['median'])} / {_mm(a['marker_rms']['p95'])}",
         f"{_mm(b['marker_rms']['median'])} / {_mm(b['marker_rms']['p95'])}"],
        [f"marker RMS on the {len(numbers['shared_markers'])} shared markers, median (mm)",
         _mm(a["marker_rms_shared_markers"]["median"]), _mm(b["marker_rms_shared_markers"]["median"])],
    ]
    for side in ("left", "right"):
        rows.append([f"hip displacement {side}, median / max (mm)",
                     f"{_mm(a['hip_displacement'][side]['median'])} / {_mm(a['hip_displacement'][side]['max'])}",
                     f"{_mm(b['hip_displacement'][side]['median'])} / {_mm(b['hip_displacement'][side]['max'])}"])
    rows.append(["gaps / fillable by three same-segment neighbours / by rigid triplet",
                 "{gaps} / {fillable_by_segment} / {fillable_by_rigidity}".format(**a["gaps"]),
                 "{gaps} / {fillable_by_segment} / {fillable_by_rigidity}".format(**b["gaps"])])
    for joint in SPINE_JOINTS:
        cells = []
        for s in (a, b):
            rom = s["spine_range_of_motion"].get(joint)
            cells.append("-" if rom is None else rom["order"] + " " + " / ".join(f"{v:.0f}" for v in rom["range_deg"]))
        rows.append([f"range of motion {joint} (deg, e1 / e2 / e3)", *cells])
    diff = numbers["joint_centre_difference_all"]
    rows.append(["joint-centre difference, all common joints, median / p95 (mm)",
                 f"{_mm(diff['median'])} / {_mm(diff['p95'])}", ""])
    return header, rows


def markdown_report(numbers: dict[str, Any]) -> str:
    """The comparison as Markdown: the summary table and the per-joint differences."""
    header, rows = _rows(numbers)
    lines = [f"# Marker sets compared: {numbers['full']} and {numbers['subset']}", "",
             f"Dynamic trial: {numbers['frames']} frames at {numbers['rate']:g} Hz.", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    lines += ["", "## Joint-centre difference per joint (mm)", "", "| joint | median | p95 | max |",
              "|---|---|---|---|"]
    for name, s in numbers["joint_centre_difference"].items():
        lines.append(f"| {name} | {_mm(s['median'])} | {_mm(s['p95'])} | {_mm(s['max'])} |")
    lines += ["", *[f"![{p}]({p})" for p in numbers.get("plots", [])], ""]
    return "\n".join(lines)


def html_report(numbers: dict[str, Any]) -> str:
    """The same table as a standalone HTML page."""
    header, rows = _rows(numbers)
    esc = html.escape
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in r) + "</tr>" for r in rows)
    per_joint = "".join(
        f"<tr><td>{esc(n)}</td><td>{_mm(s['median'])}</td><td>{_mm(s['p95'])}</td><td>{_mm(s['max'])}</td></tr>"
        for n, s in numbers["joint_centre_difference"].items()
    )
    images = "".join(f'<p><img src="{esc(p)}" alt="{esc(p)}"></p>' for p in numbers.get("plots", []))
    title = esc(f"Marker sets compared: {numbers['full']} and {numbers['subset']}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{title}</title></head><body>"
            f"<h1>{title}</h1><table border='1'><tr>{head}</tr>{body}</table>"
            f"<h2>Joint-centre difference per joint (mm)</h2><table border='1'>"
            f"<tr><th>joint</th><th>median</th><th>p95</th><th>max</th></tr>{per_joint}</table>"
            f"{images}</body></html>")


def _plots(
    out: Path, solved: dict[str, tuple[SkeletonCalibration, MotionResult]], numbers: dict[str, Any],
    *, full: str, subset: str,
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names: list[str] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        names.append(name)

    fig, ax = plt.subplots(figsize=(8, 4))
    joints = list(numbers["joint_centre_difference"])
    ax.bar(joints, [1000 * numbers["joint_centre_difference"][j]["median"] for j in joints], label="median")
    ax.plot(joints, [1000 * numbers["joint_centre_difference"][j]["p95"] for j in joints], "k.", label="p95")
    ax.set_ylabel("mm")
    ax.set_title(f"Joint-centre difference, {full} vs {subset}")
    ax.tick_params(axis="x", rotation=60)
    ax.legend()
    save(fig, "joint_centre_difference.png")

    fig, ax = plt.subplots(figsize=(8, 3))
    for name, (_, result) in solved.items():
        ax.plot(result.times, 1000 * result.marker_rms, label=name)
    ax.set_xlabel("s")
    ax.set_ylabel("marker RMS, mm")
    ax.legend()
    save(fig, "marker_rms.png")

    fig, ax = plt.subplots(figsize=(8, 3))
    for name, (_, result) in solved.items():
        for side, style in ((0, "-"), (1, "--")):
            ax.plot(result.times, 1000 * result.hip_displacement[:, side], style,
                    label=f"{name} {'left' if side == 0 else 'right'}")
    ax.set_xlabel("s")
    ax.set_ylabel("hip displacement, mm")
    ax.legend(fontsize=7)
    save(fig, "hip_displacement.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.4
    for k, name in enumerate((full, subset)):
        spine = numbers["sets"][name]["spine_range_of_motion"]
        xs = [SPINE_JOINTS.index(j) + (k - 0.5) * width for j in spine]
        ax.bar(xs, [max(v["range_deg"]) for v in spine.values()], width=width, label=name)
    ax.set_xticks(range(len(SPINE_JOINTS)))
    ax.set_xticklabels(SPINE_JOINTS, rotation=30)
    ax.set_ylabel("largest range of motion, deg")
    ax.legend()
    save(fig, "spine_range_of_motion.png")
    return names
