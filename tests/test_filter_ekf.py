"""EKF-SLAM (vslam/filter/): stereo model Jacobians against finite differences, the Joseph update against the
information-form posterior, NEES / NIS consistency on synthetic data with known noise, the Mahalanobis gate,
the landmark bound and marginalisation, the 2-D teaching filter's loop closure, and `vslam run --estimator ekf`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vslam.filter import EkfSlam, FilterParams
from vslam.filter.consistency import chi2_bounds, nees, share_inside
from vslam.filter.ekf2d import loop_closure_step, position_sigma, run_filter, simulate_loop
from vslam.filter.joseph import joseph_update
from vslam.filter.stereo_model import landmarks_from_stereo, predict_stereo
from vslam.filter.synthetic import SYNTHETIC_CAMERA, simulate
from vslam.geometry.se3 import make_pose, se3_exp
from vslam.geometry.so3 import so3_exp

ROOT = Path(__file__).resolve().parents[1]
CAM = SYNTHETIC_CAMERA


def _openblas_thread_setters() -> list[tuple]:
    """(set, get) of every OpenBLAS loaded in this process (numpy's and scipy's bundled copies), found as
    threadpoolctl does: through /proc/self/maps."""
    import ctypes

    out, seen = [], set()
    try:
        maps = Path("/proc/self/maps").read_text().splitlines()
    except OSError:
        return out
    for line in maps:
        path = line.split()[-1]
        if "openblas" not in path.lower() or path in seen or not path.startswith("/"):
            continue
        seen.add(path)
        lib = ctypes.CDLL(path)
        for prefix, suffix in (("scipy_", "64_"), ("", "64_"), ("", "")):
            try:
                out.append((getattr(lib, f"{prefix}openblas_set_num_threads{suffix}"),
                            getattr(lib, f"{prefix}openblas_get_num_threads{suffix}")))
                break
            except AttributeError:
                continue
    return out


@pytest.fixture(autouse=True, scope="module")
def one_blas_thread():
    """The filter's products are small: one BLAS thread, as `vslam run` uses (BLAS worker threads on a busy
    2-core machine made these tests 10x slower), restored afterwards."""
    setters = _openblas_thread_setters()
    before = [get() for _, get in setters]
    for set_, _ in setters:
        set_(1)
    yield
    for (set_, _), n in zip(setters, before):
        set_(n)


def _pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_pose(so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 2.0, 3))


def test_stereo_jacobians_match_finite_differences():
    T = _pose(1)
    rng = np.random.default_rng(2)
    X_c = np.column_stack([rng.uniform(-3, 3, 5), rng.uniform(-2, 2, 5), rng.uniform(4, 20, 5)])
    X_w = X_c @ T[:3, :3].T + T[:3, 3]
    z, Hp, Hl, _ = predict_stereo(CAM, T, X_w)
    eps = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        zp = predict_stereo(CAM, T @ se3_exp(d), X_w)[0]
        zm = predict_stereo(CAM, T @ se3_exp(-d), X_w)[0]
        np.testing.assert_allclose(Hp[:, :, k], (zp - zm) / (2 * eps), rtol=1e-5, atol=1e-5)
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        np.testing.assert_allclose(Hl[:, :, k], (predict_stereo(CAM, T, X_w + d)[0]
                                                 - predict_stereo(CAM, T, X_w - d)[0]) / (2 * eps), rtol=1e-5, atol=1e-5)


def test_landmark_initialisation_inverts_the_stereo_projection_with_its_jacobians():
    T = _pose(3)
    X_c = np.array([[1.0, -0.5, 8.0], [-2.0, 1.0, 15.0]])
    X_w = X_c @ T[:3, :3].T + T[:3, 3]
    z = CAM.project_stereo(X_c)
    X, Jp, Jz = landmarks_from_stereo(CAM, T, z)
    np.testing.assert_allclose(X, X_w, atol=1e-9)
    eps = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        num = (landmarks_from_stereo(CAM, T, z + d)[0] - landmarks_from_stereo(CAM, T, z - d)[0]) / (2 * eps)
        np.testing.assert_allclose(Jz[:, :, k], num, rtol=1e-5, atol=1e-6)
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        num = (landmarks_from_stereo(CAM, T @ se3_exp(d), z)[0] - landmarks_from_stereo(CAM, T @ se3_exp(-d), z)[0])
        np.testing.assert_allclose(Jp[:, :, k], num / (2 * eps), rtol=1e-5, atol=1e-6)


def test_joseph_update_equals_the_information_form_posterior_and_stays_spd():
    rng = np.random.default_rng(4)
    n, r = 30, 7
    A = rng.normal(size=(n, n))
    P = A @ A.T + 0.1 * np.eye(n)
    cols = np.array([0, 3, 4, 10, 11, 12, 20])
    Hs = rng.normal(size=(r, len(cols)))
    R = np.diag(rng.uniform(0.5, 2.0, r))
    nu = rng.normal(size=r)
    P_new, dx, nis = joseph_update(P, cols, Hs, R, nu)
    H = np.zeros((r, n))
    H[:, cols] = Hs
    info = np.linalg.inv(P) + H.T @ np.linalg.inv(R) @ H
    np.testing.assert_allclose(P_new, np.linalg.inv(info), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(dx, np.linalg.inv(info) @ H.T @ np.linalg.inv(R) @ nu, rtol=1e-8, atol=1e-10)
    S = H @ P @ H.T + R
    assert nis == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-9)
    np.testing.assert_array_equal(P_new, P_new.T)
    assert np.linalg.eigvalsh(P_new).min() > 0
    # Nearly noiseless measurements: the short form P - K S K^T loses definiteness, the Joseph form keeps it.
    R_tiny = np.eye(r) * 1e-12
    P_j, _, _ = joseph_update(P, cols, Hs, R_tiny, nu)
    assert np.linalg.eigvalsh(P_j).min() > -1e-9 * np.abs(P).max()


def _filter_run(params: FilterParams, n: int = 80, seed: int = 0, outliers: float = 0.0):
    """Run the filter over a synthetic loop with the noise the filter assumes; returns (run, filter, poses,
    covariances, per-frame NIS and dof, updates)."""
    run = simulate(n=n, seed=seed, rot_sigma_rad=np.radians(params.odometry_sigma_rot_deg),
                   trans_sigma=params.odometry_sigma_trans_m)
    rng = np.random.default_rng(seed + 100)
    f = EkfSlam(run.camera, params, run.poses[0])
    Ts, Ps, nis, dof, ups = [], [], [], [], []
    f.update(run.observations[0])
    for k in range(1, n):
        obs = run.observations[k]
        if outliers:
            bad = rng.random(len(obs)) < outliers
            obs.uv[bad] += 40.0
            obs.u_right[bad] += 40.0
        f.predict(run.controls[k - 1], 0.1)
        u = f.update(obs)
        Ts.append(f.T.copy())
        Ps.append(f.pose_covariance)
        nis.append(u.nis)
        dof.append(u.nis_dof)
        ups.append(u)
        assert f.n_landmarks <= params.max_landmarks
    return run, f, np.array(Ts), np.array(Ps), np.array(nis), np.array(dof), ups


PARAMS = dict(odometry_sigma_rot_deg=0.05, odometry_sigma_trans_m=0.01, odometry_sigma_trans_share=0.0)


def test_nees_and_nis_are_consistent_on_synthetic_data_with_known_noise():
    run, f, Ts, Ps, nis, dof, _ = _filter_run(FilterParams(max_landmarks=80, **PARAMS), n=60)
    e = nees(Ts, run.poses[1:], Ps)
    ne = share_inside(e, 6)
    ni = share_inside(nis[dof > 0], dof[dof > 0])
    # A consistent filter has 95 % of its frames inside the two-sided 95 % interval; allow for the correlation
    # between frames of one run.
    assert ne["two_sided"] >= 0.85, ne
    assert ni["two_sided"] >= 0.85, ni
    assert 3.0 < ne["mean"] < 9.0
    # A filter that is 3x overconfident in its measurements fails the same check.
    bad = FilterParams(max_landmarks=80, measurement_sigma_scale=1 / 3, **PARAMS)
    run, f, Ts, Ps, nis, dof, _ = _filter_run(bad, n=60)
    assert share_inside(nees(Ts, run.poses[1:], Ps), 6)["two_sided"] < 0.6


def test_gate_rejects_outliers_and_the_estimate_stays_accurate():
    p = FilterParams(max_landmarks=60, **PARAMS)
    run, f, Ts, Ps, nis, dof, ups = _filter_run(p, n=30, outliers=0.1)
    gated = sum(u.n_gated for u in ups)
    known = sum(u.n_known for u in ups)
    assert 0.05 * known < gated < 0.2 * known
    err = np.linalg.norm(Ts[:, :3, 3] - run.poses[1:, :3, 3], axis=1)
    assert err.max() < 0.1
    ne = nees(Ts, run.poses[1:], Ps)
    assert np.mean(ne < chi2_bounds(6)[1]) > 0.85


def test_landmark_bound_marginalisation_and_remap():
    p = FilterParams(max_landmarks=40, forget_after_frames=5, **PARAMS)
    run, f, Ts, Ps, nis, dof, ups = _filter_run(p, n=30)
    assert f.n_landmarks <= 40 and f.n_marginalised > 0
    assert (f.frame - f.lm_seen <= 5).all()
    # Marginalising a Gaussian in covariance form keeps the remaining block exactly.
    keep = np.arange(f.n_landmarks) % 3 != 0
    before = f.P.copy()
    idx = np.r_[np.arange(6), (6 + 3 * np.flatnonzero(keep)[:, None] + np.arange(3)).ravel()]
    ids = f.lm_id[keep].copy()
    f.marginalise(keep)
    np.testing.assert_array_equal(f.P, before[np.ix_(idx, idx)])
    np.testing.assert_array_equal(f.lm_id, ids)
    # A renumbering of the front-end's ids: dropped ids are marginalised, the others renamed.
    new_id = np.full(int(ids.max()) + 1, -1)
    new_id[ids[::2]] = np.arange(len(ids[::2])) + 1000
    f.remap_ids(new_id)
    np.testing.assert_array_equal(f.lm_id, np.arange(len(ids[::2])) + 1000)
    assert len(f.P) == 6 + 3 * f.n_landmarks


def test_constant_velocity_motion_tracks_the_loop():
    p = FilterParams(motion="constant_velocity", max_landmarks=60, cv_sigma_linear_acc=0.5,
                     cv_sigma_angular_acc=0.1, **PARAMS)
    run, f, Ts, Ps, nis, dof, _ = _filter_run(p, n=60)
    assert np.linalg.norm(Ts[:, :3, 3] - run.poses[1:, :3, 3], axis=1).max() < 0.15
    assert share_inside(nees(Ts, run.poses[1:], Ps), 6)["two_sided"] >= 0.8


def test_ekf2d_uncertainty_grows_then_shrinks_at_loop_closure():
    world = simulate_loop()
    run = run_filter(world)
    s = position_sigma(run.covariances)
    k = loop_closure_step(world, run)
    assert s[k - 1] > 10 * s[5]  # grows while exploring
    assert s[k] < 0.5 * s[k - 1]  # shrinks when the first landmarks are seen again
    err = np.hypot(*(run.poses[:, :2] - world.poses[:, :2]).T)
    assert np.mean(err <= 3 * np.maximum(s, 1e-9)) > 0.9


def test_vslam_run_estimator_ekf_on_the_sample(tmp_path):
    out = tmp_path / "ekf"
    cmd = [sys.executable, "-m", "vslam", "run", str(ROOT / "sequences" / "sample"), "-o", str(out),
           "--estimator", "ekf", "--max-frames", "25", "--no-progress", "--ekf-landmarks", "100"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr
    for name in ("trajectory.kitti.txt", "trajectory.tum", "frames.csv", "timing.json", "summary.json",
                 "metrics.json", "report.html", "pose_covariance.txt", "filter.csv", "nees.txt", "top_view.png"):
        assert (out / name).is_file(), name
    from vslam.ekf_pipeline import read_pose_covariances
    from vslam.evaluation import evaluate
    from vslam.trajectory.io import read_trajectory

    t, P = read_pose_covariances(out / "pose_covariance.txt")
    assert len(t) == 25
    np.testing.assert_allclose(P, np.swapaxes(P, 1, 2), atol=1e-12)
    assert (np.linalg.eigvalsh(P[1:]) > 0).all()
    # Exploring: the position uncertainty grows.
    assert np.trace(P[-1, 3:, 3:]) > np.trace(P[5, 3:, 3:])
    s = json.loads((out / "summary.json").read_text())
    assert s["estimator"] == "ekf" and s["frames"] == 25 and s["landmarks_end"] <= 100
    m = json.loads((out / "metrics.json").read_text())
    assert m["ape"]["rmse"] < 0.15
    cfg = (out / "config.yaml").read_text()
    assert "estimator: ekf" in cfg and "max_landmarks: 100" in cfg
