"""The leaderboard of a batch (or of any run folders): a row per configuration x sequence with APE SE(3) / Sim(3),
RPE, the KITTI metric, lost frames, ms per frame and loops, read from what each run wrote (metrics.json,
metrics_sim3.json, summary.json, timing.json), and a row per peer's trajectory, evaluated by the same evaluator
(`evaluate_peers`, into OUT/peers/<peer>/<sequence>/). Written as leaderboard.csv, leaderboard.md and
leaderboard.html (one self-contained page: a sortable table with links to each row's report, and a plot of APE
per sequence for every configuration)."""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
import os
from pathlib import Path

from vslam.errors import VslamError

PEERS_DIR = "peers"  # OUT/peers/<peer>/<sequence>/: the peers' metrics and reports
PEER_FILE = "peer.json"  # in a peer's folder: which trajectory file was evaluated against which sequence
COLUMNS = ("config", "sequence", "kind", "status", "frames", "ape_se3_m", "ape_sim3_m", "rpe_m", "kitti_t_pct",
           "kitti_r_deg_100m", "lost", "ms_frame", "loops", "report", "message")
TITLES = {"config": "configuration", "sequence": "sequence", "kind": "kind", "status": "status", "frames": "frames",
          "ape_se3_m": "APE SE(3) m", "ape_sim3_m": "APE Sim(3) m", "rpe_m": "RPE 1 frame m",
          "kitti_t_pct": "KITTI t %", "kitti_r_deg_100m": "KITTI r deg/100 m", "lost": "lost frames",
          "ms_frame": "ms/frame (median)", "loops": "loops", "report": "report", "message": "message"}
NUMERIC = ("frames", "ape_se3_m", "ape_sim3_m", "rpe_m", "kitti_t_pct", "kitti_r_deg_100m", "lost", "ms_frame",
           "loops")


def _read_json(path: Path) -> dict | None:
    """A JSON file's content, or None when absent or unreadable."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def metrics_of(folder: Path) -> dict:
    """The numbers of a run (or peer) folder: frames, APE SE(3)/Sim(3) RMSE (m), RPE 1-frame translation RMSE (m),
    KITTI t (%) and r (deg/100 m), lost frames, median ms per frame, loop edges kept; absent ones are None."""
    r: dict = {k: None for k in NUMERIC}
    m, m3 = _read_json(folder / "metrics.json"), _read_json(folder / "metrics_sim3.json")
    s, t = _read_json(folder / "summary.json"), _read_json(folder / "timing.json")
    if s:
        r["frames"] = s.get("frames")
        r["lost"] = s.get("n_lost", len(s.get("lost_frames", [])))
        r["loops"] = s.get("n_loops_accepted", s.get("n_loops"))
        r["ape_se3_m"], r["ape_sim3_m"] = s.get("ape_se3_rmse_m"), s.get("ape_sim3_rmse_m")
    if m:
        r["ape_se3_m"] = m["ape"]["rmse"]
        rpe = m.get("rpe", {})
        r["rpe_m"] = rpe["translation"]["rmse"] if rpe.get("n_pairs") else None
        k = m.get("kitti")
        if k and k.get("n_segments"):
            r["kitti_t_pct"], r["kitti_r_deg_100m"] = k["t_err_percent"], k["r_err_deg_per_100m"]
        if r["frames"] is None:
            r["frames"] = m.get("association", {}).get("n_est")
    if m3:
        r["ape_sim3_m"] = m3["ape"]["rmse"]
    if t:
        r["ms_frame"] = t.get("frame", {}).get("median_ms")
    return r


def _report_of(folder: Path) -> Path | None:
    """The folder's report.html (or report.md), None when it has none."""
    for name in ("report.html", "report.md"):
        if (folder / name).is_file():
            return folder / name
    return None


def _row(config: str, sequence: str, kind: str, folder: Path, status: str, message: str) -> dict:
    """One leaderboard row from a folder and its status."""
    r = {"config": config, "sequence": sequence, "kind": kind, "status": status, "message": message,
         "folder": folder, "report": _report_of(folder)}
    r.update(metrics_of(folder) if folder.is_dir() else {k: None for k in NUMERIC})
    return r


def rows_from_dir(d: Path) -> list[dict]:
    """Rows of a batch's OUT (its jobs.json: every job in the plan's order with its status, then OUT/peers) or of
    any folder holding run folders (each with a summary.json: configuration = the folder above it)."""
    d = Path(d)
    if not d.is_dir():
        raise VslamError(f"{d}: not a folder; give batch outputs (-o of vslam batch) or run folders (-o of vslam run)")
    rows: list[dict] = []
    jobs = _read_json(d / "jobs.json")
    peers_root = d / PEERS_DIR
    if jobs and isinstance(jobs.get("jobs"), list):
        for j in jobs["jobs"]:
            rows.append(_row(j["config"], j["sequence"], "vslam", d / j["config"] / j["sequence"], j.get("status", ""),
                             j.get("message", "")))
    else:
        for s in sorted(d.rglob("summary.json")):
            f = s.parent
            if peers_root in f.parents:
                continue
            parts = f.relative_to(d).parts
            config = "/".join(parts[:-1]) if len(parts) >= 2 else d.name
            sequence = parts[-1] if parts else d.name
            summary = _read_json(s) or {}
            status = "interrupted" if summary.get("interrupted") else ("error" if summary.get("stopped") else "ok")
            rows.append(_row(config, sequence, "vslam", f, status, summary.get("stopped") or ""))
    order = {s: i for i, s in enumerate(dict.fromkeys(r["sequence"] for r in rows))}
    peer_rows = []
    for p in sorted(peers_root.glob(f"*/*/{PEER_FILE}")) if peers_root.is_dir() else []:
        info = _read_json(p) or {}
        peer_rows.append(_row(info.get("peer", p.parent.parent.name), info.get("sequence", p.parent.name), "peer",
                              p.parent, info.get("status", "ok"), info.get("message", "")))
    # Peers after the runs, each peer's sequences in the runs' order.
    peer_rows.sort(key=lambda r: (r["config"], order.get(r["sequence"], len(order)), r["sequence"]))
    return rows + peer_rows


def collect_rows(dirs: list[Path]) -> list[dict]:
    """Rows of every folder in `dirs`; with more than one, each configuration is prefixed by its folder's name."""
    rows = []
    for d in dirs:
        got = rows_from_dir(Path(d))
        if len(dirs) > 1:
            for r in got:
                r["config"] = f"{Path(d).name}:{r['config']}"
        rows.extend(got)
    if not rows:
        raise VslamError(f"{', '.join(map(str, dirs))}: no run folders found (none holds a summary.json or a "
                         "batch's jobs.json); give the -o folder of vslam batch or vslam run")
    return rows


# -------------------------------------------------------------------------------------------------------- peers


def evaluate_peers(out: Path, jobs: list[dict]) -> list[dict]:
    """Evaluate every peer trajectory named in jobs.json's entries (one per sequence) against the sequence's ground
    truth with the project's evaluator (SE(3) and Sim(3)), into OUT/peers/<peer>/<sequence>/ (metrics.json,
    metrics_sim3.json, report, peer.json), on the frames the sequence's jobs ran (the smallest run.max_frames of
    its configurations, if any); a peer that cannot be evaluated gets peer.json with status 'error'."""
    from vslam.datasets import open_sequence
    from vslam.outputs import write_json_atomic

    done: list[dict] = []
    seen: set[tuple[str, str]] = set()
    limits: dict[str, list[int]] = {}
    for j in jobs:
        limits.setdefault(j["sequence"], []).append(int(j.get("max_frames") or 0))
    for j in jobs:
        for peer, file in (j.get("peers") or {}).items():
            if (peer, j["sequence"]) in seen:
                continue
            seen.add((peer, j["sequence"]))
            folder = out / PEERS_DIR / peer / j["sequence"]
            folder.mkdir(parents=True, exist_ok=True)
            info = {"peer": peer, "sequence": j["sequence"], "file": file, "status": "ok", "message": ""}
            try:
                seq = open_sequence(j["sequence_path"], fmt=j.get("format"), gt=j.get("gt"))
                if seq.ground_truth is None:
                    raise VslamError(f"{j['sequence_path']}: no ground truth to evaluate the peer against")
                n = 0 if 0 in limits[j["sequence"]] else min(limits[j["sequence"]])
                _evaluate_peer(Path(file), seq.ground_truth, seq.timestamps(), folder, peer, n)
            except VslamError as exc:
                info.update(status="error", message=str(exc))
            write_json_atomic(folder / PEER_FILE, info)
            done.append(info)
    return done


def _evaluate_peer(file: Path, gt, times, folder: Path, peer: str, max_frames: int = 0) -> None:
    """metrics.json + report (SE(3)) and metrics_sim3.json of a peer's KITTI (one pose per frame, the sequence's
    timestamps) or TUM trajectory file; with max_frames > 0 only its poses within the first max_frames frames."""
    import numpy as np

    from vslam.evaluation import evaluate, write_results
    from vslam.outputs import write_json_atomic
    from vslam.trajectory.io import detect_format, read_kitti, read_trajectory

    if not file.is_file():
        raise VslamError(f"{file}: peer trajectory not found; fix its path in the plan")
    if detect_format(file) == "kitti":
        est = read_kitti(file)
        if len(est) > len(times):
            raise VslamError(f"{file}: {len(est)} poses for a sequence of {len(times)} frames; a KITTI pose file "
                             "holds one pose per frame")
        from vslam.trajectory.core import Trajectory

        est = Trajectory(np.asarray(times)[: len(est)], est.poses)
    else:
        est = read_trajectory(file)
    if max_frames > 0:
        t_end = np.asarray(times)[min(max_frames, len(times)) - 1]
        est = est.subset(np.flatnonzero(est.timestamps <= t_end + 1e-6))
    if len(gt) > len(est) and np.allclose(gt.timestamps[: len(est)], est.timestamps):
        gt = gt.subset(np.arange(len(est)))
    metrics = evaluate(gt, est, align="se3")
    write_results(folder, gt, est, metrics, title=f"{peer} (peer)")
    write_json_atomic(folder / "metrics_sim3.json", evaluate(gt, est, align="sim3"))


# ------------------------------------------------------------------------------------------------------ writing


def _fmt(key: str, v: object) -> str:
    """A cell's text: metres and ms to 4 significant digits, counts as integers, '' for None."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if key in ("frames", "lost", "loops"):
        return str(int(v))
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _link(row: dict, base: Path) -> str:
    """The row's report path relative to the leaderboard's folder ('' when it has none)."""
    return "" if row["report"] is None else os.path.relpath(row["report"], base)


def geometric_means(rows: list[dict]) -> dict[str, tuple[int, float | None]]:
    """Per configuration: (rows with an APE SE(3), geometric mean of their APE SE(3) in m)."""
    out: dict[str, list[float]] = {}
    for r in rows:
        v = r.get("ape_se3_m")
        out.setdefault(r["config"], [])
        if v is not None and v > 0:
            out[r["config"]].append(float(v))
    return {c: (len(v), math.exp(sum(map(math.log, v)) / len(v)) if v else None) for c, v in out.items()}


def write_csv(path: Path, rows: list[dict]) -> Path:
    """leaderboard.csv: one line per row, the COLUMNS (numbers unrounded, the report as a path relative to it)."""
    from vslam.outputs import write_text_atomic

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_link(r, path.parent) if k == "report" else ("" if r.get(k) is None else r[k]) for k in COLUMNS])
    return write_text_atomic(path, buf.getvalue())


def write_markdown(path: Path, rows: list[dict]) -> Path:
    """leaderboard.md: the table (reports as links) and the geometric mean of APE SE(3) per configuration."""
    from vslam.outputs import write_text_atomic

    cols = [c for c in COLUMNS if c != "kind"]
    lines = ["# vslam leaderboard", "", "| " + " | ".join(TITLES[c] for c in cols) + " |",
             "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        cells = []
        for c in cols:
            if c == "report":
                link = _link(r, path.parent)
                cells.append(f"[report]({link})" if link else "")
            elif c == "config":
                cells.append(f"{r['config']} (peer)" if r["kind"] == "peer" else r["config"])
            else:
                cells.append(_fmt(c, r.get(c)).replace("|", "/").replace("\n", " "))
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| configuration | rows with APE | geometric mean of APE SE(3) m |", "|---|---|---|"]
    for c, (n, g) in geometric_means(rows).items():
        lines.append(f"| {c} | {n} | {'' if g is None else f'{g:.4g}'} |")
    return write_text_atomic(path, "\n".join(lines) + "\n")


def ape_plot_png(rows: list[dict]) -> bytes:
    """A bar plot of APE SE(3) per sequence (x) for every configuration and peer (bars), log scale, as PNG."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    import numpy as np

    seqs = list(dict.fromkeys(r["sequence"] for r in rows))
    cfgs = list(dict.fromkeys(r["config"] for r in rows))
    values = {(r["config"], r["sequence"]): r.get("ape_se3_m") for r in rows}
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(seqs) * max(1, len(cfgs)) ** 0.5 + 2), 4.0))
    width = 0.8 / max(1, len(cfgs))
    x = np.arange(len(seqs))
    for i, c in enumerate(cfgs):
        v = np.array([values.get((c, s)) or np.nan for s in seqs], dtype=float)
        ax.bar(x + (i - (len(cfgs) - 1) / 2) * width, v, width, label=c)
    ax.set_xticks(x, seqs, rotation=30 if len(seqs) > 4 else 0, ha="right" if len(seqs) > 4 else "center")
    ax.set_ylabel("APE SE(3) RMSE (m)")
    if any(v for v in values.values()):
        ax.set_yscale("log")
    ax.set_title("APE per sequence")
    ax.legend(fontsize="small")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


_SORT_JS = """
document.querySelectorAll('table.board th').forEach(function (th, col) {
  th.addEventListener('click', function () {
    var table = th.closest('table'), body = table.tBodies[0];
    var asc = th.dataset.sort !== 'asc';
    table.querySelectorAll('th').forEach(function (h) { delete h.dataset.sort; });
    th.dataset.sort = asc ? 'asc' : 'desc';
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (a, b) {
      var x = a.cells[col].dataset.v, y = b.cells[col].dataset.v;
      var nx = parseFloat(x), ny = parseFloat(y);
      if (x === '' && y === '') return 0;
      if (x === '') return 1;
      if (y === '') return -1;
      var d = (!isNaN(nx) && !isNaN(ny)) ? nx - ny : x.localeCompare(y);
      return asc ? d : -d;
    });
    rows.forEach(function (r) { body.appendChild(r); });
  });
});
"""


def write_html(path: Path, rows: list[dict], title: str = "vslam leaderboard") -> Path:
    """leaderboard.html: one self-contained page (inline CSS, JS and PNG): the table, sortable by any column (click
    its header), links to each row's report, the geometric means, and the APE-per-sequence plot."""
    from vslam.outputs import write_text_atomic

    esc = html.escape
    cols = [c for c in COLUMNS if c != "kind"]
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">', f"<title>{esc(title)}</title>",
             "<style>body{font-family:sans-serif;margin:2em;color:#222}table{border-collapse:collapse;margin:1em 0}"
             "td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}th{cursor:pointer;background:#eee}"
             "th[data-sort=asc]::after{content:' \\25B2'}th[data-sort=desc]::after{content:' \\25BC'}"
             "td.t{text-align:left}tr.peer{color:#555;font-style:italic}tr.bad td{background:#fdd}"
             "img{max-width:100%}</style></head><body>",
             f"<h1>{esc(title)}</h1><p>{len(rows)} rows; click a column's header to sort by it.</p>",
             '<table class="board"><thead><tr>' + "".join(f"<th>{esc(TITLES[c])}</th>" for c in cols) +
             "</tr></thead><tbody>"]
    for r in rows:
        cls = "peer" if r["kind"] == "peer" else ("bad" if r["status"] not in ("ok", "") else "")
        cells = []
        for c in cols:
            v = r.get(c)
            if c == "report":
                link = _link(r, path.parent)
                cells.append(f'<td class="t" data-v="{esc(link)}">' +
                             (f'<a href="{esc(link)}">report</a>' if link else "") + "</td>")
                continue
            text = f"{r['config']} (peer)" if c == "config" and r["kind"] == "peer" else _fmt(c, v)
            sort_v = "" if v is None else (repr(float(v)) if c in NUMERIC else str(text))
            klass = "" if c in NUMERIC else ' class="t"'
            cells.append(f'<td{klass} data-v="{esc(sort_v)}">{esc(text)}</td>')
        parts.append(f'<tr class="{cls}">' + "".join(cells) + "</tr>")
    parts.append("</tbody></table><h2>Geometric mean of APE SE(3) per configuration</h2>"
                 "<table><tr><th>configuration</th><th>rows with APE</th><th>m</th></tr>")
    for c, (n, g) in geometric_means(rows).items():
        parts.append(f'<tr><td class="t">{esc(c)}</td><td>{n}</td><td>{"" if g is None else f"{g:.4g}"}</td></tr>')
    parts.append("</table>")
    if any(r.get("ape_se3_m") is not None for r in rows):
        b64 = base64.b64encode(ape_plot_png(rows)).decode("ascii")
        parts.append(f'<h2>APE per sequence</h2><img alt="APE per sequence" src="data:image/png;base64,{b64}">')
    parts.append(f"<script>{_SORT_JS}</script></body></html>")
    return write_text_atomic(path, "\n".join(parts) + "\n")


def write_leaderboard(out: Path, rows: list[dict]) -> dict[str, Path]:
    """leaderboard.csv, .md and .html into folder `out`; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return {"csv": write_csv(out / "leaderboard.csv", rows), "md": write_markdown(out / "leaderboard.md", rows),
            "html": write_html(out / "leaderboard.html", rows)}
