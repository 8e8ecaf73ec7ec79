"""Loop-closure detection over keyframes: bag-of-binary-words place recognition, then geometric verification."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from vslam.errors import VslamError
from vslam.geometry.camera import StereoCamera
from vslam.loop.database import BowDatabase
from vslam.loop.hamming import FeatureGroups
from vslam.loop.verification import KeyframeFeatures, verify_relative_pose
from vslam.loop.vocabulary import BinaryVocabulary


@dataclass
class LoopConfig:
    """Loop-closure settings (keyframe counts, pixels, metres); all overridable from YAML via from_dict."""

    vocabulary_path: str | None = None  # .npz from BinaryVocabulary.save; None = learn from the first keyframes
    vocabulary_branching: int = 10  # k of the k-majority tree
    vocabulary_depth: int = 3  # levels; up to branching**depth words
    vocabulary_train_keyframes: int = 20  # keyframes buffered to learn the vocabulary when no file is given
    min_separation: int = 30  # a candidate must be at least this many keyframes older than the query
    min_score: float = 0.5  # BoW score relative to the score with the most recent keyframes (DBoW2's eta)
    min_reference_score: float = 0.05  # floor of that reference score, so one dissimilar neighbour cannot inflate eta
    recent_keyframes: int = 1  # the reference is the best score among this many keyframes just before the query
    max_candidates: int = 3  # candidates verified per query, best first, at least candidate_gap keyframes apart
    candidate_gap: int = 3
    max_loops: int = 1  # loops returned per query: the best-scoring candidates that pass verification
    match_level: int = 2  # match only features in the same vocabulary node of this level (0: brute force)
    ratio: float = 0.8  # Lowe's ratio test for descriptor matches
    max_hamming: int = 64  # bits; matches farther apart are rejected
    min_inliers: int = 40  # PnP inliers, and matches consistent after refinement, needed to accept a loop
    ransac_reprojection_px: float = 2.0
    ransac_iterations: int = 300
    pixel_sigma: float = 1.0  # u, v noise px (disparity: sqrt(2) x); information = marginal Hessian / sigma^2
    max_translation: float = 10.0  # metres; a verified loop farther than this is implausible and rejected
    max_translation_std: float = 0.05  # metres; reject loops whose information leaves translation this uncertain
    # (0.15 let through a sample loop with std 0.058 m and a 0.21 m error; the six good ones have 0.005-0.027 m)
    seed: int = 0

    @classmethod
    def from_dict(cls, d: dict | None) -> "LoopConfig":
        """Config from a plain dict (e.g. the `loop:` section of a YAML file); unknown keys are an error."""
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise VslamError(f"unknown loop config keys {unknown}; valid keys: {sorted(names)}")
        return cls(**d)

    def to_dict(self) -> dict:
        """Plain dict of the settings (for config.yaml)."""
        return asdict(self)


@dataclass(frozen=True)
class LoopConstraint:
    """A verified loop: i the older keyframe id, j the query, T_ij ≈ X_i^-1 X_j (4x4), information (6, 6) in
    tangent order [rotation, translation], matches consistent with it, and the normalised BoW score."""

    i: int
    j: int
    T_ij: np.ndarray
    information: np.ndarray
    inliers: int
    score: float


class LoopDetector:
    """Keyframe database that returns verified loop constraints for each new keyframe (see add_keyframe)."""

    def __init__(self, config: LoopConfig, camera: StereoCamera) -> None:
        if not isinstance(camera, StereoCamera):
            raise VslamError("LoopDetector needs the rectified StereoCamera (intrinsics and baseline) of the sequence")
        self.config = config
        self.camera = camera
        path = config.vocabulary_path
        self.vocabulary = None if path is None else BinaryVocabulary.load(path)
        self._keyframes: list[KeyframeFeatures] = []
        self._db: BowDatabase | None = None if self.vocabulary is None else BowDatabase(self.vocabulary.size)
        self._ids: set[int] = set()
        self._id_of_pos = np.zeros(64, np.int64)  # keyframe id of each position (grown by doubling)
        self._groups: list[FeatureGroups] = []  # vocabulary node of each feature at match_level, per keyframe
        # Per keyframe: ids of the keyframes it is already connected to through shared map points (sorted): a loop
        # to them (or their candidate_gap neighbours) would add nothing, so they are not candidates.
        self._connected: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._keyframes)

    def add_keyframe(
        self, kf_id: int, keypoints_uv: np.ndarray, descriptors: np.ndarray, points_c: np.ndarray,
        connected: np.ndarray | None = None,
    ) -> list[LoopConstraint]:
        """Add a keyframe (pixels (N, 2), ORB descriptors (N, 32) uint8, camera-frame points (N, 3) metres, NaN
        without depth) and return the verified loops it closes with older keyframes (i older, j newer); keyframes
        in `connected` (ids sharing map points with it) and their neighbours are not loop candidates.

        Until the vocabulary is learnt (no vocabulary file) keyframes are only buffered; the call that completes
        the training set returns the loops among all buffered keyframes.
        """
        kf = self._validated(kf_id, keypoints_uv, descriptors, points_c)
        if len(self._keyframes) == len(self._id_of_pos):
            self._id_of_pos = np.resize(self._id_of_pos, 2 * len(self._id_of_pos))
        self._id_of_pos[len(self._keyframes)] = kf.kf_id
        self._keyframes.append(kf)
        self._ids.add(kf.kf_id)
        self._connected.append(np.sort(np.asarray(connected if connected is not None else [], np.int64)))
        if self.vocabulary is None:
            if len(self._keyframes) < self.config.vocabulary_train_keyframes:
                return []
            return self.flush()
        return self._index_and_query(len(self._keyframes) - 1)

    def flush(self) -> list[LoopConstraint]:
        """Learn the vocabulary now from the buffered keyframes if not done yet; return the loops among them."""
        if self.vocabulary is not None or not self._keyframes:
            return []
        cfg = self.config
        self.vocabulary = BinaryVocabulary.train(
            [kf.descriptors for kf in self._keyframes], cfg.vocabulary_branching, cfg.vocabulary_depth, seed=cfg.seed
        )
        self._db = BowDatabase(self.vocabulary.size)
        loops: list[LoopConstraint] = []
        for pos in range(len(self._keyframes)):
            loops.extend(self._index_and_query(pos))
        return loops

    def _validated(self, kf_id, keypoints_uv, descriptors, points_c) -> KeyframeFeatures:
        """KeyframeFeatures from the caller's arrays, checking shapes and types (VslamError on misuse)."""
        uv = np.asarray(keypoints_uv, dtype=np.float32)
        desc = np.ascontiguousarray(descriptors)
        pts = np.asarray(points_c, dtype=np.float32)
        n = len(uv)
        if uv.shape != (n, 2) or pts.shape != (n, 3) or desc.shape[0] != n or desc.ndim != 2:
            raise VslamError(
                f"keyframe {kf_id}: expected keypoints (N, 2), descriptors (N, 32) and points (N, 3) with the "
                f"same N, got {uv.shape}, {desc.shape}, {pts.shape}"
            )
        if desc.dtype != np.uint8:
            raise VslamError(f"keyframe {kf_id}: descriptors must be uint8 binary (ORB), got {desc.dtype}")
        width = None if self.vocabulary is None else self.vocabulary.centroids.shape[1]
        if width is not None and desc.shape[1] != width:
            raise VslamError(
                f"keyframe {kf_id}: descriptors have {desc.shape[1]} bytes but the vocabulary "
                f"{self.config.vocabulary_path} was trained on {width}-byte descriptors; use a matching vocabulary"
            )
        if int(kf_id) in self._ids:
            raise VslamError(f"keyframe id {kf_id} was already added to the loop detector")
        return KeyframeFeatures(int(kf_id), uv, desc, pts)

    def _index_and_query(self, pos: int) -> list[LoopConstraint]:
        """Score keyframe `pos` against the older ones, verify the best candidates, then add it to the database."""
        cfg = self.config
        query = self._keyframes[pos]
        word_of_feature, group = self.vocabulary.assign(query.descriptors, cfg.match_level)
        group = FeatureGroups.of(group, len(self.vocabulary.children))
        self._groups.append(group)
        words, weights = self.vocabulary.bow_from_words(word_of_feature)
        scores = self._db.scores(words, weights, rows=pos)
        self._db.add(words, weights)
        n_cand = pos - cfg.min_separation + 1
        if n_cand <= 0 or len(words) == 0:
            return []
        recent = scores[max(0, pos - cfg.recent_keyframes) : pos]
        reference = max(float(recent.max()) if len(recent) else 0.0, cfg.min_reference_score)
        eta = scores[:n_cand] / reference
        conn = self._connected[pos]
        if len(conn):
            cand_ids = self._id_of_pos[:n_cand]
            k = np.searchsorted(conn, cand_ids)
            lo = conn[np.clip(k - 1, 0, len(conn) - 1)]
            hi = conn[np.clip(k, 0, len(conn) - 1)]
            near = np.minimum(np.abs(cand_ids - lo), np.abs(cand_ids - hi)) < cfg.candidate_gap
            eta = np.where(near, 0.0, eta)
        loops: list[LoopConstraint] = []
        chosen: list[int] = []
        for c in np.argsort(-eta, kind="stable"):
            if eta[c] < cfg.min_score or len(chosen) >= cfg.max_candidates or len(loops) >= cfg.max_loops:
                break
            if any(abs(int(c) - o) < cfg.candidate_gap for o in chosen):
                continue
            chosen.append(int(c))
            cand = self._keyframes[c]
            rel = verify_relative_pose(
                query, cand, self.camera,
                ratio=cfg.ratio, max_hamming=cfg.max_hamming, min_inliers=cfg.min_inliers,
                reprojection_px=cfg.ransac_reprojection_px, pixel_sigma=cfg.pixel_sigma,
                max_translation=cfg.max_translation, max_translation_std=cfg.max_translation_std,
                ransac_iterations=cfg.ransac_iterations, seed=cfg.seed,
                groups=(group, self._groups[c]) if cfg.match_level > 0 else None,
            )
            if rel is not None:
                loops.append(
                    LoopConstraint(cand.kf_id, query.kf_id, rel.T_ij, rel.information, rel.inliers, float(eta[c]))
                )
        return loops
