"""Evaluation reports: PNG plots (matplotlib, Agg backend), report.md next to them, self-contained report.html."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from vslam.evaluation.stats import STAT_NAMES

PLOTS = ("top_view", "ape_over_time", "rpe_histogram", "kitti_errors")


def _pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (reports are written on headless machines too)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _plane_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two world axes along which the ground truth extends most (the top view's plane), in index order."""
    extent = np.ptp(positions, axis=0)
    a, b = sorted(np.argsort(extent)[-2:])
    return int(a), int(b)


def plot_top_view(ev, plt, position_covariances: np.ndarray | None = None):
    """Top view: ground truth dashed, aligned estimate coloured by its APE (m); with the estimate's position
    covariances (N, 3, 3) m^2 (its world frame), their 3-sigma ellipses, aligned, at about 25 poses."""
    from matplotlib.collections import LineCollection

    a, b = _plane_axes(ev.gt.positions)
    names = "xyz"
    fig, ax = plt.subplots(figsize=(7, 6))
    g = ev.gt.positions[:, [a, b]]
    e = ev.est_aligned.positions[:, [a, b]]
    ax.plot(g[:, 0], g[:, 1], "--", color="0.45", lw=1.0, label="ground truth")
    segs = np.stack([e[:-1], e[1:]], axis=1)
    lc = LineCollection(segs, cmap="jet", linewidths=1.8)
    lc.set_array(0.5 * (ev.ape[:-1] + ev.ape[1:]))
    ax.add_collection(lc)
    ax.plot(e[0, 0], e[0, 1], "ks", ms=6, label="start")
    if position_covariances is not None and len(position_covariances) == len(e):
        _draw_ellipses(ax, e, position_covariances, ev.alignment, (a, b))
    fig.colorbar(lc, ax=ax, label="APE (m)")
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.legend(loc="best")
    ax.set_title(f"Top view, estimate aligned ({ev.alignment.method}), coloured by APE")
    ax.grid(alpha=0.3)
    return fig


def _draw_ellipses(ax, e: np.ndarray, cov: np.ndarray, alignment, axes: tuple[int, int], n: int = 25) -> None:
    """3-sigma ellipses of position covariances cov (N, 3, 3) m^2 (estimate's world) around the aligned positions
    e (N, 2) in the plane of world axes `axes`, at about n evenly spaced poses."""
    from matplotlib.patches import Ellipse

    R, s = np.asarray(alignment.rotation), float(alignment.scale)
    C = (s * s) * (R @ cov @ R.T)[:, axes][:, :, axes]
    first = True
    for k in np.unique(np.linspace(0, len(e) - 1, n).round().astype(int)):
        w, V = np.linalg.eigh(C[k])
        w = np.maximum(w, 0.0)
        angle = np.degrees(np.arctan2(V[1, 1], V[0, 1]))
        ax.add_patch(Ellipse(tuple(e[k]), 2 * 3 * np.sqrt(w[1]), 2 * 3 * np.sqrt(w[0]), angle=angle, fill=False,
                             color="tab:purple", lw=0.9, label="3-sigma position" if first else None))
        first = False


def _time_axis(ev) -> tuple[np.ndarray, str]:
    """x values and label for plots over the trajectory: seconds from the start, or the frame index."""
    t = ev.gt.timestamps
    if ev.association == "index" and np.array_equal(t, np.arange(len(t), dtype=float)):
        return t, "frame"
    return t - t[0], "time (s)"


def plot_ape_over_time(ev, plt):
    """APE (m) per associated pose against time, with rmse, mean and median lines."""
    x, label = _time_axis(ev)
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.plot(x, ev.ape, color="tab:blue", lw=1.0, label="APE")
    rmse = float(np.sqrt(np.mean(ev.ape**2)))
    lines = ((rmse, "rmse", "-"), (np.mean(ev.ape), "mean", "--"), (np.median(ev.ape), "median", ":"))
    for value, name, style in lines:
        ax.axhline(value, color="tab:red", ls=style, lw=1.0, label=f"{name} {value:.3f} m")
    ax.set_xlabel(label)
    ax.set_ylabel("APE (m)")
    ax.set_title("Absolute position error over the trajectory")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_rpe_histogram(ev, plt):
    """Histograms of the RPE translation (m) and rotation (deg) parts."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    unit = "frames" if ev.settings["delta_unit"] == "frames" else "m"
    axes[0].hist(ev.rpe_trans, bins=40, color="tab:blue", alpha=0.85)
    axes[0].set_xlabel("RPE translation (m)")
    axes[1].hist(ev.rpe_rot_deg, bins=40, color="tab:orange", alpha=0.85)
    axes[1].set_xlabel("RPE rotation (deg)")
    for ax in axes:
        ax.set_ylabel("pairs")
        ax.grid(alpha=0.3)
    fig.suptitle(f"RPE over delta = {ev.settings['delta']} {unit}, {len(ev.rpe_pairs)} pairs")
    fig.tight_layout()
    return fig


def plot_kitti_errors(ev, plt):
    """KITTI devkit errors against segment length: translation (%) and rotation (deg/100 m)."""
    per = ev.kitti["per_length"]
    lengths = np.array([float(k) for k in per])
    t = np.array([v["t_err_percent"] for v in per.values()])
    r = np.array([v["r_err_deg_per_100m"] for v in per.values()])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    axes[0].plot(lengths, t, "s-", color="tab:blue")
    axes[0].set_ylabel("translation error (%)")
    axes[1].plot(lengths, r, "s-", color="tab:orange")
    axes[1].set_ylabel("rotation error (deg / 100 m)")
    for ax in axes:
        ax.set_xlabel("segment length (m)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"KITTI metric: {ev.kitti['t_err_percent']:.4f} %, {ev.kitti['r_err_deg_per_100m']:.4f} deg/100 m "
        f"({ev.kitti['n_segments']} segments)"
    )
    fig.tight_layout()
    return fig


def render_plots(ev, position_covariances: np.ndarray | None = None) -> dict[str, bytes]:
    """PNG bytes of every plot that applies to this evaluation, by name (3-sigma ellipses of the estimate's
    position covariances (N, 3, 3) m^2 on the top view when given)."""
    plt = _pyplot()
    makers = {
        "top_view": lambda ev, plt: plot_top_view(ev, plt, position_covariances),
        "ape_over_time": plot_ape_over_time,
        "rpe_histogram": plot_rpe_histogram,
    }
    if ev.kitti is not None and ev.kitti["per_length"]:
        makers["kitti_errors"] = plot_kitti_errors
    out = {}
    for name, make in makers.items():
        fig = make(ev, plt)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        plt.close(fig)
        out[name] = buf.getvalue()
    return out


def _stats_rows(metrics: dict) -> list[tuple[str, dict]]:
    """(label, stats dict) rows for the statistics table."""
    rows = [("APE translation (m)", metrics["ape"])]
    if "ape_rotation_deg" in metrics:
        rows.append(("APE rotation (deg)", metrics["ape_rotation_deg"]))
    rows.append(("RPE translation (m)", metrics["rpe"]["translation"]))
    rows.append(("RPE rotation (deg)", metrics["rpe"]["rotation_deg"]))
    return rows


def _context_lines(metrics: dict) -> list[str]:
    """Short human-readable lines on association, alignment and RPE settings."""
    a = metrics.get("association", {})
    al = metrics.get("alignment", {})
    r = metrics["rpe"]
    lines = [
        f"association: {a.get('method')} ({a.get('n_matched')} pairs of {a.get('n_gt')} ground-truth and "
        f"{a.get('n_est')} estimated poses)",
        f"alignment: {al.get('method')}, scale {al.get('scale', 1.0):.6f}",
        f"RPE: delta {r.get('delta')} {r.get('delta_unit')}, {'all' if r.get('all_pairs') else 'consecutive'} pairs "
        f"chosen on the {r.get('pairs_from')}, {r.get('n_pairs')} pairs",
    ]
    if "path_length_m" in metrics:
        lines.append(f"ground-truth path length: {metrics['path_length_m']['ground_truth']:.1f} m")
    if "ground_truth_scatter_m" in metrics:
        lines.append(f"ground truth's own per-frame scatter about a smooth motion: "
                     f"{metrics['ground_truth_scatter_m']:.4f} m (about the APE RMSE of a perfect estimate)")
    lines.extend(metrics.get("notes", []))
    return lines


def format_summary(metrics: dict) -> str:
    """A few lines for the terminal: APE, RPE and KITTI headline numbers."""
    ape, rpe = metrics["ape"], metrics["rpe"]
    al = metrics.get("alignment", {}).get("method", "?")
    lines = [
        f"APE ({al}):   rmse {ape['rmse']:.6f} m   mean {ape['mean']:.6f} m   median {ape['median']:.6f} m   "
        f"max {ape['max']:.6f} m",
    ]
    if "ape_rotation_deg" in metrics:
        lines.append(f"APE rotation: rmse {metrics['ape_rotation_deg']['rmse']:.6f} deg")
    lines.append(
        f"RPE (delta {rpe.get('delta')} {rpe.get('delta_unit')}, {rpe.get('n_pairs')} pairs): translation rmse "
        f"{rpe['translation']['rmse']:.6f} m, rotation rmse {rpe['rotation_deg']['rmse']:.6f} deg"
    )
    if "kitti" in metrics:
        k = metrics["kitti"]
        lines.append(
            f"KITTI:        {k['t_err_percent']:.4f} %   {k['r_err_deg_per_100m']:.4f} deg/100 m "
            f"({k['n_segments']} segments)"
        )
    return "\n".join(lines)


def _markdown(metrics: dict, images: dict[str, str], title: str) -> str:
    """report.md text; images maps plot name to its file name."""
    out = [f"# {title}", ""]
    out += [f"- {line}" for line in _context_lines(metrics)]
    out += ["", "## Statistics", "", "| metric | " + " | ".join(STAT_NAMES) + " |"]
    out.append("|---" * (len(STAT_NAMES) + 1) + "|")
    for label, st in _stats_rows(metrics):
        out.append(f"| {label} | " + " | ".join(f"{st[k]:.6g}" for k in STAT_NAMES) + " |")
    if "kitti" in metrics:
        k = metrics["kitti"]
        out += [
            "",
            "## KITTI odometry metric (devkit)",
            "",
            f"Translation error **{k['t_err_percent']:.4f} %**, rotation error **{k['r_err_deg_per_100m']:.4f} "
            f"deg/100 m**, averaged over {k['n_segments']} segments.",
            "",
            "| segment length (m) | segments | translation (%) | rotation (deg/100 m) |",
            "|---|---|---|---|",
        ]
        for length, v in k["per_length"].items():
            out.append(f"| {length} | {v['n_segments']} | {v['t_err_percent']:.4f} | {v['r_err_deg_per_100m']:.4f} |")
    out += ["", "## Plots", ""]
    for name, file in images.items():
        out += [f"![{name.replace('_', ' ')}]({file})", ""]
    return "\n".join(out)


PAGE_STYLE = ("body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}"
              "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 8px;text-align:right}"
              "th:first-child,td:first-child{text-align:left}img{max-width:100%;display:block;margin:1em 0}")


def png_img(name: str, png: bytes) -> str:
    """An <img> element embedding PNG bytes as base64 (no external resource)."""
    b64 = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(name)}" src="data:image/png;base64,{b64}">'


def html_sections(metrics: dict, pngs: dict[str, bytes], heading: str = "h2") -> list[str]:
    """The evaluation's HTML body parts (context list, statistics, KITTI metric, embedded plots); `heading` is the
    tag of its section titles, so a page that nests them one level down (the run report) can pass h3."""
    esc = html.escape
    h = heading
    parts = [
        "<ul>" + "".join(f"<li>{esc(line)}</li>" for line in _context_lines(metrics)) + "</ul>",
        f"<{h}>Statistics</{h}><table><tr><th>metric</th>" + "".join(f"<th>{k}</th>" for k in STAT_NAMES) + "</tr>",
    ]
    for label, st in _stats_rows(metrics):
        parts.append(f"<tr><td>{esc(label)}</td>" + "".join(f"<td>{st[k]:.6g}</td>" for k in STAT_NAMES) + "</tr>")
    parts.append("</table>")
    if "kitti" in metrics:
        k = metrics["kitti"]
        parts.append(
            f"<{h}>KITTI odometry metric (devkit)</{h}><p>Translation error <b>{k['t_err_percent']:.4f} %</b>, "
            f"rotation error <b>{k['r_err_deg_per_100m']:.4f} deg/100 m</b>, averaged over {k['n_segments']} "
            "segments.</p><table><tr><th>segment length (m)</th><th>segments</th><th>translation (%)</th>"
            "<th>rotation (deg/100 m)</th></tr>"
        )
        for length, v in k["per_length"].items():
            parts.append(
                f"<tr><td>{length}</td><td>{v['n_segments']}</td><td>{v['t_err_percent']:.4f}</td>"
                f"<td>{v['r_err_deg_per_100m']:.4f}</td></tr>"
            )
        parts.append("</table>")
    parts.append(f"<{h}>Plots</{h}>")
    for name, png in pngs.items():
        parts.append(png_img(name, png))
    return parts


def _html(metrics: dict, pngs: dict[str, bytes], title: str) -> str:
    """report.html text with every plot embedded as a base64 PNG (one file, no external resources)."""
    esc = html.escape
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{esc(title)}</title>",
        f"<style>{PAGE_STYLE}</style>",
        "</head><body>",
        f"<h1>{esc(title)}</h1>",
        *html_sections(metrics, pngs),
    ]
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_report(out_dir: Path, ev, metrics: dict, title: str = "Trajectory evaluation",
                 position_covariances: np.ndarray | None = None) -> dict[str, Path]:
    """Write the plot PNGs, report.md (linking them) and report.html (embedding them) into out_dir; with
    `position_covariances` (N, 3, 3) m^2 of the estimate, 3-sigma ellipses on the top view."""
    out_dir = Path(out_dir)
    pngs = render_plots(ev, position_covariances)
    paths: dict[str, Path] = {}
    for name, png in pngs.items():
        p = out_dir / f"{name}.png"
        p.write_bytes(png)
        paths[name] = p
    paths["report_md"] = out_dir / "report.md"
    paths["report_md"].write_text(_markdown(metrics, {n: f"{n}.png" for n in pngs}, title) + "\n")
    paths["report_html"] = out_dir / "report.html"
    paths["report_html"].write_text(_html(metrics, pngs, title))
    return paths
