#!/usr/bin/env python
"""Benchmark: the loop detector's keyframe database at the lengths users run, its two layouts in the same run.

    .venv/bin/python scripts/bench_loop_db.py [SEQUENCE] [--frames 108] [--rows 100 1000 4541 10000] [--queries 20]

Every frame of a KITTI drive becomes a keyframe, and each keyframe's place-recognition query scores it against all
older keyframes, so the query's cost grows with the run (4541 keyframes on KITTI odometry 00). Real BoW vectors:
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
    arrays = [db._table] if db.dense else [db._words, db._weights, db._rows]
    return sum(a.nbytes for a in arrays) / max(len(db), 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence", nargs="?", default=str(DEFAULT_SEQ), help="stereo clip (default KITTI raw 0001)")
    ap.add_argument("--frames", type=int, default=108, help="images whose BoW vectors fill the database")
    ap.add_argument("--rows", type=int, nargs="+", default=[100, 1000, 4541, 10000], help="keyframes stored")
    ap.add_argument("--queries", type=int, default=20, help="queries timed per row count")
    a = ap.parse_args(argv)
    try:
        n_words, vecs = bow_vectors(Path(a.sequence), a.frames)
    except VslamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    words = np.mean([len(v[0]) for v in vecs])
    print(f"{len(vecs)} images of {a.sequence}: vocabulary {n_words} words, {words:.0f} words per image")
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
