"""Projection-guided and brute-force association, orientation consistency, map-point bookkeeping."""

from __future__ import annotations

import numpy as np

from vslam.tracking.features import Features
from vslam.mapping.map import MapPoints, stereo_point_covariance
from vslam.params import TrackingParams
from vslam.tracking.association import match_brute_force, match_by_projection, orientation_consistent, project_points
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_exp

CAM = StereoCamera(700.0, 700.0, 320.0, 240.0, 0.5, 640, 480)
SCALES = 1.2 ** np.arange(8)


def flip_bits(desc, n_bits, rng):
    """Descriptors with n_bits random bits flipped each."""
    bits = np.unpackbits(desc, axis=1)
    for row in bits:  # test helper, small
        row[rng.choice(256, n_bits, replace=False)] ^= 1
    return np.packbits(bits, axis=1)


def test_project_points_matches_camera_model():
    rng = np.random.default_rng(0)
    T = se3_exp(np.array([0.02, 0.01, -0.03, 0.5, 0.1, 2.0]))
    X = rng.uniform([-20, -5, 3], [20, 5, 60], (200, 3))
    p = project_points(X, T, CAM, np.full(200, 10.0), np.zeros(200, np.int32), 1.2, 8)
    Tcw = np.linalg.inv(T)
    Xc = X @ Tcw[:3, :3].T + Tcw[:3, 3]
    uv = CAM.project(Xc)
    inside = (Xc[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
    np.testing.assert_array_equal(p.in_view, inside)
    np.testing.assert_allclose(p.uv[inside], uv[inside])
    # A point seen at octave 0 from 10 m is predicted at a coarser octave from closer: log(10/d)/log(1.2).
    d = np.linalg.norm(Xc, axis=1)
    expect = np.clip(np.rint(np.log(10.0 / d) / np.log(1.2)), 0, 7)
    np.testing.assert_array_equal(p.octave[inside], expect[inside])


def test_orientation_consistency_drops_odd_rotations():
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 360, 200)
    b = np.mod(a + 5.0 + rng.normal(0, 2, 200), 360)
    b[:20] = rng.uniform(0, 360, 20)
    keep = orientation_consistent(a, b, 30, 3)
    assert keep[20:].mean() > 0.97
    assert keep[:20].mean() < 0.4


def _features(rng, n=600):
    uv = np.column_stack([rng.uniform(10, 630, n), rng.uniform(10, 470, n)])
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    return Features(uv, np.zeros(n, np.int32), rng.uniform(0, 360, n), np.ones(n), desc)


def test_match_by_projection_finds_the_true_features():
    rng = np.random.default_rng(2)
    feats = _features(rng)
    truth = rng.choice(len(feats), 300, replace=False)
    pred = feats.uv[truth] + rng.normal(0, 3.0, (300, 2))  # predicted projections a few px off
    desc = flip_bits(feats.desc[truth], 20, rng)  # the map's descriptors differ by 20 bits
    rows, fi = match_by_projection(pred, np.zeros(300, np.int32), desc, feats.angle[truth], feats, 12.0, SCALES,
                                   TrackingParams())
    assert len(rows) > 0.95 * 300
    np.testing.assert_array_equal(fi, truth[rows])


def test_match_brute_force_without_prediction():
    rng = np.random.default_rng(3)
    feats = _features(rng)
    truth = rng.choice(len(feats), 200, replace=False)
    desc = flip_bits(feats.desc[truth], 15, rng)
    rows, fi = match_brute_force(desc, feats, TrackingParams())
    assert len(rows) > 0.95 * 200
    np.testing.assert_array_equal(fi, truth[rows])


def test_stereo_point_covariance_matches_monte_carlo():
    rng = np.random.default_rng(4)
    uv = np.array([[400.0, 300.0]])
    d = np.array([10.0])
    X, C = stereo_point_covariance(CAM, uv, d, np.array([0.8]), np.array([0.3]))
    np.testing.assert_allclose(X[0], CAM.backproject(uv, CAM.bf / d)[0])
    n = 20000
    uvs = uv + rng.normal(0, 0.8, (n, 2))
    ds = d + rng.normal(0, 0.3, n)
    Xs = CAM.backproject(uvs, CAM.bf / ds)
    C_mc = np.cov(Xs.T)
    np.testing.assert_allclose(np.sqrt(np.diag(C[0])), np.sqrt(np.diag(C_mc)), rtol=0.05)


def test_map_point_fusion_is_the_information_weighted_mean():
    pts = MapPoints(capacity=2)
    C1, C2 = np.diag([1.0, 2.0, 4.0]), np.diag([4.0, 2.0, 1.0])
    x1, x2 = np.array([1.0, 2.0, 3.0]), np.array([2.0, 0.0, 5.0])
    ids = pts.add(np.array([x1, x1 + 1, x1 + 2]), np.array([C1] * 3), np.zeros((3, 32), np.uint8), np.zeros(3),
                  np.zeros(3, np.int32), np.ones(3), np.zeros(3, bool), kf_id=0)  # grows beyond capacity 2
    assert pts.n == 3 and list(ids) == [0, 1, 2]
    pts.fuse(np.array([0]), x2[None], C2[None])
    I1, I2 = np.linalg.inv(C1), np.linalg.inv(C2)
    expect = np.linalg.solve(I1 + I2, I1 @ x1 + I2 @ x2)
    np.testing.assert_allclose(pts.pos[0], expect)
    np.testing.assert_allclose(pts.covariance(np.array([0]))[0], np.linalg.inv(I1 + I2))
    np.testing.assert_allclose(pts.pos[1], x1 + 1)


def test_cull_removes_points_rarely_found():
    pts = MapPoints()
    pts.add(np.zeros((2, 3)) + [0, 0, 5], np.array([np.eye(3)] * 2), np.zeros((2, 32), np.uint8), np.zeros(2),
            np.zeros(2, np.int32), np.ones(2), np.zeros(2, bool), kf_id=0)
    pts.n_visible[:2] = 10
    pts.n_found[:2] = [1, 8]
    pts.n_obs[:2] = [1, 3]
    assert pts.cull(newest_kf=3, min_found_ratio=0.25, after_keyframes=2) == 1
    assert list(pts.alive[:2]) == [False, True]
    assert list(pts.local_ids(newest_kf=3, window=10)) == [1]


def test_compact_keeps_selected_points_and_maps_ids():
    pts = MapPoints()
    pos = np.arange(15.0).reshape(5, 3)
    pts.add(pos, np.array([np.eye(3)] * 5), np.zeros((5, 32), np.uint8), np.zeros(5), np.zeros(5, np.int32),
            np.ones(5), np.zeros(5, bool), kf_id=0)
    new_id = pts.compact(np.array([True, False, True, False, True]))
    assert pts.n == 3 and list(new_id) == [0, -1, 1, -1, 2]
    np.testing.assert_array_equal(pts.pos[:3], pos[[0, 2, 4]])
    assert pts.alive[:3].all() and not pts.alive[3:5].any()


def test_candidates_best_two_matches_numpy_reference():
    """The compiled best-two pass over k-d tree candidates equals the numpy formulation (octave check, Hamming
    distances, argmin first on ties, second smallest) it replaced."""
    from vslam.tracking.features import hamming_pairs
    from vslam.tracking.stereo_matching import NO_MATCH_DISTANCE, best_two
    from vslam.tracking.association import _candidates_best_two

    rng = np.random.default_rng(5)
    n, q, k = 300, 200, 12
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    desc[1::7] = desc[::7][: len(desc[1::7])]  # duplicated descriptors: ties in the Hamming distance
    octave = rng.integers(0, 7, n)
    dq = rng.integers(0, 256, (q, 32), dtype=np.uint8)
    oq = rng.integers(0, 7, q)
    cand = rng.integers(0, n, (q, k))
    dist_px = np.sort(rng.uniform(0, 20, (q, k)), axis=1)
    dist_px[rng.random((q, k)) < 0.2] = np.inf
    cand[np.isinf(dist_px)] = n  # cKDTree's "missing" index
    r = rng.uniform(5, 15, q)
    ok = dist_px <= r[:, None]
    c0 = np.where(ok, cand, 0)
    ok &= np.abs(octave[c0] - oq[:, None]) <= 1
    dist = np.full(cand.shape, NO_MATCH_DISTANCE, np.int32)
    qi, ki = np.nonzero(ok)
    dist[qi, ki] = hamming_pairs(dq, qi, desc, c0[qi, ki])
    j, best, second = best_two(dist)
    bf, b, s = _candidates_best_two(cand, dist_px, r, oq, dq.view(np.uint64), octave, desc.view(np.uint64),
                                    NO_MATCH_DISTANCE)
    has = best < NO_MATCH_DISTANCE
    np.testing.assert_array_equal(b, best)
    np.testing.assert_array_equal(s, second)
    np.testing.assert_array_equal(bf[has], c0[np.arange(q), j][has])
    np.testing.assert_array_equal(bf[~has], -1)


def test_grid_nearest_equals_brute_force_and_the_kd_tree_where_unambiguous():
    from scipy.spatial import cKDTree

    from vslam.tracking.association import _grid_nearest

    rng = np.random.default_rng(4)
    # Integer pixels (level-0 keypoints) and fractional ones: equal Chebyshev distances are common.
    feat = np.vstack([rng.integers(0, 400, (600, 2)).astype(float), rng.uniform(0, 400, (600, 2))])
    q = np.vstack([rng.integers(-20, 420, (300, 2)).astype(float), rng.uniform(-20, 420, (300, 2))])
    tree = cKDTree(feat)
    for bound, k in ((6.0, 4), (12.0, 12), (30.0, 32)):
        b = np.full(len(q), bound)
        for cell in (8.0, 32.0):
            dist, cand, amb = _grid_nearest(q, b, feat, k, cell)
            d_t, c_t = tree.query(q, k=k, distance_upper_bound=bound, p=np.inf)
            for i in range(len(q)):
                if amb[i]:
                    assert np.isfinite(d_t[i, -1]) and d_t[i, -1] == dist[i, -1]
                    continue
                # the same (index, distance) set; order by distance (ties by index here, the tree's own there)
                assert set(zip(cand[i].tolist(), dist[i].tolist())) == set(zip(c_t[i].tolist(), d_t[i].tolist()))
                assert np.all(np.diff(dist[i][np.isfinite(dist[i])]) >= 0)
            assert (~amb).sum() > 0.5 * len(q)
            # Every query, ties included: the first k by (distance, index) of a brute-force search.
            d_all = np.abs(q[:, None, :] - feat[None, :, :]).max(axis=2)
            for i in range(len(q)):
                inside = np.flatnonzero(d_all[i] < bound)
                first = inside[np.lexsort((inside, d_all[i, inside]))][:k]
                np.testing.assert_array_equal(cand[i, :len(first)], first)
                np.testing.assert_array_equal(dist[i, :len(first)], d_all[i, first])
                assert np.all(cand[i, len(first):] == len(feat))
