"""The map queries that run every frame read the points of the keyframes asked about, not the whole map, and give
what a scan of every point gives (the definitions below), through observations, culling and compaction."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from vslam.mapping.map import MapPoints


def _scan_observed_by(pts: MapPoints, kf_ids: np.ndarray, n_keyframes: int) -> np.ndarray:
    """The definition: live points with one of kf_ids among their last observers, by a scan of every point."""
    lut = np.zeros(n_keyframes + 1, bool)
    lut[kf_ids] = True
    return np.flatnonzero(pts.alive[: pts.n] & lut[pts.kf_obs[: pts.n]].any(axis=1))


def _scan_cull(pts: MapPoints, newest_kf: int, min_found_ratio: float, after_keyframes: int) -> int:
    """The definition of culling, judged on every point."""
    sl = slice(0, pts.n)
    age = newest_kf - pts.first_kf[sl]
    ratio = pts.n_found[sl] / np.maximum(pts.n_visible[sl], 1)
    bad = pts.alive[sl] & (age >= after_keyframes) & (
        (ratio < min_found_ratio) | (pts.n_obs[sl] < 2) & (age >= 2 * after_keyframes))
    pts.alive[sl] &= ~bad
    return int(bad.sum())


def _grown_map(seed: int, n_keyframes: int, scan: bool = False, after: int = 2
               ) -> Iterator[tuple[MapPoints, np.ndarray, int, int]]:
    """A map grown as local mapping grows it: per keyframe new points, re-observations of recent and of old
    points (a revisit), culling, and compaction every 7 keyframes; also each keyframe's query sets."""
    rng = np.random.default_rng(seed)
    pts = MapPoints(capacity=16)  # grows many times
    queries = []
    for kf in range(n_keyframes):
        if pts.n:
            recent = np.flatnonzero(pts.alive[: pts.n] & (pts.first_kf[: pts.n] >= kf - 3))
            old = np.flatnonzero(pts.alive[: pts.n])[: int(rng.integers(0, 20))]  # a revisit of the oldest
            seen = np.unique(np.r_[rng.choice(recent, min(len(recent), 40), replace=False) if len(recent) else [],
                                   old]).astype(np.int64)
            pts.observe(seen, kf)
            for _ in range(int(rng.integers(1, 4))):  # frames between keyframes
                visible = np.flatnonzero(rng.random(pts.n) < 0.05)
                pts.count_visible(visible)
                pts.count_found(visible[rng.random(len(visible)) < 0.3])
        m = int(rng.integers(5, 30))
        pts.add(rng.normal(size=(m, 3)), np.tile(np.eye(3), (m, 1, 1)), np.zeros((m, 32), np.uint8), np.zeros(m),
                np.zeros(m, np.int32), np.ones(m), np.zeros(m, bool), kf)
        culled = _scan_cull(pts, kf, 0.25, after) if scan else pts.cull(kf, 0.25, after)
        if kf % 7 == 6:
            pts.compact(pts.alive[: pts.n])
        queries.append(np.unique(np.r_[rng.integers(0, kf + 1, 4), kf, max(kf - 1, 0)]))
        yield pts, queries[-1], kf + 1, culled


def test_observed_by_equals_the_scan_of_every_point():
    n_checked = 0
    for seed in range(3):
        for pts, kf_ids, n_kf, _ in _grown_map(seed, 60):
            # Several keyframes (their ids marked on the map) and one old keyframe alone (its ids sorted): both
            # ways give the scan's answer.
            for ids in (kf_ids, kf_ids[:1]):
                got = pts.observed_by(ids, n_kf)
                want = _scan_observed_by(pts, ids, n_kf)
                np.testing.assert_array_equal(got, want)
                assert got.dtype == np.int64
                n_checked += len(want)
    assert n_checked > 1000  # the queries found points (the revisits included)


def test_observed_by_of_keyframes_without_points():
    pts = MapPoints()
    assert len(pts.observed_by(np.array([0, 3]), 4)) == 0
    ids = pts.add(np.zeros((3, 3)), np.tile(np.eye(3), (3, 1, 1)), np.zeros((3, 32), np.uint8), np.zeros(3),
                  np.zeros(3, np.int32), np.ones(3), np.zeros(3, bool), 2)
    np.testing.assert_array_equal(pts.observed_by(np.array([2]), 3), ids)
    assert len(pts.observed_by(np.array([0, 1]), 3)) == 0


def test_cull_judges_only_what_changed_with_the_verdicts_of_a_full_scan():
    # Two maps grown alike, one culled by MapPoints.cull (touched points and age crossings), one by the scan of
    # every point: the same points die at every keyframe (compaction every 7 renumbers both alike).
    n_culled = 0
    for seed, after in ((0, 2), (1, 0), (2, 5)):
        for (a, _, _, ca), (b, _, _, cb) in zip(_grown_map(seed, 80, after=after),
                                                _grown_map(seed, 80, scan=True, after=after)):
            assert ca == cb and a.n == b.n
            np.testing.assert_array_equal(a.alive[: a.n], b.alive[: b.n])
            n_culled += ca
    assert n_culled > 100
