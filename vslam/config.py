"""The full run configuration: typed dataclass defaults, overridable from a YAML file, dumped as config.yaml."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vslam.errors import VslamError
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
        except (TypeError, ValueError):
            raise VslamError(
                f"{source}: setting '{path}' = {value!r} is not a valid {getattr(kind, '__name__', kind)}"
            ) from None


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> Config:
    """Defaults, then the YAML file at `path` (if given), then `overrides` (nested dict)."""
    import yaml

    cfg = Config()
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise VslamError(f"{p}: config file not found; check the path (or run without --config)")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise VslamError(f"{p}: not valid YAML ({exc}); fix the syntax") from None
        _apply(cfg, data, "", str(p))
    if overrides:
        _apply(cfg, overrides, "", "overrides")
    return cfg


def dump_config(cfg: Config, path: str | Path) -> None:
    """Write the full config as YAML (loadable again with load_config)."""
    import yaml

    with open(path, "w") as f:
        yaml.safe_dump(config_to_dict(cfg), f, sort_keys=False)
