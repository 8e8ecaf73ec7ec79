"""report.html of a run, with or without ground truth: one self-contained page (PNG figures embedded) that answers
"did it track, where did it close loops, how fast": summary, top view, per-frame plots, loop edges, the dense mesh
when one was made, and the evaluator's section when the run had ground truth. Built from the run folder alone, so
`vslam report RUN_DIR` rebuilds it."""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from vslam.evaluation.report import PAGE_STYLE, PLOTS, html_sections, png_img
from vslam.viz.run_files import RunFiles, read_run
from vslam.viz.run_plots import plot_per_frame, plot_top_view, png_bytes, pyplot

MESH_VIEW = "mesh_view.png"  # written by `vslam mesh` (the rendered dense mesh), embedded when present
DENSE_JSON = "dense.json"


def _verdict(run: RunFiles) -> list[str]:
    """Plain-language answers at the top of the page: tracking health, loops, speed."""
    s, f = run.summary, run.frames
    n = int(s.get("frames", len(f["frame"])))
    lost, skipped = int(s.get("n_lost", 0)), int(s.get("n_skipped", 0))
    out = []
    if s.get("interrupted") or s.get("stopped"):
        out.append(f"The run ended early ({s.get('signal') or s.get('stopped')}); the outputs cover {n} frames.")
    if lost == 0 and skipped == 0:
        out.append(f"Tracking held on every one of the {n} frames.")
    else:
        share = 100.0 * (lost + skipped) / max(n, 1)
        out.append(f"Tracking failed on {lost} frames and {skipped} were skipped as damaged ({share:.1f} % of {n}); "
                   "their poses come from the constant-velocity model (marked in the plots).")
    loops = s.get("loops", [])
    kept = sum(1 for lp in loops if lp["weight"] >= run.accept_weight)
    if loops:
        out.append(f"{len(loops)} loop edges closed, {kept} kept by the robust kernel, {len(loops) - kept} rejected "
                   "(green and red in the top view).")
    elif run.config.get("run", {}).get("loop_closure", True):
        out.append("No loop was closed (no verified revisit of an earlier place).")
    else:
        out.append("Loop closure was off (--no-loop).")
    fps = float(s.get("fps", 0.0))
    out.append(f"Speed: {float(s.get('median_ms', 0.0)):.1f} ms per frame (median), {fps:.1f} frames per second "
               "over the whole run.")
    return out


def _summary_rows(run: RunFiles) -> list[tuple[str, str]]:
    """(label, value) rows of the summary table."""
    s, t = run.summary, run.timing
    n = int(s.get("frames", 0))
    fps = float(s.get("fps", 0.0))
    seq = s.get("sequence", {})
    loop_t = t.get("loop_closing", {})
    n_loops = int(s.get("n_loops", 0))
    dropped = int(loop_t.get("unconfirmed_loops", 0))
    rows = []
    if seq:
        rows.append(("sequence", f"{seq.get('path')} ({seq.get('format')})"))
        cam = seq.get("camera", {})
        if cam:
            rows.append(("camera", f"{cam.get('width')}x{cam.get('height')} px, fx {cam.get('fx'):.1f} px, baseline "
                                   f"{cam.get('baseline'):.3f} m"))
    rows += [
        ("frames", str(n)),
        ("keyframes", f"{s.get('keyframes', 0)} ({100.0 * s.get('keyframes', 0) / max(n, 1):.0f} % of the frames)"),
        ("lost frames", f"{s.get('n_lost', 0)}" + (f": {_ranges(s.get('lost_frames', []))}" if s.get("lost_frames")
                                                  else "")),
        ("skipped (damaged) frames", f"{s.get('n_skipped', 0)}" + (
            f": {_ranges([d['frame'] for d in s.get('skipped_frames', [])])}" if s.get("skipped_frames") else "")),
        ("loops verified by the detector", f"{n_loops + dropped}"),
        ("loops confirmed by consecutive keyframes (in the pose graph)",
         f"{n_loops} in {loop_t.get('loop_events', 0)} events ({dropped} unconfirmed, dropped)"),
        ("loop edges kept by the robust kernel", f"{s.get('n_loops_accepted', 0)} of {n_loops}"),
        ("pose-graph optimisations", str(loop_t.get("optimizations", 0))),
    ]
    off = s.get("disparity_offset", {})
    if off.get("sigma_px") is not None:
        rows.append(("disparity offset", f"{off['delta_px']:+.3f} +- {off['sigma_px']:.3f} px, self-calibrated and "
                                         f"applied ({len(off.get('windows', []))} windows)"))
    elif off.get("windows"):
        d = [w["delta_px"] for w in off["windows"]]
        rows.append(("disparity offset", f"not applied (windows read {min(d):+.3f} .. {max(d):+.3f} px)"))
    rows += [
        ("time per frame", f"median {s.get('median_ms', 0.0):.1f} ms, mean {t.get('frame', {}).get('mean_ms', 0.0):.1f}"
                           " ms"),
        ("run time", f"{n / fps:.1f} s ({fps:.1f} frames/s)" if fps > 0 else "-"),
    ]
    if "loop_closing" in t:
        rows.append(("loop closing per keyframe (main thread)", f"median {loop_t['keyframe_median_ms']:.1f} ms, max "
                                                                 f"{loop_t['keyframe_max_ms']:.0f} ms"))
    if len(run.frames["rss_mb"]):
        rows.append(("resident memory", f"{run.frames['rss_mb'].max():.0f} MB at most"))
    rows.append(("map points (map.ply)", str(len(run.map_points))))
    path = np.linalg.norm(np.diff(run.positions, axis=0), axis=1).sum() if len(run.positions) > 1 else 0.0
    rows.append(("path length (estimate)", f"{path:.1f} m"))
    for key, label in (("ape_se3_rmse_m", "APE SE(3) RMSE"), ("ape_sim3_rmse_m", "APE Sim(3) RMSE")):
        if s.get(key) is not None:
            rows.append((label, f"{s[key]:.4f} m"))
    return rows


def _ranges(frames: list[int]) -> str:
    """Frame indices as compact ranges: [1, 2, 3, 7] -> '1-3, 7' (at most 12 ranges shown)."""
    if not frames:
        return ""
    f = sorted(int(v) for v in frames)
    runs, start, prev = [], f[0], f[0]
    for v in f[1:]:
        if v != prev + 1:
            runs.append((start, prev))
            start = v
        prev = v
    runs.append((start, prev))
    text = [f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:12]]
    return ", ".join(text) + (f", ... ({len(runs) - 12} more)" if len(runs) > 12 else "")


def _table(rows: list[tuple[str, str]]) -> str:
    """A two-column HTML table."""
    esc = html.escape
    return "<table>" + "".join(f"<tr><td>{esc(a)}</td><td>{esc(b)}</td></tr>" for a, b in rows) + "</table>"


def _loop_table(run: RunFiles) -> str:
    """Loop edges: keyframes, frames, inliers, BoW score, final weight, kept or rejected."""
    loops = run.summary.get("loops", [])
    if not loops:
        return ""
    head = "<tr><th>keyframes</th><th>frames</th><th>inliers</th><th>BoW score</th><th>weight</th><th></th></tr>"
    body = "".join(
        f"<tr><td>{lp['kf_i']} - {lp['kf_j']}</td><td>{lp['frame_i']} - {lp['frame_j']}</td><td>{lp['inliers']}</td>"
        f"<td>{lp['score']:.3f}</td><td>{lp['weight']:.3f}</td>"
        f"<td>{'kept' if lp['weight'] >= run.accept_weight else 'rejected'}</td></tr>" for lp in loops[:200])
    more = f"<p>... and {len(loops) - 200} more (summary.json lists them all).</p>" if len(loops) > 200 else ""
    return f"<h2>Loop edges</h2><table>{head}{body}</table>{more}"


def _dense_section(out: Path) -> str:
    """The dense mesh's picture and figures, when `vslam mesh` (or --dense) made one."""
    if not (out / MESH_VIEW).is_file():
        return ""
    parts = ["<h2>Dense mesh</h2>"]
    if (out / DENSE_JSON).is_file():
        d = json.loads((out / DENSE_JSON).read_text())
        rows = [("keyframes integrated", str(d.get("keyframes"))), ("matcher", str(d.get("matcher"))),
                ("mesh", f"{d.get('vertices')} vertices, {d.get('triangles')} triangles (mesh.ply)"),
                ("dense points", f"{d.get('dense_points')} (dense_points.ply)"),
                ("voxel", f"{d.get('voxel_m')} m"), ("time", f"{d.get('seconds_per_keyframe', 0):.2f} s per keyframe")]
        parts.append(_table(rows))
    parts.append(png_img("dense mesh", (out / MESH_VIEW).read_bytes()))
    return "".join(parts)


def _evaluation_section(out: Path) -> str:
    """The evaluator's section (statistics, KITTI metric, its plots) when the run had ground truth."""
    if not (out / "metrics.json").is_file():
        return ""
    metrics = json.loads((out / "metrics.json").read_text())
    pngs = {name: (out / f"{name}.png").read_bytes() for name in PLOTS if (out / f"{name}.png").is_file()}
    return "<h2>Evaluation against the ground truth</h2>" + "\n".join(html_sections(metrics, pngs, heading="h3"))


def run_report_html(run: RunFiles) -> str:
    """The whole report page as text."""
    esc = html.escape
    plt = pyplot()
    top = png_bytes(plot_top_view(run, plt), plt)
    per_frame = png_bytes(plot_per_frame(run, plt), plt)
    name = Path(run.summary.get("sequence", {}).get("path") or run.out_dir).name
    title = f"vslam run: {name}"
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<link rel="icon" href="data:,">',  # no favicon request (a file:// page would log its failure)
        f"<title>{esc(title)}</title>",
        f"<style>{PAGE_STYLE}</style>",
        "</head><body>",
        f"<h1>{esc(title)}</h1>",
        "<ul>" + "".join(f"<li>{esc(line)}</li>" for line in _verdict(run)) + "</ul>",
        "<h2>Summary</h2>", _table(_summary_rows(run)),
        "<h2>Top view</h2>", png_img("top view", top),
        "<h2>Per frame</h2>", png_img("per frame", per_frame),
        _loop_table(run),
        _dense_section(run.out_dir),
        _evaluation_section(run.out_dir),
        f"<p>Files: {esc(', '.join(sorted(p.name for p in run.out_dir.iterdir() if not p.name.startswith('.'))))}"
        "</p>",
        "</body></html>",
    ]
    return "\n".join(p for p in parts if p) + "\n"


def write_run_report(out_dir: str | Path) -> Path:
    """Write report.html into the run folder `out_dir` from its files (atomically); returns its path."""
    from vslam.outputs import write_text_atomic

    run = read_run(out_dir)
    return write_text_atomic(Path(out_dir) / "report.html", run_report_html(run))
