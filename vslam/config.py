"""The full run configuration: typed dataclass defaults, overridable from a YAML file, dumped as config.yaml."""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vslam.dense.params import DenseParams
from vslam.errors import VslamError
from vslam.filter.params import FilterParams
from vslam.params import FrontendParams
from vslam.loop.detector import LoopConfig
from vslam.loop.events import LoopEventParams


@dataclass
class RunParams:
    """Pipeline-level settings (not the front-end's)."""

    max_frames: int = 0  # 0 = all frames
    loop_closure: bool = True  # the switch of the `loop` stage below (--no-loop turns it off: pure odometry)
    progress: bool = True  # tqdm progress bar on stderr
    evaluate: bool = True  # metrics.json + report when ground truth exists
    export_map: bool = True  # map.ply: map points in the (corrected) world frame
    export_colmap: bool = True  # colmap/: COLMAP model of the keyframes and map points
    strict: bool = False  # stop at the first damaged frame (exit 2) instead of skipping it (--strict)
    max_skipped_share: float = 0.2  # stop (exit 2) once more than this share of the frames is skipped as damaged
    report: bool = True  # report.html (summary, top view, per-frame plots; the evaluation with ground truth)
    dense: bool = False  # mesh.ply and dense_points.ply from the keyframes at the end (--dense; settings: dense)
    estimator: str = "graph"  # 'graph': keyframe pose graph (loop closure); 'ekf': EKF-SLAM (section filter)


@dataclass
class LoopClosingParams:
    """Loop closure and the keyframe pose-graph back-end (used when run.loop_closure is on)."""

    detector: LoopConfig = field(default_factory=LoopConfig)  # place recognition + geometric verification
    # Robust kernel on loop edges only (odometry edges stay quadratic); width in whitened-error units.
    kernel: str = "dcs"  # none, huber, cauchy, tukey, gm, dcs
    kernel_width: float = 3.0
    # Odometry edge information = front-end refinement Hessian x this factor (see loop_closing.py for the
    # measurement behind the default).
    odometry_information_scale: float = 0.1
    solver: str = "gn"  # our Gauss-Newton ('gn', LM fallback on a cost increase) or 'lm'
    max_iterations: int = 50
    accept_weight: float = 0.5  # a loop edge counts as accepted when its final kernel weight is at least this
    map_min_observations: int = 2  # map.ply keeps map points seen by at least this many keyframes
    events: LoopEventParams = field(default_factory=LoopEventParams)  # consistency of detections, re-solve rule
    background: bool = True  # optimise in a background thread (applied at the next keyframe: deterministic)
    correct_map: bool = False  # move local mapping's keyframes and points into the corrected world when an
    # optimisation is applied, so a place seen again after a loop is tracked against its old map (map reuse)


@dataclass
class Config:
    """Everything a run depends on; two runs with equal configs and inputs give equal trajectories."""

    frontend: FrontendParams = field(default_factory=FrontendParams)
    run: RunParams = field(default_factory=RunParams)
    loop: LoopClosingParams = field(default_factory=LoopClosingParams)
    dense: DenseParams = field(default_factory=DenseParams)
    filter: FilterParams = field(default_factory=FilterParams)  # EKF-SLAM (run.estimator: ekf)


def config_to_dict(cfg: Any) -> dict:
    """Nested plain dict of a (dataclass) config."""
    return dataclasses.asdict(cfg)


def _apply(obj: Any, values: dict, where: str, source: str) -> None:
    """Set dataclass fields of `obj` from `values` recursively, checking names and types."""
    if not isinstance(values, dict):
        raise VslamError(f"{source}: '{where or 'top level'}' must be a mapping of settings")
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in values.items():
        path = f"{where}.{key}" if where else key
        if key not in names:
            raise VslamError(f"{source}: unknown setting '{path}'; valid ones here: {', '.join(sorted(names))}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            _apply(current, value or {}, path, source)
            continue
        kind = hints[key]
        if kind in (int, float) and isinstance(value, float) and not math.isfinite(value):
            raise VslamError(f"{source}: setting '{path}' = {value!r} is not a finite number")
        try:
            if kind is bool:
                if not isinstance(value, bool):
                    raise TypeError
                setattr(obj, key, value)
            elif kind in (int, float, str):
                if kind is int and isinstance(value, float) and not value.is_integer():
                    raise TypeError
                if kind in (int, float) and isinstance(value, (bool, str)):
                    raise TypeError
                setattr(obj, key, kind(value))
            else:
                setattr(obj, key, value)
        except (TypeError, ValueError, OverflowError):
            raise VslamError(
                f"{source}: setting '{path}' = {str(value)[:40]!r} is not a valid {getattr(kind, '__name__', kind)}"
            ) from None


# Ranges of the numeric settings (dotted name -> (lowest, highest, lowest excluded)); every other number must be
# finite and >= 0 (counts, thresholds, distances), except those in _SIGNED. A bound of None is open.
_POSITIVE = (0.0, None, True)
_AT_LEAST_ONE = (1, None, False)
_SHARE = (0.0, 1.0, False)
_RANGES: dict[str, tuple[float | None, float | None, bool]] = {
    **{f"frontend.features.{k}": _AT_LEAST_ONE for k in ("n_features", "n_levels", "cell_size", "patch_size")},
    "frontend.features.pool_factor": (1.0, None, False),
    "frontend.features.scale_factor": (1.0, None, True),
    "frontend.features.fast_threshold": (1, 255, False),
    "frontend.features.fast_threshold_low": (1, 255, False),
    "frontend.stereo.min_depth": _POSITIVE,
    "frontend.stereo.max_hamming": (0, 256, False),
    "frontend.stereo.ratio": (0.0, 1.0, True),
    "frontend.stereo.far_baselines": _POSITIVE,
    "frontend.stereo.disparity_sigma_px": _POSITIVE,
    "frontend.stereo.block_level": (0, 4, False),
    "frontend.stereo.block_max_disparity_px": (16, None, False),
    "frontend.stereo.block_size": (5, 255, False),
    "frontend.stereo.block_uniqueness": (0, 100, False),
    "frontend.stereo.block_refine_search": _AT_LEAST_ONE,
    "frontend.stereo.block_distinct_ratio": _SHARE,
    "frontend.tracking.search_radius": _POSITIVE,
    "frontend.tracking.wide_radius": _POSITIVE,
    "frontend.tracking.max_hamming": (0, 256, False),
    "frontend.tracking.ratio": (0.0, 1.0, True),
    "frontend.tracking.orientation_bins": _AT_LEAST_ONE,
    "frontend.tracking.orientation_keep": _AT_LEAST_ONE,
    "frontend.tracking.extraction_nice": (0, 19, False),
    "frontend.tracking.restart_jump_deg": (0.0, 180.0, False),
    "frontend.motion.ransac_reproj_px": _POSITIVE,
    "frontend.motion.ransac_iterations": _AT_LEAST_ONE,
    "frontend.motion.ransac_confidence": (0.0, 1.0, True),
    "frontend.motion.min_inliers": (4, None, False),  # PnP needs at least four points
    "frontend.motion.pixel_sigma": _POSITIVE,
    "frontend.motion.huber_stereo": _POSITIVE,
    "frontend.motion.huber_mono": _POSITIVE,
    "frontend.motion.refine_rounds": _AT_LEAST_ONE,
    "frontend.motion.refine_iterations": _AT_LEAST_ONE,
    "frontend.motion.converged_step": _POSITIVE,
    "frontend.map.local_keyframes": _AT_LEAST_ONE,
    "frontend.map.keyframe_tracked_ratio": _SHARE,
    "frontend.map.keyframe_max_frames": _AT_LEAST_ONE,
    "frontend.map.max_new_points": _AT_LEAST_ONE,
    "frontend.map.cull_min_found_ratio": _SHARE,
    "frontend.map.ba_iterations": _AT_LEAST_ONE,
    "frontend.map.ba_min_gain": _SHARE,
    "frontend.map.ba_nice": (-20, 19, False),
    "frontend.map.ba_every": _AT_LEAST_ONE,
    "frontend.map.ba_max_points": _AT_LEAST_ONE,
    "frontend.disparity_offset.window_keyframes": (2, None, False),
    "frontend.disparity_offset.min_keyframes": (2, None, False),
    "frontend.disparity_offset.sigma_inflation": _POSITIVE,
    "frontend.disparity_offset.iterations": _AT_LEAST_ONE,
    "frontend.disparity_offset.rounds": _AT_LEAST_ONE,
    "run.max_skipped_share": _SHARE,
    "loop.detector.vocabulary_branching": (2, None, False),
    "loop.detector.vocabulary_depth": _AT_LEAST_ONE,
    "loop.detector.vocabulary_train_keyframes": _AT_LEAST_ONE,
    "loop.detector.recent_keyframes": _AT_LEAST_ONE,
    "loop.detector.max_candidates": _AT_LEAST_ONE,
    "loop.detector.max_loops": _AT_LEAST_ONE,
    "loop.detector.ratio": (0.0, 1.0, True),
    "loop.detector.max_hamming": (0, 256, False),
    "loop.detector.min_inliers": (4, None, False),
    "loop.detector.ransac_reprojection_px": _POSITIVE,
    "loop.detector.ransac_iterations": _AT_LEAST_ONE,
    "loop.detector.pixel_sigma": _POSITIVE,
    "loop.detector.max_translation": _POSITIVE,
    "loop.detector.max_translation_std": _POSITIVE,
    "loop.kernel_width": _POSITIVE,
    "loop.odometry_information_scale": _POSITIVE,
    "loop.max_iterations": _AT_LEAST_ONE,
    "loop.accept_weight": _SHARE,
    "loop.map_min_observations": _AT_LEAST_ONE,
    "loop.events.consistent_detections": _AT_LEAST_ONE,
    "loop.events.reoptimize_chi2": _POSITIVE,
    "dense.num_disparities": (16, None, False),
    "dense.block_size": _AT_LEAST_ONE,
    "dense.voxel_m": _POSITIVE,
    "dense.trunc_voxels": _POSITIVE,
    "dense.depth_max_m": _POSITIVE,
    "dense.keyframe_stride": _AT_LEAST_ONE,
    "dense.max_dense_points": _AT_LEAST_ONE,
    "filter.max_landmarks": _AT_LEAST_ONE,
    "filter.odometry_sigma_rot_deg": _POSITIVE,
    "filter.odometry_sigma_trans_m": _POSITIVE,
    "filter.cv_sigma_angular_acc": _POSITIVE,
    "filter.cv_sigma_linear_acc": _POSITIVE,
    "filter.cv_initial_sigma_speed": _POSITIVE,
    "filter.cv_initial_sigma_rate": _POSITIVE,
    "filter.measurement_sigma_scale": _POSITIVE,
    "filter.gate_probability": (0.0, 1.0, True),
    "filter.batch_landmarks": _AT_LEAST_ONE,
    "filter.forget_after_frames": _AT_LEAST_ONE,
}
_SIGNED = ("frontend.disparity_offset.initial_px", "frontend.disparity_offset.initial_per_u",
           "frontend.stereo.disparity_per_level_px")


def _numbers(obj: Any, where: str = "") -> typing.Iterator[tuple[str, float]]:
    """(dotted name, value) of every int/float setting of a (nested dataclass) config."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{where}.{f.name}" if where else f.name
        if dataclasses.is_dataclass(value):
            yield from _numbers(value, name)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            yield name, value


def check_config(cfg: Config, source: str = "config") -> None:
    """VslamError naming the first setting out of its range (see _RANGES: counts >= 1, shares in [0, 1], sigmas
    > 0, other numbers finite and >= 0) and the file it came from."""
    for name, value in _numbers(cfg):
        lo, hi, lo_open = _RANGES.get(name, (None, None, False) if name in _SIGNED else (0, None, False))
        ok = math.isfinite(value) and (lo is None or (value > lo if lo_open else value >= lo)) \
            and (hi is None or value <= hi)
        if not ok:
            lo_text = None if lo is None else (f"above {lo:g}" if lo_open else f"at least {lo:g}")
            want = " and ".join(t for t in (lo_text, None if hi is None else f"at most {hi:g}") if t) or "finite"
            raise VslamError(f"{source}: setting '{name}' = {value!r} is out of range: it must be {want}; "
                             "fix the value (config.yaml of a run lists every setting with its default)")
    if cfg.run.estimator not in ("graph", "ekf"):
        raise VslamError(f"{source}: setting 'run.estimator' = {cfg.run.estimator!r}: choose 'graph' or 'ekf'")
    if cfg.filter.motion not in ("odometry", "constant_velocity"):
        raise VslamError(f"{source}: setting 'filter.motion' = {cfg.filter.motion!r}: choose 'odometry' or "
                         "'constant_velocity'")
    if cfg.filter.init_order not in ("nearest", "central"):
        raise VslamError(f"{source}: setting 'filter.init_order' = {cfg.filter.init_order!r}: choose 'nearest' or "
                         "'central'")
    sp = cfg.frontend.stereo
    if sp.method not in ("descriptor", "block"):
        raise VslamError(f"{source}: setting 'frontend.stereo.method' = {sp.method!r}: choose 'descriptor' or 'block'")
    if sp.block_size % 2 == 0:
        raise VslamError(f"{source}: setting 'frontend.stereo.block_size' = {sp.block_size} must be odd")
    fp = cfg.frontend.features
    if fp.fast_threshold_low > fp.fast_threshold:
        raise VslamError(f"{source}: setting 'frontend.features.fast_threshold_low' = {fp.fast_threshold_low} is "
                         f"above fast_threshold = {fp.fast_threshold}; the low threshold must not exceed it")


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> Config:
    """Defaults, then the YAML file at `path` (if given), then `overrides` (nested dict); every value checked
    against its type and range (VslamError naming the file and the setting)."""
    from vslam.datasets.base import parse_yaml, read_text

    cfg = Config()
    source = "config"
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise VslamError(f"{p}: config file not found; check the path (or run without --config)")
        data = parse_yaml(read_text(p, "YAML config"), p, "config syntax") or {}
        source = str(p)
        _apply(cfg, data, "", source)
    if overrides:
        _apply(cfg, overrides, "", "overrides")
    check_config(cfg, source)
    return cfg


def dump_config(cfg: Config, path: str | Path) -> None:
    """Write the full config as YAML (loadable again with load_config)."""
    import yaml

    Path(path).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
