"""PLAN.yaml: the sequences (paths or globs, optional format, ground truth and peers' trajectories) and the named
configurations (a base config file plus dotted overrides, lists in them swept), expanded into one `Job` per
sequence x configuration in the plan's order.

    sequences:
      - kitti/dataset/sequences/*                # a path or a glob (sequences found in plan order)
      - path: raw/2011_09_26/2011_09_26_drive_0001_sync
        name: raw0001                             # optional: the folder name under OUT/<config>/
        format: kitti_raw                         # optional, as vslam run --format
        gt: raw/ground_truth/2011_09_26_drive_0001_sync.txt
        peers: {LIBVISO2: peers/libviso2_kitti_raw_0001.kitti.txt}   # KITTI or TUM files: rows of their own
    configs:
      default: {}
      sweep: {config: base.yaml, overrides: {frontend.features.n_features: [1000, 2000]}}
    overrides: {run.max_frames: 100}            # optional: applied to every configuration first
    timeout: 3600                               # optional: seconds per job

Relative paths are relative to the plan file's folder. A configuration whose overrides hold lists becomes one
configuration per combination, named `<name>-<setting>=<value>` (the last part of the dotted name).
"""

from __future__ import annotations

import dataclasses
import glob
import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path

from vslam.errors import VslamError

PLAN_KEYS = ("sequences", "configs", "overrides", "timeout")
SEQUENCE_KEYS = ("path", "name", "format", "gt", "peers")
CONFIG_KEYS = ("config", "overrides")
PEER_SUFFIXES = (".kitti.txt", ".tum")  # peers' trajectory files found beside a sequence (in it or its peers/)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=+,-]*$")


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence of the plan: its folder, name (OUT/<config>/<name>), format, ground truth, peers (name -> file)."""

    name: str
    path: str
    format: str | None = None
    gt: str | None = None
    peers: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class ConfigSpec:
    """One named configuration: a base YAML config file (or None: the defaults) and nested overrides."""

    name: str
    config: str | None = None
    overrides: dict = field(default_factory=dict, hash=False)
    max_frames: int = 0  # run.max_frames of the loaded configuration (0: all); the peers' rows use the same frames


@dataclass(frozen=True)
class Job:
    """One sequence x configuration: what `vslam run` is given, and where it writes (OUT/<config>/<sequence>)."""

    config: ConfigSpec
    sequence: SequenceSpec
    timeout_s: float | None = None

    @property
    def key(self) -> str:
        """`<config>/<sequence>`: the job's folder under OUT and its Dask key."""
        return f"{self.config.name}/{self.sequence.name}"


@dataclass
class Plan:
    """A loaded plan: its file, sequences and configurations in order, and the jobs (configuration-major)."""

    path: Path
    sequences: list[SequenceSpec]
    configs: list[ConfigSpec]
    timeout_s: float | None = None

    @property
    def jobs(self) -> list[Job]:
        """Every configuration x sequence, configuration-major, in the plan's order."""
        return [Job(c, s, self.timeout_s) for c in self.configs for s in self.sequences]


def nest_dotted(flat: dict, source: str) -> dict:
    """{'frontend.features.n_features': 1000} -> {'frontend': {'features': {'n_features': 1000}}} (nested keys
    may be given nested too)."""
    out: dict = {}
    for key, value in flat.items():
        parts = str(key).split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise VslamError(f"{source}: override '{key}' conflicts with a value given for '{p}'")
        leaf = parts[-1]
        if isinstance(value, dict):
            sub = nest_dotted(value, source)
            if isinstance(node.get(leaf), dict):
                node[leaf].update(sub)
            else:
                node[leaf] = sub
        else:
            node[leaf] = value
    return out


def _check_keys(d: dict, allowed: tuple[str, ...], where: str, source: Path) -> None:
    """VslamError naming the first key of `d` that is not in `allowed`."""
    for k in d:
        if k not in allowed:
            raise VslamError(f"{source}: unknown key '{k}' in {where}; valid ones: {', '.join(allowed)}")


def _check_name(name: str, what: str, source: Path) -> str:
    """A name usable as a folder (letters, digits and ._=+,- ; not starting with a dot)."""
    if not _NAME.match(name):
        raise VslamError(f"{source}: {what} name {name!r} cannot be a folder name; use letters, digits and ._=+,-")
    return name


def _resolve(base: Path, p: str) -> str:
    """Path `p` of the plan, relative to the plan's folder unless absolute (~ expanded)."""
    q = Path(p).expanduser()
    return str(q if q.is_absolute() else base / q)


def peers_beside(folder: Path) -> tuple[tuple[str, str], ...]:
    """Peers' trajectory files beside a sequence: *.kitti.txt and *.tum in its folder or its peers/ subfolder,
    named by the file name without the suffix."""
    found = []
    for d in (folder, folder / "peers"):
        if d.is_dir():
            for f in sorted(d.iterdir()):
                for suf in PEER_SUFFIXES:
                    if f.is_file() and f.name.endswith(suf) and len(f.name) > len(suf):
                        found.append((f.name[: -len(suf)], str(f)))
    return tuple(found)


def _sequences(items: list, base: Path, source: Path) -> list[SequenceSpec]:
    """The plan's sequence entries, globs expanded (sorted), names unique."""
    out: list[SequenceSpec] = []
    for i, item in enumerate(items):
        entry = {"path": item} if isinstance(item, str) else item
        if not isinstance(entry, dict) or "path" not in entry:
            raise VslamError(f"{source}: sequences[{i}] must be a path or a mapping with 'path'")
        _check_keys(entry, SEQUENCE_KEYS, f"sequences[{i}]", source)
        pattern = _resolve(base, str(entry["path"]))
        paths = sorted(p for p in glob.glob(pattern) if Path(p).is_dir()) if glob.has_magic(pattern) else [pattern]
        if not paths:
            raise VslamError(f"{source}: sequences[{i}]: no folder matches {pattern}; check the path or the glob")
        if len(paths) > 1 and ("name" in entry or "gt" in entry):
            raise VslamError(f"{source}: sequences[{i}]: 'name' and 'gt' need a single sequence, the glob "
                             f"{pattern} matches {len(paths)}; list them one by one")
        named = entry.get("peers") or {}
        if not isinstance(named, dict):
            raise VslamError(f"{source}: sequences[{i}].peers must map a peer's name to its trajectory file")
        for p in paths:
            if not Path(p).exists():
                raise VslamError(f"{source}: sequences[{i}]: {p} not found; check the path")
            name = _check_name(str(entry.get("name") or Path(p).name), "sequence", source)
            peers = dict(peers_beside(Path(p)))
            peers.update({_check_name(str(k), "peer", source): _resolve(base, str(v)) for k, v in named.items()})
            gt = _resolve(base, str(entry["gt"])) if entry.get("gt") else None
            out.append(SequenceSpec(name, p, entry.get("format"), gt, tuple(peers.items())))
    names = [s.name for s in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise VslamError(f"{source}: sequence name(s) {', '.join(dup)} appear twice; give each a 'name'")
    return out


def _value_text(v: object) -> str:
    """A swept value as it appears in a configuration's name."""
    return str(v).lower() if isinstance(v, bool) else str(v)


def _configs(items: dict, common: dict, base: Path, source: Path) -> list[ConfigSpec]:
    """The plan's configurations, sweeps (list-valued overrides) expanded in the order the settings are given."""
    out: list[ConfigSpec] = []
    for name, entry in items.items():
        name = _check_name(str(name), "configuration", source)
        if name == "peers":
            raise VslamError(f"{source}: 'peers' is the folder of the peers' rows; name the configuration otherwise")
        entry = entry or {}
        if not isinstance(entry, dict):
            raise VslamError(f"{source}: configs.{name} must be a mapping (config, overrides) or {{}}")
        _check_keys(entry, CONFIG_KEYS, f"configs.{name}", source)
        cfg_file = _resolve(base, str(entry["config"])) if entry.get("config") else None
        flat = entry.get("overrides") or {}
        if not isinstance(flat, dict):
            raise VslamError(f"{source}: configs.{name}.overrides must map dotted settings to values")
        swept = [k for k, v in flat.items() if isinstance(v, list)]
        for combo in itertools.product(*(flat[k] for k in swept)):
            values = dict(flat, **dict(zip(swept, combo)))
            label = "-".join([name] + [f"{k.split('.')[-1]}={_value_text(v)}" for k, v in zip(swept, combo)])
            merged = nest_dotted(common, source)
            _deep_update(merged, nest_dotted(values, source))
            out.append(ConfigSpec(_check_name(label, "configuration", source), cfg_file, merged))
    names = [c.name for c in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise VslamError(f"{source}: configuration name(s) {', '.join(dup)} appear twice; rename them")
    return out


def _deep_update(into: dict, more: dict) -> None:
    """Merge nested dict `more` into `into` (sub-dicts merged, other values replaced)."""
    for k, v in more.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _deep_update(into[k], v)
        else:
            into[k] = v


def load_plan(path: str | Path) -> Plan:
    """Read and check PLAN.yaml (VslamError naming the file and the entry at fault); every configuration is also
    checked against the config's types and ranges here, before any job runs."""
    from vslam.config import load_config
    from vslam.datasets.base import parse_yaml, read_text

    p = Path(path)
    if not p.is_file():
        raise VslamError(f"{p}: plan file not found; give the path of a PLAN.yaml (see `vslam batch --help`)")
    data = parse_yaml(read_text(p, "batch plan"), p, "plan syntax") or {}
    if not isinstance(data, dict):
        raise VslamError(f"{p}: a plan is a mapping with 'sequences' and 'configs'")
    _check_keys(data, PLAN_KEYS, "the plan", p)
    seqs, cfgs = data.get("sequences"), data.get("configs")
    if not isinstance(seqs, list) or not seqs:
        raise VslamError(f"{p}: 'sequences' must be a non-empty list of paths (or globs)")
    if not isinstance(cfgs, dict) or not cfgs:
        raise VslamError(f"{p}: 'configs' must map configuration names to {{config, overrides}} (e.g. default: {{}})")
    common = data.get("overrides") or {}
    if not isinstance(common, dict):
        raise VslamError(f"{p}: 'overrides' must map dotted settings to values")
    timeout = data.get("timeout")
    if timeout is not None and (isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or timeout <= 0):
        raise VslamError(f"{p}: 'timeout' = {timeout!r}: give a positive number of seconds per job")
    base = p.resolve().parent
    plan = Plan(p, _sequences(seqs, base, p), _configs(cfgs, common, base, p),
                None if timeout is None else float(timeout))
    for i, c in enumerate(plan.configs):
        try:
            cfg = load_config(c.config, c.overrides)  # a bad setting fails the plan now, not every job
        except VslamError as exc:
            raise VslamError(f"{p}: configuration '{c.name}': {exc}") from None
        plan.configs[i] = dataclasses.replace(c, max_frames=int(cfg.run.max_frames))
    return plan
