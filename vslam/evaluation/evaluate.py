"""One call from two trajectories to the metrics dict (metrics.json), and writing it with the reports."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vslam.errors import VslamError
from vslam.evaluation.alignment import ALIGNMENTS, Alignment, align_trajectory
from vslam.evaluation.gt_noise import scatter_or_none
from vslam.evaluation.kitti_metric import LENGTHS_M, KittiSegments, kitti_metric, trajectory_distances
from vslam.evaluation.metrics import (
    DELTA_UNITS,
    ape_rotation_deg,
    ape_translation,
    rpe_pairs,
    rpe_translation_rotation,
)
from vslam.evaluation.stats import error_statistics
from vslam.trajectory import Trajectory, associate_trajectories

ASSOCIATIONS = ("auto", "index", "timestamps")
PAIRS_FROM = ("estimate", "reference")


@dataclass
class Evaluation:
    """Everything computed for one (ground truth, estimate) pair: associated poses, per-pose/pair errors, metrics."""

    settings: dict
    association: str
    gt: Trajectory  # associated ground truth
    est: Trajectory  # associated estimate as given
    est_aligned: Trajectory  # associated estimate in the ground-truth world (alignment applied)
    alignment: Alignment
    ape: np.ndarray  # (N,) m
    ape_rot_deg: np.ndarray  # (N,) deg
    rpe_pairs: np.ndarray  # (M, 2) indices into gt/est
    rpe_trans: np.ndarray  # (M,) m
    rpe_rot_deg: np.ndarray  # (M,) deg
    n_gt_input: int
    n_est_input: int
    kitti: dict | None = None
    kitti_segments: KittiSegments | None = None
    notes: list[str] = field(default_factory=list)

    def metrics(self) -> dict:
        """The metrics.json dict: ape, rpe (translation, rotation_deg), kitti (when computed) and context."""
        out = {
            "ape": error_statistics(self.ape),
            "ape_rotation_deg": error_statistics(self.ape_rot_deg),
            "rpe": {
                "translation": error_statistics(self.rpe_trans),
                "rotation_deg": error_statistics(self.rpe_rot_deg),
                "n_pairs": int(len(self.rpe_pairs)),
                "delta": self.settings["delta"],
                "delta_unit": self.settings["delta_unit"],
                "all_pairs": self.settings["all_pairs"],
                "pairs_from": self.settings["pairs_from"],
            },
        }
        if self.kitti is not None:
            out["kitti"] = self.kitti
        out["alignment"] = self.alignment.to_dict()
        out["association"] = {
            "method": self.association,
            "n_gt": self.n_gt_input,
            "n_est": self.n_est_input,
            "n_matched": int(len(self.gt)),
            "max_time_diff_s": self.settings["max_time_diff"],
        }
        out["path_length_m"] = {
            "ground_truth": float(self.gt.path_lengths()[-1]),
            "estimate_aligned": float(self.est_aligned.path_lengths()[-1]),
        }
        # The reference's own per-frame scatter about a smooth motion: about the APE RMSE of a perfect estimate.
        scatter = scatter_or_none(self.gt.timestamps, self.gt.poses[:, :3, 3])
        if scatter is not None:
            out["ground_truth_scatter_m"] = scatter
        out["settings"] = dict(self.settings)
        if self.notes:
            out["notes"] = list(self.notes)
        return out


def associate_for_evaluation(
    gt: Trajectory, est: Trajectory, association: str = "auto", max_time_diff: float = 0.01
) -> tuple[Trajectory, Trajectory, str]:
    """Pose-by-pose associated (gt, est) and the method used: 'index' (equal counts) or 'timestamps'."""
    if association not in ASSOCIATIONS:
        raise VslamError(f"unknown association {association!r}; use one of {', '.join(ASSOCIATIONS)}")
    if association == "auto":
        same_stamps = len(gt) == len(est) and np.array_equal(gt.timestamps, est.timestamps)
        association = "index" if same_stamps else "timestamps"
    if association == "index":
        if len(gt) != len(est):
            raise VslamError(
                f"cannot associate by index: the ground truth has {len(gt)} poses and the estimate {len(est)} "
                "(KITTI pose files carry no timestamps, so they must have one pose per frame); write every frame's "
                "pose, or give timestamps (TUM/EuRoC files, or --gt-times/--est-times)"
            )
        return gt, est, "index"
    gt_a, est_a = associate_trajectories(gt, est, max_diff=max_time_diff)
    return gt_a, est_a, "timestamps"


def compute_evaluation(
    gt: Trajectory,
    est: Trajectory,
    align: str = "se3",
    delta: float = 1,
    delta_unit: str = "frames",
    all_pairs: bool = False,
    kitti: bool | None = None,
    max_time_diff: float = 0.01,
    association: str = "auto",
    pairs_from: str = "estimate",
    legacy_path_pairs: bool = False,
    rel_delta_tol: float = 0.1,
) -> Evaluation:
    """Associate, align and compute APE, RPE and (when asked, or None and the path is long enough) the KITTI metric."""
    if align not in ALIGNMENTS:
        raise VslamError(f"unknown alignment {align!r}; use one of {', '.join(ALIGNMENTS)}")
    if delta_unit not in DELTA_UNITS:
        raise VslamError(f"unknown RPE delta unit {delta_unit!r}; use one of {', '.join(DELTA_UNITS)}")
    if pairs_from not in PAIRS_FROM:
        raise VslamError(f"unknown pairs_from {pairs_from!r}; use one of {', '.join(PAIRS_FROM)}")
    settings = {
        "align": align,
        "delta": int(delta) if delta_unit == "frames" and float(delta) == int(delta) else float(delta),
        "delta_unit": delta_unit,
        "all_pairs": bool(all_pairs),
        "kitti": kitti,
        "max_time_diff": float(max_time_diff),
        "association": association,
        "pairs_from": pairs_from,
        "legacy_path_pairs": bool(legacy_path_pairs),
        "rel_delta_tol": float(rel_delta_tol),
    }
    gt_a, est_a, method = associate_for_evaluation(gt, est, association, max_time_diff)
    if len(gt_a) < 2:
        raise VslamError(f"only {len(gt_a)} pose(s) could be associated; need at least 2 to evaluate")
    est_aligned, alignment = align_trajectory(gt_a, est_a, align)

    # RPE is unchanged by a rigid alignment, so it uses the estimate as given (evo_rpe's default, no -a);
    # a Sim(3) alignment corrects the scale first, as evo_rpe -as does.
    est_rpe = est_a if alignment.scale == 1.0 else est_a.transformed(np.eye(4), scale=alignment.scale)
    pair_source = est_rpe if pairs_from == "estimate" else gt_a
    pairs = rpe_pairs(pair_source.poses, delta, delta_unit, all_pairs, rel_delta_tol, not legacy_path_pairs)
    rpe_t, rpe_r = rpe_translation_rotation(gt_a.poses, est_rpe.poses, pairs)

    result = Evaluation(
        settings=settings,
        association=method,
        gt=gt_a,
        est=est_a,
        est_aligned=est_aligned,
        alignment=alignment,
        ape=ape_translation(gt_a.poses, est_aligned.poses),
        ape_rot_deg=ape_rotation_deg(gt_a.poses, est_aligned.poses),
        rpe_pairs=pairs,
        rpe_trans=rpe_t,
        rpe_rot_deg=rpe_r,
        n_gt_input=len(gt),
        n_est_input=len(est),
    )
    want_kitti = kitti if kitti is not None else float(trajectory_distances(gt_a.poses)[-1]) > LENGTHS_M[0]
    if want_kitti:
        # The devkit evaluates the estimate as written (no alignment); Sim(3) corrects the scale, as for RPE.
        result.kitti, result.kitti_segments = kitti_metric(gt_a.poses, est_rpe.poses)
        if method == "timestamps":
            result.notes.append(
                "KITTI metric computed on timestamp-associated poses; its segments start every 10th associated pose "
                "(the devkit assumes 10 Hz, one pose per frame)"
            )
    return result


def evaluate(
    gt: Trajectory,
    est: Trajectory,
    align: str = "se3",
    delta: float = 1,
    delta_unit: str = "frames",
    all_pairs: bool = False,
    kitti: bool | None = None,
    max_time_diff: float = 0.01,
    association: str = "auto",
    pairs_from: str = "estimate",
    legacy_path_pairs: bool = False,
) -> dict:
    """The metrics.json dict for an estimate against ground truth (T_w_c poses; APE in m, RPE in m and deg).

    align: none|se3|sim3|origin (APE; sim3 also corrects the scale for RPE and KITTI). delta/delta_unit: RPE pair
    spacing in frames or metres of path, consecutive pairs unless all_pairs. kitti: True/False, or None to compute it
    when the ground truth is longer than 100 m. association: 'index' (equal counts), 'timestamps' (within
    max_time_diff s), or 'auto' (index when both have identical timestamps). pairs_from: choose RPE pairs on the
    'estimate' (evo's default) or the 'reference'. legacy_path_pairs: metre pairs as evo's older releases chose them
    (first pair not starting at pose 0), which is how the result files in evo's test data were made.
    """
    return compute_evaluation(
        gt, est, align, delta, delta_unit, all_pairs, kitti, max_time_diff, association, pairs_from, legacy_path_pairs
    ).metrics()


def _recompute(gt: Trajectory, est: Trajectory, metrics: dict) -> Evaluation:
    """Re-run the evaluation that produced `metrics` (its settings are stored in it) to get per-pose errors."""
    s = metrics.get("settings")
    if not s:
        raise VslamError("metrics dict has no 'settings'; pass the dict returned by vslam.evaluation.evaluate")
    return compute_evaluation(
        gt,
        est,
        align=s["align"],
        delta=s["delta"],
        delta_unit=s["delta_unit"],
        all_pairs=s["all_pairs"],
        kitti=("kitti" in metrics) if s["kitti"] is None else s["kitti"],
        max_time_diff=s["max_time_diff"],
        association=s["association"],
        pairs_from=s["pairs_from"],
        legacy_path_pairs=s["legacy_path_pairs"],
        rel_delta_tol=s["rel_delta_tol"],
    )


def write_results(
    out_dir: str | Path, gt: Trajectory, est: Trajectory, metrics: dict, title: str = "Trajectory evaluation",
    position_covariances: np.ndarray | None = None,
) -> dict[str, Path]:
    """Write metrics.json, report.md (+ PNG plots) and a self-contained report.html into out_dir; returns the paths.
    `position_covariances` (len(est), 3, 3) m^2 in the estimate's world: 3-sigma ellipses on the top view."""
    from vslam.evaluation.report import write_report  # matplotlib only when a report is written

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ev = _recompute(gt, est, metrics)
    paths = {"metrics": out / "metrics.json"}
    with open(paths["metrics"], "w") as f:
        json.dump(metrics, f, indent=2)
        f.write("\n")
    paths.update(write_report(out, ev, metrics, title=title, position_covariances=position_covariances))
    return paths
