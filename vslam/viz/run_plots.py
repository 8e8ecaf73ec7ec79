"""The run report's figures (matplotlib, Agg): top view of the trajectory with keyframes, loop edges, lost frames
and the greyed map points; per-frame tracking, keyframe decisions and stage times stacked."""

from __future__ import annotations

import io

import numpy as np

from vslam.viz.run_files import RunFiles

# Stage columns of frames.csv stacked in the time plot (bottom to top), with their colours.
STACK = (("load_ms", "waiting for images", "#9e9e9e"), ("orb_ms", "ORB", "#1f77b4"),
         ("stereo_ms", "stereo", "#aec7e8"), ("track_ms", "association", "#ff7f0e"),
         ("ransac_ms", "PnP RANSAC", "#ffbb78"), ("refine_ms", "refinement", "#2ca02c"),
         ("map_ms", "local mapping", "#98df8a"), ("ba_ms", "bundle adjustment", "#d62728"),
         ("loop_ms", "loop closing", "#9467bd"))
MAX_MAP_POINTS = 60000  # drawn in the top view (a random subset beyond that: the picture is the same, faster)
KEPT, REJECTED = "#2ca02c", "#d62728"


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def png_bytes(fig, plt, dpi: int = 100) -> bytes:
    """The figure as PNG bytes (closed afterwards)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def ground_axes(poses: np.ndarray) -> np.ndarray:
    """(2, 3) world directions of the top view: 'right' and 'forward' of the first camera, made perpendicular to
    the mean camera 'down' axis (y in the camera frame), so the view looks down on the ground whatever the world."""
    down = poses[:, :3, 1].mean(axis=0)
    down /= max(np.linalg.norm(down), 1e-12)
    fwd = poses[0, :3, 2] - (poses[0, :3, 2] @ down) * down
    if np.linalg.norm(fwd) < 1e-6:  # looking straight down: use the camera's x for the first axis
        fwd = poses[0, :3, 0] - (poses[0, :3, 0] @ down) * down
    fwd /= np.linalg.norm(fwd)
    right = np.cross(down, fwd)  # x = y (down) x z (forward) in a right-handed camera frame
    return np.stack([right, fwd])


def _view_limits(xy: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """Axis limits around the trajectory (x, y columns): its extent plus a margin, square-ish."""
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    half = np.maximum(half.max() * 0.55 + 5.0, half + 5.0)
    return (centre[0] - half[0], centre[0] + half[0]), (centre[1] - half[1], centre[1] + half[1])


def plot_top_view(run: RunFiles, plt):
    """Top view (metres): map points grey, trajectory, keyframes, loop edges (kept green, rejected red), lost and
    skipped frames marked, start and end."""
    A = ground_axes(run.poses)
    xy = run.positions @ A.T
    labels = ("right of the first camera (m)", "ahead of the first camera (m)")
    ext = np.ptp(xy, axis=0) if len(xy) else np.ones(2)
    if ext[1] > 1.6 * max(ext[0], 1e-9):
        # A drive mostly straight ahead: turn the view a quarter (ahead to the right, left up), not mirrored.
        A = np.stack([A[1], -A[0]])
        xy = run.positions @ A.T
        labels = ("ahead of the first camera (m)", "left of the first camera (m)")
    fig, ax = plt.subplots(figsize=(8, 6.5))
    (xl, yl) = _view_limits(xy)
    pts = run.map_points @ A.T if len(run.map_points) else np.zeros((0, 2))
    inside = (pts[:, 0] > xl[0]) & (pts[:, 0] < xl[1]) & (pts[:, 1] > yl[0]) & (pts[:, 1] < yl[1])
    pts = pts[inside]
    if len(pts) > MAX_MAP_POINTS:
        pts = pts[np.random.default_rng(0).choice(len(pts), MAX_MAP_POINTS, replace=False)]
    if len(pts):
        ax.scatter(pts[:, 0], pts[:, 1], s=1.0, c="0.6", lw=0, rasterized=True, label=f"map points ({len(pts)})")
    ax.plot(xy[:, 0], xy[:, 1], "-", color="#1f77b4", lw=1.3, label="trajectory")
    kf = run.keyframe_poses[:, :3, 3] @ A.T if len(run.keyframe_poses) else np.zeros((0, 2))
    if len(kf):
        ax.plot(kf[:, 0], kf[:, 1], "o", ms=2.6, color="#ff7f0e", label=f"keyframes ({len(kf)})")
    w = run.accept_weight
    shown = {True: False, False: False}
    for loop in run.summary.get("loops", []):
        i, j = loop["kf_i"], loop["kf_j"]
        if i >= len(kf) or j >= len(kf):
            continue
        kept = loop["weight"] >= w
        label = None if shown[kept] else (f"loop edges kept (weight >= {w:g})" if kept else "loop edges rejected")
        shown[kept] = True
        ax.plot(kf[[i, j], 0], kf[[i, j], 1], "-", color=KEPT if kept else REJECTED, lw=1.6, label=label, zorder=4)
    status = run.frames["status"]
    for name, marker, colour in (("lost", "x", "#d62728"), ("skipped", "D", "#e377c2")):
        m = status == name
        if m.any():
            ax.plot(xy[m, 0], xy[m, 1], marker, ms=6, color=colour, mew=1.5, label=f"{name} frames ({int(m.sum())})",
                    zorder=5)
    ax.plot(xy[0, 0], xy[0, 1], "ks", ms=7, label="start", zorder=6)
    ax.plot(xy[-1, 0], xy[-1, 1], "k^", ms=7, label="end", zorder=6)
    ax.set_xlim(*xl)
    ax.set_ylim(*yl)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_title("Top view: trajectory, keyframes, loop edges, map points")
    ax.legend(loc="best", fontsize=8, markerscale=1.5)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_per_frame(run: RunFiles, plt):
    """Three panels against the frame index: tracked inliers (and matches), keyframe decisions with the keyframe
    count, and ms per frame stacked by stage."""
    f = run.frames
    x = f["frame"]
    status = f["status"]
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True, gridspec_kw={"height_ratios": [1.1, 0.7, 1.4]})
    ax = axes[0]
    ax.plot(x, f["n_matches"], color="0.6", lw=0.8, label="matches")
    ax.plot(x, f["n_inliers"], color="#1f77b4", lw=1.1, label="inliers")
    for name, colour in (("lost", "#d62728"), ("skipped", "#e377c2")):
        m = status == name
        if m.any():
            ax.fill_between(x, 0, 1, where=m, step="mid", color=colour, alpha=0.35, lw=0,
                            transform=ax.get_xaxis_transform())
            ax.plot([], [], "s", color=colour, alpha=0.5, label=f"{name} ({int(m.sum())})")
    ax.set_ylabel("map points")
    ax.set_title("Tracking: matched and inlier map points per frame")
    ax.legend(loc="upper right", fontsize=8, ncol=4)
    ax.grid(alpha=0.3)
    ax = axes[1]
    kf = f["keyframe"] > 0
    ax.vlines(x[kf], 0, 1, color="#ff7f0e", lw=0.8, transform=ax.get_xaxis_transform(), label="keyframe made")
    ax2 = ax.twinx()
    ax2.plot(x, f["n_keyframes"], color="k", lw=1.2, label="keyframes in the map")
    ax2.set_ylabel("keyframes")
    ax.set_yticks([])
    ax.set_title(f"Keyframe decisions: {int(kf.sum())} keyframes of {len(x)} frames")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8)
    ax = axes[2]
    layers, labels, colours = [], [], []
    for col, label, colour in STACK:
        if col in f:
            layers.append(np.clip(f[col], 0, None))
            labels.append(label)
            colours.append(colour)
    if layers:
        rest = np.clip(f["frame_ms"] - np.sum(layers, axis=0), 0, None)
        layers.append(rest)
        labels.append("other (outputs, bookkeeping)")
        colours.append("#e0e0e0")
        ax.stackplot(x, *layers, labels=labels, colors=colours, lw=0)
    ax.plot(x, f["frame_ms"], color="k", lw=0.6, label="frame total")
    top = np.percentile(f["frame_ms"], 99) * 1.3 if len(x) else 1.0
    ax.set_ylim(0, max(top, 1.0))
    ax.set_ylabel("ms")
    ax.set_xlabel("frame")
    ax.set_title(f"Time per frame by stage (median {np.median(f['frame_ms']):.1f} ms; y axis cut at 1.3x the 99th "
                 "percentile)")
    ax.legend(loc="upper left", fontsize=7, ncol=4)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
