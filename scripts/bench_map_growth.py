#!/usr/bin/env python
"""Benchmark: the per-frame work that grows with the map, at the lengths users run, against a scan of everything,
in the same run.

    .venv/bin/python scripts/bench_map_growth.py [SEQUENCE] [--frames 108] [--rows 100 1000 4541 10000] [--queries 20]

Every frame of a KITTI drive becomes a keyframe (4541 on KITTI odometry 00) and each leaves ~165 live map points, so
what scans every keyframe or every point once per frame grows with the distance driven (laps of one place, as in
scripts/bench_long.py, do not show it: the map stops growing after the first lap). Two parts.

1. Map points (vslam.mapping.map.MapPoints), a map grown as a forward drive grows it (--points-per-keyframe new
points per keyframe, each re-observed by the next 3 keyframes, a quarter culled): per keyframe count, CPU ms of
- observed_by (the local map's points, every frame): the per-keyframe observer index against the scan of every
  point's observers (what it did before);
- cull (every keyframe): the touched points and age crossings against judging every point;
  both checked equal to the scan.

2. The loop detector's keyframe database: each keyframe's place-recognition query scores it against all older
keyframes. Real BoW vectors:
ORB features (the front-end's extractor) of the first --frames left images of SEQUENCE (default KITTI raw 0001 from
../shared/data), a vocabulary learnt from the first 20 of them as `vslam run` learns it, and each image's TF-IDF
vector. The database is filled to each --rows count by cycling those vectors; then --queries of them are scored
against every row by both layouts of vslam.loop.database.BowDatabase:
- dense: the word-major table (n_words, keyframes), one compiled pass over the query's words (the default for
  vocabularies up to DENSE_MAX_WORDS words);
- entries: the list of (word, weight, row) entries, np.minimum over every entry and a bincount (the layout before,
  and still the one for large vocabularies).
Printed per row count: median CPU ms per query of each (one thread), the ratio entries / dense, bytes per keyframe,
and whether the scores are bit-identical.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vslam.blas_threads import single_threaded_blas  # noqa: E402

single_threaded_blas()  # before numpy loads, as `vslam run`

import numpy as np  # noqa: E402

from vslam.datasets import open_sequence  # noqa: E402
from vslam.errors import VslamError  # noqa: E402
from vslam.loop.database import BowDatabase  # noqa: E402
from vslam.loop.detector import LoopConfig  # noqa: E402
from vslam.loop.vocabulary import BinaryVocabulary  # noqa: E402
from vslam.mapping.map import MapPoints  # noqa: E402
from vslam.params import FeatureParams  # noqa: E402
from vslam.tracking.features import OrbExtractor  # noqa: E402

DEFAULT_SEQ = ROOT.parent / "shared" / "data" / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0001_sync"


def bow_vectors(seq_path: Path, frames: int) -> tuple[int, list[tuple[np.ndarray, np.ndarray]]]:
    """(vocabulary size, TF-IDF vectors (word ids, weights) of the first `frames` left images) as a run makes them."""
    seq = open_sequence(seq_path)
    ex = OrbExtractor(FeatureParams())
    desc = [ex.extract(seq[i].left).desc for i in range(min(frames, len(seq)))]
    cfg = LoopConfig()
    voc = BinaryVocabulary.train(desc[: cfg.vocabulary_train_keyframes], cfg.vocabulary_branching,
                                 cfg.vocabulary_depth, seed=cfg.seed)
    return voc.size, [voc.bow(d) for d in desc]


def query_ms(db: BowDatabase, queries: list[tuple[np.ndarray, np.ndarray]]) -> tuple[float, list[np.ndarray]]:
    """Median CPU ms of one query against every row of db, and the scores of each query."""
    db.scores(*queries[0])  # compile / warm up
    ms, out = [], []
    for q in queries:
        t = time.thread_time()
        out.append(db.scores(*q))
        ms.append((time.thread_time() - t) * 1e3)
    return float(np.median(ms)), out


def table_bytes(db: BowDatabase) -> float:
    """Bytes per stored keyframe of a database's arrays."""
    return db.nbytes / max(len(db), 1)


def scan_observed_by(pts: MapPoints, kf_ids: np.ndarray, n_keyframes: int) -> np.ndarray:
    """The reference: live points with one of kf_ids among their last observers, by a scan of every point."""
    lut = np.zeros(n_keyframes + 1, bool)
    lut[kf_ids] = True
    return np.flatnonzero(pts.alive[: pts.n] & lut[pts.kf_obs[: pts.n]].any(axis=1))


def scan_cull_verdicts(pts: MapPoints, newest_kf: int, ratio_min: float, after: int) -> np.ndarray:
    """The reference: which points culling kills now, judged on every point (nothing is changed)."""
    sl = slice(0, pts.n)
    age = newest_kf - pts.first_kf[sl]
    ratio = pts.n_found[sl] / np.maximum(pts.n_visible[sl], 1)
    return pts.alive[sl] & (age >= after) & ((ratio < ratio_min) | (pts.n_obs[sl] < 2) & (age >= 2 * after))


def driven_map(n_keyframes: int, per_keyframe: int, seed: int = 0):
    """Yield (MapPoints, keyframe) as a forward drive grows the map: per keyframe `per_keyframe` new points, the
    previous 3 keyframes' points seen and re-observed, the frames between keyframes counting them visible."""
    rng = np.random.default_rng(seed)
    pts = MapPoints()
    eye = np.tile(np.eye(3), (per_keyframe, 1, 1))
    for kf in range(n_keyframes):
        recent = np.arange(pts.id_range(kf - 3, kf)[0], pts.n)
        recent = recent[pts.alive[recent]]
        if len(recent):
            pts.count_visible(recent)
            pts.count_found(recent[rng.random(len(recent)) < 0.8])
            pts.observe(recent[rng.random(len(recent)) < 0.7], kf)
        pts.add(rng.normal(size=(per_keyframe, 3)), eye, np.zeros((per_keyframe, 32), np.uint8),
                np.zeros(per_keyframe), np.zeros(per_keyframe, np.int32), np.ones(per_keyframe),
                np.zeros(per_keyframe, bool), kf)
        yield pts, kf


def cpu_ms(fn, repeats: int = 5) -> float:
    """Median CPU ms of fn() over `repeats` calls (after one call)."""
    fn()
    t = []
    for _ in range(repeats):
        c = time.thread_time()
        fn()
        t.append((time.thread_time() - c) * 1e3)
    return float(np.median(t))


def map_part(rows: list[int], per_keyframe: int) -> None:
    """Print part 1: observed_by and cull against the scans at each keyframe count in `rows`."""
    print(f"map points: {per_keyframe} new per keyframe, each re-observed by the next 3 keyframes")
    print(f"{'keyframes':>9} {'points':>8} {'observed_by ms':>15} {'scan ms':>8} {'ratio':>6} {'cull ms':>8} "
          f"{'scan ms':>8} {'ratio':>6}  equal")
    want = set(rows)
    for pts, kf in driven_map(max(rows), per_keyframe):
        pts.cull(kf, 0.25, 2)
        if kf + 1 not in want:
            continue
        n_kf = kf + 1
        local = np.unique(np.r_[np.arange(max(0, kf - 7), n_kf), [0, n_kf // 2]])  # recent ones and a revisit
        t_obs = cpu_ms(lambda: pts.observed_by(local, n_kf))
        t_obs_scan = cpu_ms(lambda: scan_observed_by(pts, local, n_kf))
        same = np.array_equal(pts.observed_by(local, n_kf), scan_observed_by(pts, local, n_kf))
        # The next keyframe's cull, on copies of the map (cull changes it; the copying is not timed).
        trial = copy.deepcopy(pts)
        trial.count_visible(np.arange(max(0, pts.n - 3 * per_keyframe), pts.n))
        verdict = scan_cull_verdicts(trial, kf + 1, 0.25, 2)
        runs = []
        for _ in range(5):
            m = copy.deepcopy(trial)
            c = time.thread_time()
            m.cull(kf + 1, 0.25, 2)
            runs.append((time.thread_time() - c) * 1e3)
        t_cull = float(np.median(runs))
        same &= np.array_equal(trial.alive[: m.n] & ~m.alive[: m.n], verdict)
        t_cull_scan = cpu_ms(lambda: scan_cull_verdicts(trial, kf + 1, 0.25, 2))
        print(f"{n_kf:9d} {int(pts.alive[: pts.n].sum()):8d} {t_obs:15.2f} {t_obs_scan:8.2f} "
              f"{t_obs_scan / t_obs:6.1f} {t_cull:8.2f} {t_cull_scan:8.2f} {t_cull_scan / t_cull:6.1f}  {same}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence", nargs="?", default=str(DEFAULT_SEQ), help="stereo clip (default KITTI raw 0001)")
    ap.add_argument("--frames", type=int, default=108, help="images whose BoW vectors fill the database")
    ap.add_argument("--rows", type=int, nargs="+", default=[100, 1000, 4541, 10000], help="keyframes stored")
    ap.add_argument("--queries", type=int, default=20, help="queries timed per row count")
    ap.add_argument("--points-per-keyframe", type=int, default=170,
                    help="new map points per keyframe (part 1; 170 leaves ~165 alive, as on raw 0001)")
    a = ap.parse_args(argv)
    map_part(a.rows, a.points_per_keyframe)
    print()
    try:
        n_words, vecs = bow_vectors(Path(a.sequence), a.frames)
    except VslamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    words = np.mean([len(v[0]) for v in vecs])
    print(f"loop database: {len(vecs)} images of {a.sequence}: vocabulary {n_words} words, {words:.0f} words per "
          "image")
    queries = [vecs[i % len(vecs)] for i in range(0, a.queries * 5, 5)]
    print(f"{'rows':>6} {'dense ms':>9} {'entries ms':>11} {'entries/dense':>14} {'dense B/kf':>11} "
          f"{'entries B/kf':>13}  identical")
    for rows in a.rows:
        dense, entries = BowDatabase(n_words, dense=True), BowDatabase(n_words, dense=False)
        for r in range(rows):
            dense.add(*vecs[r % len(vecs)])
            entries.add(*vecs[r % len(vecs)])
        t_d, s_d = query_ms(dense, queries)
        t_e, s_e = query_ms(entries, queries)
        same = all(np.array_equal(x, y) for x, y in zip(s_d, s_e))
        print(f"{rows:6d} {t_d:9.2f} {t_e:11.2f} {t_e / t_d:14.1f} {table_bytes(dense):11.0f} "
              f"{table_bytes(entries):13.0f}  {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
