"""Fuzzing every loader and parser of user files (hypothesis): random text, random bytes, valid files cut short and
valid files with tokens replaced. Each must give a parsed result or the project's one error type (VslamError),
never another exception. (The g2o reader belongs to the back-end and is fuzzed there.)"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vslam.errors import VslamError

EXAMPLES = 200
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                database=None)

KITTI_POSES = """\
1 0 0 0 0 1 0 0 0 0 1 0
0.99 0.01 0 0.5 -0.01 0.99 0 0.1 0 0 1 1.2
0.98 0.02 0 1.0 -0.02 0.98 0 0.2 0 0 1 2.4
"""
TUM_POSES = """\
# timestamp tx ty tz qx qy qz qw
0.0 0 0 0 0 0 0 1
0.1 0.1 0.0 1.0 0.01 0 0 0.99995
0.2 0.2 0.0 2.0 0.02 0 0 0.9998
"""
EUROC_POSES = """\
#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []
1403715273262142976,0.878612,2.142470,0.947262,0.060514,-0.828459,-0.058956,-0.553641
1403715273312143104,0.878616,2.142470,0.947267,0.060521,-0.828460,-0.058951,-0.553639
"""
CALIB_TXT = """\
P0: 7.188560e+02 0.000000e+00 6.071928e+02 0.000000e+00 0.000000e+00 7.188560e+02 1.852157e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P1: 7.188560e+02 0.000000e+00 6.071928e+02 -3.861448e+02 0.000000e+00 7.188560e+02 1.852157e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
"""
CALIB_YAML = """\
image_size: [752, 480]
left: {K: [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]], D: [-0.2834, 0.0739, 0.0002, 0.00002, 0]}
right: {K: [[457.587, 0, 379.999], [0, 456.134, 255.238], [0, 0, 1]], D: [-0.2837, 0.0745, -0.0001, -0.00004, 0]}
R: [[1, 0.0023, 0.0004], [-0.0023, 1, 0.0141], [-0.0004, -0.0141, 1]]
T: [-0.1101, 0.0004, -0.0009]
rms_px: 0.21
"""
SENSOR_YAML = """\
%YAML:1.0
sensor_type: camera
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""
CONFIG_YAML = """\
frontend:
  features:
    n_features: 1500
    scale_factor: 1.2
  motion:
    min_inliers: 25
  seed: 3
run:
  max_frames: 10
  loop_closure: false
  max_skipped_share: 0.1
loop:
  kernel: huber
  kernel_width: 2.0
  detector:
    min_score: 0.4
"""
TIMES_TXT = "0.000000e+00\n1.036000e-01\n2.072000e-01\n3.108000e-01\n"
RAW_TIMESTAMPS = "2011-09-26 13:02:25.967790592\n2011-09-26 13:02:26.070920448\n2011-09-26 13:02:26.174361088\n"
DATA_CSV = "#timestamp [ns],filename\n1403715273262142976,1403715273262142976.png\n" \
           "1403715273312143104,1403715273312143104.png\n"

# Tokens a damaged or hand-edited file tends to hold where a number or a key was.
TOKENS = ["nan", "-nan", "inf", "-inf", "1e400", "-1", "0", "-0.0", "1e-300", "99999999999999999999999", "abc", "",
          " ", ":", ",", "[", "]", "{", "}", "- ", "#", "\t", "\n", "null", "~", "true", "2001-02-30", "0x10",
          "1_0", "'", '"', "&a", "*a", "!!python/object", "é", "\x00", "%YAML:1.0", "---"]


def _mutated(valid: str) -> st.SearchStrategy[bytes]:
    """`valid` with one to four whitespace-separated tokens replaced by TOKENS or random text."""
    words = valid.split(" ")

    @st.composite
    def build(draw) -> bytes:
        w = list(words)
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(w) - 1))
            w[i] = draw(st.one_of(st.sampled_from(TOKENS), st.text(max_size=8)))
        return " ".join(w).encode("utf-8", "surrogatepass")

    return build()


def contents(valid: str) -> st.SearchStrategy[bytes]:
    """Random text and bytes, `valid` cut at any byte, and `valid` with tokens replaced."""
    data = valid.encode()
    return st.one_of(
        st.text(max_size=300).map(lambda t: t.encode("utf-8", "surrogatepass")),
        st.binary(max_size=300),
        st.integers(0, len(data)).map(lambda k: data[:k]),
        _mutated(valid),
    )


_TMP = tempfile.TemporaryDirectory(prefix="vslam-fuzz-")


def _check(parse: Callable[[Path], object], name: str, content: bytes) -> None:
    """Write `content` to a file called `name` and parse it: a result or VslamError, nothing else."""
    path = Path(_TMP.name) / name
    path.write_bytes(content)
    try:
        parse(path)
    except VslamError as exc:
        assert str(exc) and "\n" not in str(exc).strip(), "the error must be one line"


def test_valid_seeds_parse():
    """The seeds the mutations start from are valid: the fuzzing explores around real inputs."""
    from vslam.trajectory.io import read_trajectory

    for name, text in (("a.txt", KITTI_POSES), ("b.tum", TUM_POSES), ("c.csv", EUROC_POSES)):
        p = Path(_TMP.name) / name
        p.write_text(text)
        assert len(read_trajectory(p)) in (2, 3)
    for parse, name, text in PARSERS:
        p = Path(_TMP.name) / name
        p.write_text(text)
        parse(p)


def _kitti_calib(path: Path):
    from vslam.datasets.kitti_odometry import projection, read_kitti_calib, stereo_camera_from_projections

    calib = read_kitti_calib(path)
    return stereo_camera_from_projections(projection(calib, "P0", path), projection(calib, "P1", path), 1241, 376,
                                          path)


def _calib_yaml(path: Path):
    from vslam.datasets.calib_yaml import read_calib_yaml
    from vslam.datasets.folder import camera_from_rectification

    c = read_calib_yaml(path)
    return camera_from_rectification(c.rectification(), c.image_size, path)


def _sensor_yaml(path: Path):
    from vslam.datasets.euroc import camera_params

    return camera_params(path)


def _config(path: Path):
    from vslam.config import load_config

    return load_config(path)


def _times(path: Path):
    from vslam.datasets.base import read_times

    return read_times(path, 4)


def _raw_timestamps(path: Path):
    from vslam.datasets.kitti_raw import read_kitti_raw_timestamps

    return read_kitti_raw_timestamps(path, 3)


def _data_csv(path: Path):
    from vslam.datasets.euroc import read_image_list

    return read_image_list(path)


PARSERS = [
    (_kitti_calib, "calib.txt", CALIB_TXT),
    (_calib_yaml, "calib.yaml", CALIB_YAML),
    (_sensor_yaml, "sensor.yaml", SENSOR_YAML),
    (_config, "config.yaml", CONFIG_YAML),
    (_times, "times.txt", TIMES_TXT),
    (_raw_timestamps, "timestamps.txt", RAW_TIMESTAMPS),
    (_data_csv, "data.csv", DATA_CSV),
]


@pytest.mark.parametrize("fmt,valid", [("kitti", KITTI_POSES), ("tum", TUM_POSES), ("euroc", EUROC_POSES)])
def test_fuzz_trajectory_readers(fmt, valid):
    """KITTI / TUM / EuRoC trajectory files, read with their format given and with it detected."""
    from vslam.trajectory.io import read_trajectory

    @FUZZ
    @given(contents(valid))
    def run(content: bytes) -> None:
        _check(lambda p: read_trajectory(p, fmt), f"traj.{fmt}", content)
        _check(read_trajectory, f"traj.{fmt}", content)

    run()


@pytest.mark.parametrize("parse,name,valid", PARSERS, ids=[name for _, name, _ in PARSERS])
def test_fuzz_input_parsers(parse, name, valid):
    """calib.txt, calib.yaml, sensor.yaml, the config YAML, times.txt, KITTI raw timestamps.txt, EuRoC data.csv."""

    @FUZZ
    @given(contents(valid))
    def run(content: bytes) -> None:
        _check(parse, name, content)

    run()


def test_fuzz_ground_truth_association():
    """A ground-truth file of any format matched to 3 frames: poses for (some) frames or VslamError."""
    from vslam.datasets.ground_truth import ground_truth_for_frames

    frame_times = np.array([0.0, 0.1, 0.2])

    @FUZZ
    @given(st.one_of(contents(KITTI_POSES), contents(TUM_POSES)))
    def run(content: bytes) -> None:
        _check(lambda p: ground_truth_for_frames(p, frame_times), "gt.txt", content)

    run()
