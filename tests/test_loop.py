"""Loop closure: vocabulary, BoW database, geometric verification, detector (synthetic and real KITTI images)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import data_path
from vslam.errors import VslamError
from vslam.tracking.features import hamming
from vslam.geometry import StereoCamera, rotation_angle, se3_exp, se3_inverse, se3_log
from vslam.loop import BinaryVocabulary, BowDatabase, LoopConfig, LoopDetector
from vslam.loop.database import DENSE_MAX_WORDS
from vslam.loop.hamming import (NO_MATCH, FeatureGroups, cluster_bit_counts, descend, group_best_two, nearest,
                                pairwise_hamming)
from vslam.loop.verification import (
    KeyframeFeatures, match_descriptors, pnp_ransac_iterations, two_view_problem, verify_relative_pose,
)
from vslam.mapping.local_ba import observation_chi2, pose_information, solve_bundle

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
    np.testing.assert_array_equal(hamming(a[:40], b), ref[np.arange(40), np.arange(40)])


def test_compiled_hamming_passes_equal_the_bit_count_definitions():
    """nearest, group_best_two and cluster_bit_counts against brute force on unpacked bits (ties included: the
    descriptors are drawn from a few patterns so equal distances occur)."""
    rng = np.random.default_rng(3)
    base = rng.integers(0, 256, (6, 32), dtype=np.uint8)
    a = base[rng.integers(0, 6, 300)] ^ (rng.random((300, 32)) < 0.02).astype(np.uint8)
    c = base[rng.integers(0, 6, 9)]
    D = np.unpackbits(a[:, None, :] ^ c[None, :, :], axis=2).sum(axis=2)
    label, dist = nearest(a, c)
    np.testing.assert_array_equal(label, np.argmin(D, axis=1))
    np.testing.assert_array_equal(dist, D.min(axis=1))
    gq, gt = rng.integers(0, 4, 300), rng.integers(0, 5, 9)  # group 4 has no query, some queries may lack train
    best, d1, d2 = group_best_two(a, gq, c, gt)
    # The per-keyframe index gives the same answers (query groups 0-3, train groups 0-4, index built for 6 labels)
    for got, want in zip(group_best_two(a, FeatureGroups.of(gq, 6), c, FeatureGroups.of(gt, 6)), (best, d1, d2)):
        np.testing.assert_array_equal(got, want)
    for i in range(len(a)):
        cand = np.flatnonzero(gt == gq[i])
        if len(cand) == 0:
            assert best[i] == -1 and d1[i] == NO_MATCH
            continue
        ds = D[i, cand]
        assert best[i] == cand[np.argmin(ds)] and d1[i] == ds.min()
        assert d2[i] == (np.sort(ds)[1] if len(cand) > 1 else NO_MATCH)
    lab = rng.integers(0, 4, 300)
    bits = np.unpackbits(a, axis=1)
    np.testing.assert_array_equal(cluster_bit_counts(a, lab, 4), np.stack([bits[lab == k].sum(0) for k in range(4)]))


def test_tree_descent_picks_the_nearest_child_at_every_level():
    rng = np.random.default_rng(4)
    voc = BinaryVocabulary.train(_descriptor_sets(rng), branching=4, depth=3, seed=0)
    q = _descriptor_sets(rng, n_sets=1)[0]
    leaf, at1 = descend(q, voc.centroids, voc.children, voc.depth, 1)
    for i in range(len(q)):
        node, path = 0, []
        while voc.children[node, 0] >= 0:
            ch = voc.children[node][voc.children[node] >= 0]
            node = int(ch[np.argmin(hamming(q[i][None], voc.centroids[ch]))])
            path.append(node)
        assert leaf[i] == node and at1[i] == path[0]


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


@pytest.mark.parametrize("dense", [True, False])
def test_database_scores_equal_dbow2_l1_formula(dense):
    rng = np.random.default_rng(2)
    sets = _descriptor_sets(rng, n_sets=8)
    voc = BinaryVocabulary.train(sets, branching=8, depth=2, seed=0)
    db = BowDatabase(voc.size, dense=dense)
    assert db.dense == dense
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


def test_database_layouts_give_identical_scores_past_the_table_growth():
    # The dense word-major table (small vocabularies) and the entry list (large ones) add the same terms in the
    # same order; 150 rows grow the table's capacity (64) twice. Oracle for both: 1 - 0.5 |q - d|_1.
    rng = np.random.default_rng(5)
    n_words = 300
    dense, sparse = BowDatabase(n_words), BowDatabase(n_words, dense=False)
    assert dense.dense and not sparse.dense and BowDatabase(DENSE_MAX_WORDS + 1).dense is False
    vectors = []
    for _ in range(150):
        k = int(rng.integers(1, n_words))
        ids = np.sort(rng.choice(n_words, k, replace=False))
        w = rng.random(k)
        w /= w.sum()
        dense.add(ids, w)
        sparse.add(ids, w)
        v = np.zeros(n_words)
        v[ids] = np.float32(w)
        vectors.append(v)
    for _ in range(5):
        k = int(rng.integers(1, n_words))
        q_ids = np.sort(rng.choice(n_words, k, replace=False))
        q_w = rng.random(k)
        q_w /= q_w.sum()
        q = np.zeros(n_words)
        q[q_ids] = np.float32(q_w)
        ref = np.array([np.minimum(q, v).sum() for v in vectors])
        for rows in (None, 77, 1):
            a, b = dense.scores(q_ids, q_w, rows=rows), sparse.scores(q_ids, q_w, rows=rows)
            np.testing.assert_array_equal(a, b)
            np.testing.assert_allclose(a, ref[: len(a)], atol=1e-6)
        np.testing.assert_allclose(1.0 - 0.5 * np.abs(q / q.sum() - vectors[9] / vectors[9].sum()).sum(),
                                   dense.scores(q_ids, q_w)[9], atol=1e-5)


def test_grouped_matching_equals_brute_force_in_one_group_and_finds_true_pairs():
    rng = np.random.default_rng(12)
    train = rng.integers(0, 256, (500, 32), dtype=np.uint8)
    perm = rng.permutation(500)[:300]
    bits = np.unpackbits(train[perm], axis=1)
    bits[np.arange(300)[:, None], rng.integers(0, 256, (300, 8))] ^= 1  # 8 bit flips per copy
    query = np.packbits(bits, axis=1)
    bf = match_descriptors(query, train, 0.8, 64)
    one = match_descriptors(query, train, 0.8, 64, np.zeros(300, int), np.zeros(500, int))
    np.testing.assert_array_equal(np.sort(bf[0]), np.sort(one[0]))
    np.testing.assert_array_equal(bf[1][np.argsort(bf[0])], one[1][np.argsort(one[0])])
    voc = BinaryVocabulary.train([train], branching=8, depth=3, seed=0)
    _, gq = voc.assign(query, 2)
    _, gt = voc.assign(train, 2)
    q, t = match_descriptors(query, train, 0.8, 64, gq, gt)
    assert np.all(perm[q] == t)  # every guided match is a true one
    assert len(q) > 0.4 * len(query)  # and most copies stay in their original's node


# ---------------------------------------------------------------- verification Jacobians


def test_pnp_ransac_iterations_find_an_acceptable_pose_with_999_confidence():
    # 50 matches, 40 inliers needed: ratio >= 0.8, 5-point EPnP samples; the smallest N with 1 - (1 - 0.8^5)^N >= 0.999.
    assert pnp_ransac_iterations(50, 40, 300) == 18
    for n in (40, 45, 60, 100, 133):
        N, w = pnp_ransac_iterations(n, 40, 10**6), 40 / n
        assert 1 - (1 - w**5) ** N >= 0.999 > 1 - (1 - w**5) ** (N - 1) or N == 1
    assert pnp_ransac_iterations(40, 40, 300) == 1  # every match must be an inlier
    assert pnp_ransac_iterations(1000, 40, 300) == 300  # the cap


def _two_view_scene(rng, n: int, depth_fraction: float = 0.6):
    """Exact stereo measurements of n points (candidate frame) from the candidate (identity) and a query at T_true,
    each keyframe with depth for about depth_fraction of them (every point with depth in at least one)."""
    T_true = se3_exp(np.r_[0.05, -0.1, 0.02, 0.8, -0.2, 3.0])
    Y_true = np.c_[rng.uniform(-10, 10, (n, 2)), rng.uniform(5, 60, n)]
    m_i = CAM.project_stereo(Y_true)
    m_j = CAM.project_stereo((Y_true - T_true[:3, 3]) @ T_true[:3, :3])
    has_i, has_j = rng.random(n) < depth_fraction, rng.random(n) < depth_fraction
    has_i |= ~has_j
    m_i[~has_i, 2] = m_j[~has_j, 2] = np.nan
    return T_true, Y_true, m_i, has_i, m_j, has_j


def test_two_view_bundle_adjustment_recovers_exact_pose():
    rng = np.random.default_rng(5)
    T_true, Y_true, m_i, has_i, m_j, has_j = _two_view_scene(rng, 150)
    start = T_true @ se3_exp(np.r_[0.01, 0.01, -0.01, 0.2, 0.1, -0.3])
    Y0 = Y_true * rng.uniform(0.9, 1.1, (150, 1))
    prob = two_view_problem(start, Y0, m_i, has_i, m_j, has_j, pixel_sigma=1.0)
    res = solve_bundle(prob, CAM, iterations=20, min_gain=1e-12)
    np.testing.assert_array_equal(res.poses[0], np.eye(4))  # the candidate is the fixed gauge
    dt, dr = pose_error(res.poses[1], T_true)
    assert dt < 1e-6 and dr < 1e-5  # degrees; arccos-based angle resolves ~1e-6 deg near zero
    np.testing.assert_allclose(res.points, Y_true, atol=1e-5)
    assert res.inliers.all()


def test_two_view_information_is_the_marginal_hessian_over_pixel_sigma_squared():
    """pose_information of the two-view problem at an exact solution equals the numeric Hessian of ½ Σ chi2 over
    (query pose, points) with the points eliminated, and scales as 1 / pixel_sigma^2."""
    rng = np.random.default_rng(8)
    n = 12
    T_true, Y_true, m_i, has_i, m_j, has_j = _two_view_scene(rng, n)
    prob = two_view_problem(T_true, Y_true, m_i, has_i, m_j, has_j, pixel_sigma=1.0)
    res = solve_bundle(prob, CAM, iterations=1)
    info = pose_information(prob, res, CAM)

    def cost(x: np.ndarray) -> float:
        poses = np.stack([np.eye(4), T_true @ se3_exp(x[:6])])
        return 0.5 * float(np.sum(observation_chi2(prob, CAM, poses, Y_true + x[6:].reshape(n, 3))[0]))

    dim, h = 6 + 3 * n, 1e-4
    H = np.zeros((dim, dim))
    for a in range(dim):
        for b in range(a, dim):
            ea, eb = np.eye(dim)[a] * h, np.eye(dim)[b] * h
            H[a, b] = H[b, a] = (cost(ea + eb) - cost(ea - eb) - cost(eb - ea) + cost(-ea - eb)) / (4 * h * h)
    marginal = H[:6, :6] - H[:6, 6:] @ np.linalg.solve(H[6:, 6:], H[6:, :6])
    np.testing.assert_allclose(info, marginal, rtol=2e-3, atol=1e-3 * np.abs(marginal).max())
    prob2 = two_view_problem(T_true, Y_true, m_i, has_i, m_j, has_j, pixel_sigma=2.0)
    np.testing.assert_allclose(pose_information(prob2, solve_bundle(prob2, CAM, iterations=1), CAM), info / 4,
                               rtol=1e-6)  # the points' 1e-9 ridge does not scale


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


def test_synthetic_runs_are_deterministic():
    a, _ = _synthetic_run(revisit=True)
    b, _ = _synthetic_run(revisit=True)
    assert len(a) == len(b) == 1
    np.testing.assert_array_equal(a[0].T_ij, b[0].T_ij)
    np.testing.assert_array_equal(a[0].information, b[0].information)


def test_detector_with_a_vocabulary_file_queries_from_the_first_keyframe(tmp_path):
    rng = np.random.default_rng(11)
    scenes = [_random_scene(rng) for _ in range(4)]
    voc = BinaryVocabulary.train([d for _, d in scenes], branching=8, depth=3, seed=0)
    path = voc.save(tmp_path / "voc.npz")
    det = LoopDetector(LoopConfig(vocabulary_path=str(path), min_separation=2), CAM)
    assert det.add_keyframe(0, *_observe(rng, *scenes[0], np.eye(4))) == []
    assert det.add_keyframe(1, *_observe(rng, *scenes[1], np.eye(4))) == []
    loops = det.add_keyframe(2, *_observe(rng, *scenes[0], se3_exp(np.r_[0, 0.05, 0, 0.5, 0, 1.0])))
    assert [(c.i, c.j) for c in loops] == [(0, 2)]
    with pytest.raises(VslamError):
        det.add_keyframe(3, np.zeros((5, 2)), np.zeros((5, 16), np.uint8), np.zeros((5, 3)))  # 16-byte descriptors
    with pytest.raises(VslamError):
        det.add_keyframe(2, *_observe(rng, *scenes[1], np.eye(4)))  # id already used
    with pytest.raises(VslamError):
        LoopDetector(LoopConfig(vocabulary_path=str(tmp_path / "none.npz")), CAM)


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
        # 1 px noise on u, v and u_right in both keyframes; the information assumes 1 px on u, v and sqrt(2) px on
        # the disparity (the same marginals, without the correlation of u and the disparity).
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


# ---------------------------------------------------------------- real images (KITTI), stereo points made here


def stereo_features(left: np.ndarray, right: np.ndarray, cam: StereoCamera, n_features: int = 2000):
    """ORB keypoints (N, 2), descriptors (N, 32) and left-camera points (N, 3) (NaN without depth) of a rectified
    pair: row-constrained Hamming matching, then sub-pixel disparity from a zero-mean SAD parabola fit (11x11)."""
    import cv2

    orb = cv2.ORB_create(nfeatures=n_features, fastThreshold=10)
    kl, dl = orb.detectAndCompute(left, None)
    kr, dr = orb.detectAndCompute(right, None)
    ul = np.array([k.pt for k in kl])
    ur = np.array([k.pt for k in kr])
    octave = np.array([k.octave for k in kl])
    D = pairwise_hamming(dl, dr).astype(np.float64)
    disp = ul[:, None, 0] - ur[None, :, 0]
    rows_ok = np.abs(ul[:, None, 1] - ur[None, :, 1]) <= 2.0 * 1.2 ** octave[:, None]
    D[~(rows_ok & (disp > 0.5) & (disp < 150))] = np.inf
    best = np.argmin(D, axis=1)
    d1 = D[np.arange(len(D)), best]
    D[np.arange(len(D)), best] = np.inf
    good = (d1 <= 50) & (d1 < 0.9 * D.min(axis=1))

    half, search = 5, 2
    h, w = left.shape
    u0, v0 = np.round(ul[:, 0]).astype(int), np.round(ul[:, 1]).astype(int)
    d0 = np.round(ul[:, 0] - ur[best, 0]).astype(int)
    good &= (v0 - half >= 0) & (v0 + half < h) & (u0 + half < w) & (u0 - d0 - half - search >= 0)
    idx = np.flatnonzero(good)
    off = np.arange(-half, half + 1)
    rows = v0[idx, None, None] + off[None, :, None]
    cols = u0[idx, None, None] + off[None, None, :]
    patch_l = left[rows, cols].astype(np.float32)
    patch_l -= patch_l.mean(axis=(1, 2), keepdims=True)
    sad = []
    for s in range(-search, search + 1):
        patch_r = right[rows, cols - (d0[idx, None, None] + s)].astype(np.float32)
        sad.append(np.abs(patch_l - (patch_r - patch_r.mean(axis=(1, 2), keepdims=True))).sum(axis=(1, 2)))
    sad = np.stack(sad, axis=1)
    k = np.argmin(sad, axis=1)
    kk = np.clip(k, 1, 2 * search - 1)
    a, b, c = (sad[np.arange(len(idx)), kk + o] for o in (-1, 0, 1))
    denom = a - 2 * b + c
    frac = np.where(denom > 0, 0.5 * (a - c) / np.where(denom > 0, denom, 1.0), 0.0)
    disparity = d0[idx] + (kk - search) + frac
    ok = (k > 0) & (k < 2 * search) & (np.abs(frac) <= 1) & (disparity > 0.5)
    pts = np.full((len(kl), 3), np.nan)
    pts[idx[ok]] = cam.backproject(ul[idx[ok]], cam.bf / disparity[ok])
    return ul, dl, pts


def _kitti_clip(name: str):
    """(camera, T_w_c ground truth (N, 4, 4), loader frame -> (left, right)) of a KITTI clip in ../shared/data."""
    import cv2

    from vslam.geometry import make_pose

    if name == "S2":
        seq = data_path("kitti_odometry", "sequences", "S2")
        P = np.loadtxt(data_path("kitti_odometry", "poses", "S2.txt")).reshape(-1, 3, 4)
        calib = {l.split(":")[0]: np.array(l.split()[1:], float).reshape(3, 4) for l in open(seq / "calib.txt")}
        P0, P1 = calib["P0"], calib["P1"]
        paths = lambda i: (seq / "image_0" / f"{i:06d}.png", seq / "image_1" / f"{i:06d}.png")  # noqa: E731
        size = (1241, 376)
    else:
        day = data_path("kitti_raw", "2011_09_26")
        drive = day / "2011_09_26_drive_0001_sync"
        P = np.loadtxt(data_path("kitti_raw", "ground_truth", "2011_09_26_drive_0001_sync.txt")).reshape(-1, 3, 4)
        rows = {l.split(":")[0]: l.split()[1:] for l in open(day / "calib_cam_to_cam.txt") if ":" in l}
        P0, P1 = (np.array(rows[k], float).reshape(3, 4) for k in ("P_rect_00", "P_rect_01"))
        paths = lambda i: tuple(drive / d / "data" / f"{i:010d}.png" for d in ("image_00", "image_01"))  # noqa: E731
        size = (1242, 375)
    cam = StereoCamera(P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2], -P1[0, 3] / P1[0, 0], *size)
    T = make_pose(P[:, :, :3], P[:, :, 3])
    load = lambda i: tuple(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths(i))  # noqa: E731
    return cam, T, load


_FEATURES: dict = {}


def _keyframe(clip: str, i: int) -> KeyframeFeatures:
    """Stereo features of frame i of a clip (cached across tests of this module)."""
    if (clip, i) not in _FEATURES:
        cam, _, load = _kitti_clip(clip)
        _FEATURES[(clip, i)] = KeyframeFeatures(i, *stereo_features(*load(i), cam))
    return _FEATURES[(clip, i)]


def _pair_errors(clip: str, pairs):
    cam, T, _ = _kitti_clip(clip)
    out = []
    for a, b in pairs:
        rel = verify_relative_pose(_keyframe(clip, b), _keyframe(clip, a), cam)
        assert rel is not None, f"{clip}: frames {a} and {b} were not verified"
        gt = se3_inverse(T[a]) @ T[b]
        dt, dr = pose_error(rel.T_ij, gt)
        t, t_gt = rel.T_ij[:3, 3], gt[:3, 3]
        direction = np.degrees(np.arccos(np.clip(t @ t_gt / np.linalg.norm(t) / np.linalg.norm(t_gt), -1, 1)))
        out.append((a, b, dt, dr, direction, np.linalg.norm(t) / np.linalg.norm(t_gt), rel.inliers))
        print(f"{clip} {a:3d}->{b:3d}: |t_gt| {np.linalg.norm(t_gt):.2f} m, error {dt * 100:.1f} cm, {dr:.3f} deg, "
              f"direction {direction:.2f} deg, scale {out[-1][5]:.3f}, {rel.inliers} inliers")
    return np.array(out)


@pytest.mark.slow
def test_kitti_raw_revisit_pose_matches_ground_truth():
    """Urban drive 0001 (self-consistent calibration, near structure): pairs 3 frames (about 3 m) apart agree with
    the OXTS ground truth, whose own per-frame noise is a few cm. Over all 105 such pairs we measured a median
    of 4.3 cm / 0.025 deg, a maximum of 17 cm / 0.085 deg."""
    e = _pair_errors("raw", [(a, a + 3) for a in range(0, 105, 7)])
    assert np.median(e[:, 2]) < 0.06 and e[:, 2].max() < 0.20, e[:, 2]
    assert e[:, 3].max() < 0.15, e[:, 3]


@pytest.mark.slow
def test_kitti_s2_revisit_pose_matches_ground_truth():
    """Highway S2 (distant structure): rotation to < 0.5 deg, the translation direction to a few degrees.

    The translation length is not held to cm here: on this clip every stereo method measures the motion longer
    than the ground truth (LIBVISO2 and ORB-SLAM3 by 6-7 %, README of the data), and a GT-free self-calibration
    of a disparity offset in the two-view adjustment gives +0.47 px here against -0.02 px on drive 0001; with
    distant points that inflates metric translation by 10-30 %, which the bound below allows and documents.
    """
    e = _pair_errors("S2", [(0, 3), (8, 11), (16, 19), (24, 27), (32, 35), (40, 43), (47, 50)])
    assert e[:, 3].max() < 0.5, e[:, 3]
    assert np.median(e[:, 4]) < 1.5 and e[:, 4].max() < 6.0, e[:, 4]
    assert np.all((e[:, 5] > 0.95) & (e[:, 5] < 1.35)), e[:, 5]


# ---------------------------------------------------------------- the built-in synthetic sample with a real loop


def _sample_clip():
    """(camera, T_w_c ground truth, loader) of sequences/sample (KITTI layout); skips when it is not there."""
    import cv2

    from conftest import ROOT
    from vslam.geometry import make_pose

    root = ROOT / "sequences" / "sample"
    seq, poses = root / "sequences" / "00", root / "poses" / "00.txt"
    if not (seq / "calib.txt").is_file() or not poses.is_file():
        pytest.skip(f"built-in sample {root} not found (made by scripts/make_sample.py)")
    calib = {l.split(":")[0]: np.array(l.split()[1:], float).reshape(3, 4) for l in open(seq / "calib.txt")}
    P0, P1 = calib["P0"], calib["P1"]
    first = cv2.imread(str(seq / "image_0" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    cam = StereoCamera(P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2], -P1[0, 3] / P1[0, 0], first.shape[1], first.shape[0])
    P = np.loadtxt(poses).reshape(-1, 3, 4)
    load = lambda i: tuple(  # noqa: E731
        cv2.imread(str(seq / d / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE) for d in ("image_0", "image_1")
    )
    return cam, make_pose(P[:, :, :3], P[:, :, 3]), load


@pytest.mark.slow
def test_sample_loop_found_where_ground_truth_revisits_and_nowhere_else():
    cam, T, load = _sample_clip()
    cfg = LoopConfig()
    det = LoopDetector(cfg, cam)
    frames = list(range(0, len(T), 2))  # every second frame is a keyframe
    loops = []
    for f in frames:
        loops += det.add_keyframe(f, *stereo_features(*load(f), cam))
    loops += det.flush()

    pos = T[frames, :3, 3]
    fwd = T[frames, :3, 2]
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    heading = np.degrees(np.arccos(np.clip(fwd @ fwd.T, -1, 1)))
    k = np.arange(len(frames))
    older = k[None, :] <= k[:, None] - cfg.min_separation
    revisit = ((dist < 2.0) & (heading < 30) & older).any(axis=1)  # ground truth: the camera is back at a place
    assert revisit.any(), "the sample has no revisit in its ground truth"

    idx = {f: n for n, f in enumerate(frames)}
    errors = []
    for c in loops:
        a, b = idx[c.i], idx[c.j]
        assert dist[b, a] < 8.0 and heading[b, a] < 30, f"false loop {c.i}->{c.j}: {dist[b, a]:.1f} m apart"
        errors.append(pose_error(c.T_ij, se3_inverse(T[c.i]) @ T[c.j]))
    found = {idx[c.j] for c in loops}
    recall = np.mean([n in found for n in np.flatnonzero(revisit)])
    e = np.array(errors)
    print(f"sample: {len(loops)} loops, recall of revisiting keyframes {recall:.2f}, median error "
          f"{np.median(e[:, 0]) * 100:.1f} cm / {np.median(e[:, 1]):.3f} deg, max {e[:, 0].max() * 100:.1f} cm")
    assert recall >= 0.5
    assert np.median(e[:, 0]) < 0.10 and np.median(e[:, 1]) < 0.3
