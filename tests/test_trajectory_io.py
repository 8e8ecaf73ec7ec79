"""Trajectory files round-trip exactly, and timestamp association agrees with evo's."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.geometry.se3 import make_pose
from vslam.geometry.so3 import rotmat_to_quat, so3_exp
from vslam.trajectory import (
    Trajectory,
    associate,
    associate_trajectories,
    detect_format,
    read_euroc,
    read_kitti,
    read_trajectory,
    read_tum,
    write_euroc,
    write_kitti,
    write_trajectory,
    write_tum,
)


def random_trajectory(n: int = 200, seed: int = 0, t0: float = 0.0) -> Trajectory:
    """Random rotations (all angles up to pi) and translations up to ~100 m, timestamps increasing from t0."""
    rng = np.random.default_rng(seed)
    R = so3_exp(rng.uniform(-1.8, 1.8, (n, 3)))
    t = rng.normal(0.0, 30.0, (n, 3))
    stamps = t0 + np.cumsum(rng.uniform(0.01, 0.2, n))
    return Trajectory(stamps, make_pose(R, t))


def test_kitti_round_trip_is_exact(tmp_path):
    traj = random_trajectory()
    path = tmp_path / "poses.txt"
    write_kitti(path, traj)
    assert detect_format(path) == "kitti"
    back = read_kitti(path, timestamps=traj.timestamps)
    np.testing.assert_array_equal(back.poses, traj.poses)
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)
    np.testing.assert_array_equal(read_kitti(path).timestamps, np.arange(len(traj)))


def test_tum_round_trip_is_exact(tmp_path):
    traj = random_trajectory(t0=1403715273.262143)
    path = tmp_path / "traj.tum"
    write_tum(path, traj)
    assert detect_format(path) == "tum"
    back = read_tum(path)
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)
    np.testing.assert_array_equal(back.positions, traj.positions)
    # The file stores quaternions: every written number is read back bit for bit ...
    np.testing.assert_array_equal(np.loadtxt(path)[:, 4:], rotmat_to_quat(traj.rotations))
    # ... and the rotation matrix rebuilt from that quaternion equals the original to rounding (1e-15).
    np.testing.assert_allclose(back.rotations, traj.rotations, rtol=0, atol=2e-15)


def test_euroc_round_trip_is_exact_for_ns_stamps(tmp_path):
    rng = np.random.default_rng(3)
    ns = np.sort(rng.integers(0, 10**14, 200))  # up to 1e5 s: every ns is representable as float seconds
    traj = random_trajectory()
    traj = Trajectory(ns * 1e-9, traj.poses)
    path = tmp_path / "traj.csv"
    write_euroc(path, traj)
    assert detect_format(path) == "euroc"
    written = np.loadtxt(path, delimiter=",", dtype=np.int64, usecols=0)
    np.testing.assert_array_equal(written, ns)
    back = read_euroc(path)
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)
    np.testing.assert_array_equal(back.positions, traj.positions)
    np.testing.assert_allclose(back.rotations, traj.rotations, rtol=0, atol=2e-15)
    path2 = tmp_path / "again.csv"
    write_euroc(path2, back)
    np.testing.assert_array_equal(np.loadtxt(path2, delimiter=",", dtype=np.int64, usecols=0), ns)


@pytest.mark.parametrize("fmt", ["kitti", "tum", "euroc"])
def test_generic_reader_and_writer(tmp_path, fmt):
    traj = random_trajectory(50)
    path = tmp_path / f"t.{fmt}"
    write_trajectory(path, traj, fmt)
    back = read_trajectory(path, timestamps=traj.timestamps if fmt == "kitti" else None)
    np.testing.assert_allclose(back.poses, traj.poses, rtol=0, atol=2e-15)
    np.testing.assert_allclose(back.timestamps, traj.timestamps, rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------------------------------------------
# Association against evo (the reference implementation).


def evo_associate(tmp_path, ref: Trajectory, est: Trajectory, max_diff: float, offset: float):
    """evo's associate_trajectories on the two trajectories read from TUM files by evo itself."""
    from evo.core import sync
    from evo.tools import file_interface

    write_tum(tmp_path / "ref.tum", ref)
    write_tum(tmp_path / "est.tum", est)
    r = file_interface.read_tum_trajectory_file(str(tmp_path / "ref.tum"))
    e = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
    return sync.associate_trajectories(r, e, max_diff=max_diff, offset_2=offset)


CASES = {
    "same rate, jitter": (20.0, 100, 20.0, 100, 0.0, 0.01),
    "estimate denser": (20.0, 60, 100.0, 300, 0.0, 0.02),
    "reference denser": (100.0, 300, 20.0, 60, 0.0, 0.02),
    "offset, different rates": (20.0, 100, 30.0, 150, 0.25, 0.01),
}


@pytest.mark.parametrize("case", list(CASES))
def test_associate_matches_evo(tmp_path, case):
    hz_r, n_r, hz_e, n_e, offset, max_diff = CASES[case]
    rng = np.random.default_rng(7)
    ref = random_trajectory(n_r, seed=1)
    est = random_trajectory(n_e, seed=2)
    ref = Trajectory(1000.0 + np.arange(n_r) / hz_r + rng.normal(0, 0.004, n_r), ref.poses)
    est = Trajectory(1000.3 - offset + np.arange(n_e) / hz_e + rng.normal(0, 0.004, n_e), est.poses)
    ref = ref.subset(np.argsort(ref.timestamps))
    est = est.subset(np.argsort(est.timestamps))
    # Read back what evo reads, so both see identical numbers.
    write_tum(tmp_path / "r.tum", ref)
    write_tum(tmp_path / "e.tum", est)
    ref, est = read_tum(tmp_path / "r.tum"), read_tum(tmp_path / "e.tum")
    r_evo, e_evo = evo_associate(tmp_path, ref, est, max_diff, offset)
    r_ours, e_ours = associate_trajectories(ref, est, max_diff=max_diff, offset=offset)
    assert len(r_ours) == r_evo.num_poses > 10
    np.testing.assert_array_equal(r_ours.timestamps, r_evo.timestamps)
    np.testing.assert_array_equal(e_ours.timestamps, e_evo.timestamps)
    np.testing.assert_array_equal(r_ours.positions, r_evo.positions_xyz)
    np.testing.assert_array_equal(e_ours.positions, e_evo.positions_xyz)


def test_associate_allows_a_long_stamp_twice_as_evo():
    # Three estimate stamps cluster within 8 ms of one reference stamp: evo pairs each with it.
    t_ref = np.arange(100) * 0.05
    t_est = np.concatenate([np.arange(10) * 0.05, 2.0 + np.array([0.0, 0.004, 0.008])])
    i_ref, i_est = associate(t_ref, t_est, max_diff=0.01)
    assert list(i_ref[-3:]) == [40, 40, 40] and list(i_est[-3:]) == [10, 11, 12]
