"""Loop closure: vocabulary, BoW database, geometric verification, detector (synthetic and real KITTI images)."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.errors import VslamError
from vslam.geometry import StereoCamera, rotation_angle, se3_exp, se3_inverse, se3_log
from vslam.loop import BinaryVocabulary, BowDatabase, LoopConfig, LoopDetector
from vslam.loop.hamming import hamming_distance, pairwise_hamming
from vslam.loop.two_view_ba import residuals_and_jacobians, two_view_bundle_adjustment
from vslam.loop.verification import KeyframeFeatures, verify_relative_pose

CAM = StereoCamera(fx=718.856, fy=718.856, cx=607.1928, cy=185.2157, baseline=0.53716, width=1241, height=376)


def pose_error(T_est: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) of T_ref^-1 T_est."""
    E = se3_inverse(T_ref) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E[:3, :3])))


# ---------------------------------------------------------------- Hamming, vocabulary, database


def test_hamming_matches_bit_count():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    ref = np.unpackbits(a[:, None, :] ^ b[None, :, :], axis=2).sum(axis=2)
    np.testing.assert_array_equal(pairwise_hamming(a, b, chunk=7), ref)
    np.testing.assert_array_equal(hamming_distance(a[:40], b), ref[np.arange(40), np.arange(40)])


def _descriptor_sets(rng, n_sets=6, n=400):
    """Images whose descriptors are noisy copies of a few shared prototypes (so words are meaningful)."""
    protos = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    sets = []
    for _ in range(n_sets):
        own = rng.choice(len(protos), 80, replace=False)  # each image sees a part of the world
        d = protos[own[rng.integers(0, len(own), n)]].copy()
        flips = rng.integers(0, 256, (n, 4))
        bits = np.unpackbits(d, axis=1)
        bits[np.arange(n)[:, None], flips] ^= 1
        sets.append(np.packbits(bits, axis=1))
    return sets


def test_vocabulary_training_is_seeded_and_round_trips(tmp_path):
    sets = _descriptor_sets(np.random.default_rng(1))
    voc = BinaryVocabulary.train(sets, branching=8, depth=3, seed=5)
    again = BinaryVocabulary.train(sets, branching=8, depth=3, seed=5)
    np.testing.assert_array_equal(voc.centroids, again.centroids)
    assert 50 < voc.size <= 8**3
    back = BinaryVocabulary.load(voc.save(tmp_path / "voc.npz"))
    np.testing.assert_array_equal(back.words(sets[0]), voc.words(sets[0]))
    np.testing.assert_allclose(back.idf, voc.idf)
    # Vectorised descent equals a plain per-descriptor descent (nearest child, first on ties) down the tree.
    probe = sets[1][:60]
    ref = []
    for d in probe:
        node = 0
        while voc.children[node, 0] >= 0:
            ch = voc.children[node][voc.children[node] >= 0]
            node = ch[np.argmin([np.unpackbits(d ^ voc.centroids[c]).sum() for c in ch])]
        ref.append(voc.word_of_node[node])
    np.testing.assert_array_equal(voc.words(probe), ref)
    assert np.isin(np.arange(voc.size), voc.words(np.concatenate(sets))).mean() > 0.95
    ids, w = voc.bow(sets[2])
    assert np.all(np.diff(ids) > 0) and abs(w.sum() - 1.0) < 1e-12
    with pytest.raises(VslamError):
        BinaryVocabulary.load(tmp_path / "missing.npz")


def test_flat_vocabulary_assigns_the_nearest_word():
    sets = _descriptor_sets(np.random.default_rng(7))
    voc = BinaryVocabulary.train(sets, branching=64, depth=1, seed=0)
    d = np.concatenate(sets)[::7]
    dist = pairwise_hamming(d, voc.centroids[voc.word_of_node >= 0])
    np.testing.assert_array_equal(dist[np.arange(len(d)), voc.words(d)], dist.min(axis=1))


def test_database_scores_equal_dbow2_l1_formula():
    rng = np.random.default_rng(2)
    sets = _descriptor_sets(rng, n_sets=8)
    voc = BinaryVocabulary.train(sets, branching=8, depth=2, seed=0)
    db = BowDatabase(voc.size)
    dense = []
    for d in sets:
        ids, w = voc.bow(d)
        db.add(ids, w)
        v = np.zeros(voc.size)
        v[ids] = w
        dense.append(v)
    q_ids, q_w = voc.bow(sets[3])
    ref = np.array([1.0 - 0.5 * np.abs(dense[3] - v).sum() for v in dense])
    np.testing.assert_allclose(db.scores(q_ids, q_w), ref, atol=1e-6)
    np.testing.assert_allclose(db.scores(q_ids, q_w, rows=5), ref[:5], atol=1e-6)
    assert abs(ref[3] - 1.0) < 1e-12 and ref.min() < 0.5


# ---------------------------------------------------------------- verification Jacobians


def test_two_view_jacobians_match_numeric():
    rng = np.random.default_rng(3)
    T = se3_exp(np.r_[rng.normal(scale=0.1, size=3), rng.normal(scale=1.0, size=3)])
    Y = np.c_[rng.uniform(-5, 5, (20, 2)), rng.uniform(8, 30, 20)]
    m_i, m_j = rng.uniform(0, 500, (20, 3)), rng.uniform(0, 500, (20, 3))
    has_i, has_j = rng.random(20) < 0.7, rng.random(20) < 0.7
    args = (m_i, has_i, m_j, has_j, CAM.K, CAM.baseline)
    r_i, r_j, Ji_Y, Jj_d, Jj_Y, _ = residuals_and_jacobians(T, Y, *args)
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        rp = residuals_and_jacobians(T @ se3_exp(d), Y, *args)[1]
        rm = residuals_and_jacobians(T @ se3_exp(-d), Y, *args)[1]
        np.testing.assert_allclose(Jj_d[:, :, k], (rp - rm) / (2 * h), rtol=1e-5, atol=1e-4)
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        pp, pm = residuals_and_jacobians(T, Y + d, *args), residuals_and_jacobians(T, Y - d, *args)
        np.testing.assert_allclose(Ji_Y[:, :, k], (pp[0] - pm[0]) / (2 * h), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(Jj_Y[:, :, k], (pp[1] - pm[1]) / (2 * h), rtol=1e-5, atol=1e-4)
    assert np.all(r_i[~has_i, 2] == 0) and np.all(r_j[~has_j, 2] == 0)  # no depth: no u_right residual


def test_two_view_bundle_adjustment_recovers_exact_pose():
    rng = np.random.default_rng(5)
    T_true = se3_exp(np.r_[0.05, -0.1, 0.02, 0.8, -0.2, 3.0])
    Y_true = np.c_[rng.uniform(-10, 10, (150, 2)), rng.uniform(5, 60, 150)]
    m_i = CAM.project_stereo(Y_true)
    m_j = CAM.project_stereo((Y_true - T_true[:3, 3]) @ T_true[:3, :3])
    has_i, has_j = rng.random(150) < 0.6, rng.random(150) < 0.6
    has_i |= ~has_j
    start = T_true @ se3_exp(np.r_[0.01, 0.01, -0.01, 0.2, 0.1, -0.3])
    Y0 = Y_true * rng.uniform(0.9, 1.1, (150, 1))
    T, Y, info = two_view_bundle_adjustment(start, Y0, m_i, has_i, m_j, has_j, CAM.K, CAM.baseline, iterations=20)
    dt, dr = pose_error(T, T_true)
    assert dt < 1e-6 and dr < 1e-5  # degrees; arccos-based angle resolves ~1e-6 deg near zero
    np.testing.assert_allclose(Y, Y_true, atol=1e-5)
    assert np.linalg.eigvalsh(info).min() > 0


# ---------------------------------------------------------------- detector on synthetic keyframes


def _observe(rng, points_w, desc, T_w_c, px_noise=0.3, right_px_noise=0.3, bit_flips=3, no_depth=0.2):
    """Keyframe arrays (uv, descriptors, points_c) of world points seen from T_w_c: independent Gaussian pixel noise
    on u, v (left) and u_right, triangulated by disparity; `no_depth` of the points lose their depth."""
    p_c = (se3_inverse(T_w_c) @ np.c_[points_w, np.ones(len(points_w))].T).T[:, :3]
    uv = CAM.project(p_c)
    vis = (p_c[:, 2] > 1) & (uv[:, 0] > 0) & (uv[:, 0] < CAM.width) & (uv[:, 1] > 0) & (uv[:, 1] < CAM.height)
    n = int(vis.sum())
    noise = rng.normal(scale=px_noise, size=(n, 2))
    uv = uv[vis] + noise
    disparity = CAM.bf / p_c[vis, 2] + noise[:, 0] - rng.normal(scale=right_px_noise, size=n)
    pts = CAM.backproject(uv, CAM.bf / disparity)
    pts[rng.random(n) < no_depth] = np.nan
    bits = np.unpackbits(desc[vis], axis=1)
    bits[np.arange(n)[:, None], rng.integers(0, 256, (n, bit_flips))] ^= 1
    return uv, np.packbits(bits, axis=1), pts


def _random_scene(rng, n=400):
    pts = np.c_[rng.uniform(-20, 20, n), rng.uniform(-3, 3, n), rng.uniform(5, 40, n)]
    return pts, rng.integers(0, 256, (n, 32), dtype=np.uint8)


def _synthetic_run(revisit: bool, seed: int = 4):
    rng = np.random.default_rng(seed)
    cfg = LoopConfig(vocabulary_train_keyframes=4, min_separation=5, seed=seed)
    det = LoopDetector(cfg, CAM)
    scene_a = _random_scene(rng)
    X0 = np.eye(4)
    Xq = se3_exp(np.r_[0.02, -0.15, 0.01, 1.2, -0.1, 2.5])  # revisit 2.8 m away, 9 deg yaw
    found = []
    found += det.add_keyframe(0, *_observe(rng, *scene_a, X0))
    for k in range(1, 7):  # unrelated places in between
        found += det.add_keyframe(k, *_observe(rng, *_random_scene(rng), se3_exp(np.r_[0, 0, 0, 0, 0, 10.0 * k])))
    last = scene_a if revisit else _random_scene(rng)
    found += det.add_keyframe(7, *_observe(rng, *last, Xq))
    return found, se3_inverse(X0) @ Xq


def test_synthetic_revisit_recovers_relative_pose():
    loops, T_gt = _synthetic_run(revisit=True)
    assert [(c.i, c.j) for c in loops] == [(0, 7)]
    dt, dr = pose_error(loops[0].T_ij, T_gt)
    print(f"synthetic loop: {dt * 100:.3f} cm, {dr:.4f} deg, {loops[0].inliers} inliers, score {loops[0].score:.2f}")
    assert dt < 0.01 and dr < 0.1, (dt, dr)
    assert loops[0].inliers >= 100
    info = loops[0].information
    assert info.shape == (6, 6) and np.allclose(info, info.T) and np.linalg.eigvalsh(info).min() > 0


def test_synthetic_unrelated_keyframes_give_no_loop():
    loops, _ = _synthetic_run(revisit=False)
    assert loops == []


def test_information_matches_monte_carlo_spread():
    """The 6x6 information predicts the scatter of T_ij over pixel-noise draws (variance ratio per axis near 1)."""
    rng = np.random.default_rng(9)
    points_w, desc = _random_scene(rng, 300)
    Xq = se3_exp(np.r_[0.0, 0.05, 0.0, 0.5, 0.0, 1.5])
    errs, infos = [], []
    for trial in range(16):
        r = np.random.default_rng(100 + trial)
        # 1 px noise on u, v and u_right in both keyframes: the noise model the information assumes.
        cand = KeyframeFeatures(0, *_observe(r, points_w, desc, np.eye(4), 1.0, 1.0, 0, 0.3))
        query = KeyframeFeatures(1, *_observe(r, points_w, desc, Xq, 1.0, 1.0, 0, 0.3))
        rel = verify_relative_pose(query, cand, CAM, reprojection_px=5.0, pixel_sigma=1.0)
        assert rel is not None
        errs.append(se3_log(se3_inverse(Xq) @ rel.T_ij))
        infos.append(rel.information)
    ratio = np.mean(np.square(errs), axis=0) / np.diag(np.linalg.inv(np.mean(infos, axis=0)))
    print("variance ratio measured / predicted per axis:", np.round(ratio, 2))
    assert np.all((ratio > 0.3) & (ratio < 3.0)), ratio  # 16 draws: a variance estimate is good to about ±50 %


def test_config_from_dict_rejects_unknown_keys():
    assert LoopConfig.from_dict({"min_inliers": 25}).min_inliers == 25
    with pytest.raises(VslamError):
        LoopConfig.from_dict({"min_inlier": 25})
