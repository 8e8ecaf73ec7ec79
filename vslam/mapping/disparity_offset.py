"""Online self-calibration of a constant stereo disparity offset (px, level 0) from the front-end's own keyframes.

A rig whose right principal point differs from the one in its projection matrices (or any constant column shift of
the right image) measures d_meas = d_true - delta, so every depth fx b / d_meas is biased, far points most. Motion
makes delta observable: the left-image flow of a point scales with its true inverse depth, (d_meas + delta) / (fx b),
so near and far points only agree on one translation when delta is right. A bundle adjustment over a window of
keyframes (poses, points and one shared delta, Huber kernel, points eliminated by the Schur complement) estimates
delta and its standard deviation from the Hessian; it is adopted only when the window moved enough, the depths are
spread, the standard deviation is small and |delta| lies beyond a dead band (the estimator's own error on perfectly
calibrated rigs), so a static, a pure-rotation or a well-calibrated sequence keeps delta = 0. Later windows refine
the estimate with the earlier ones as a prior until it has converged; a constant offset is a property of the rig.

    offset = DisparityOffset(camera, scales, DisparityOffsetParams(), params.stereo, params.motion.pixel_sigma)
    depth = offset.correct(match_stereo(...))          # every frame: d' = d + delta (depth, sigma, far, u_right)
    if offset.observe(keyframe):                       # every keyframe; True when a new delta was adopted
        offset.rebase(log, points)                     # corrected window poses, re-triangulated map points

Poses T_w_c are perturbed on the right, T Exp(xi), tangent [rotation, translation]; points are world metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.geometry.batched_3x3 import inverse_sym_3x3
from vslam.geometry.int_sets import unique_ints_inverse
from vslam.mapping.local_ba import BundleProblem, solve_bundle
from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints, stereo_point_covariance
from vslam.params import DisparityOffsetParams, StereoParams
from vslam.tracking.stereo_matching import StereoDepth, correct_depth
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse


@dataclass
class OffsetEstimate:
    """One window's solution: delta and its 1-sigma (px), poses (K, 4, 4) of the window keyframes, point ids (P,) and
    world positions (P, 3), counts, travel (m), disparity ratio (90th / 10th percentile), and whether it was adopted."""

    delta: float
    sigma: float
    keyframe_ids: list[int]
    poses: np.ndarray
    point_ids: np.ndarray
    points: np.ndarray
    n_points: int
    n_observations: int
    translation: float
    disparity_ratio: float
    reduced_chi2: float
    adopted: bool = False
    reason: str = ""
    per_u: float = 0.0  # the column correction the window measured on top of the applied one (px per px), 0: none
    per_u_sigma: float = float("inf")
    per_u_adopted: bool = False


@dataclass
class _KeyframeCopy:
    """The observations of a keyframe the estimator needs after the front-end released them: the keyframe (its
    current pose), pixels (M, 2), raw measured disparity (M,) (nan: none), pixel sigma (M,), map-point ids (M,)."""

    keyframe: Keyframe
    uv: np.ndarray
    disparity: np.ndarray
    sigma: np.ndarray
    point_ids: np.ndarray


@dataclass
class OffsetProblem:
    """A window bundle adjustment with a disparity offset: observation keyframe slot (O,), point slot (O,), pixels
    (O, 2), raw measured disparity (O,) (nan: mono), pixel sigma (O,), disparity sigma (px); initial poses (K, 4, 4)
    (slot 0 fixed), points (P, 3) and delta (px); an optional Gaussian prior (mean, sigma) on delta."""

    kf: np.ndarray
    pt: np.ndarray
    uv: np.ndarray
    disparity: np.ndarray
    sigma: np.ndarray
    sigma_d: float
    poses: np.ndarray
    points: np.ndarray
    delta: float
    prior: tuple[float, float] | None = None
    point_ids: np.ndarray | None = None  # map-point id of each point slot (P,), for writing back


@dataclass
class OffsetSolution:
    """Solved window: poses (K, 4, 4), points (P, 3), delta and its 1-sigma (px, from the reduced Hessian, scaled up
    by the reduced chi2 when above 1), inlier mask (O,), reduced chi2, and whether the solve was well posed."""

    poses: np.ndarray
    points: np.ndarray
    delta: float
    sigma: float
    inliers: np.ndarray
    reduced_chi2: float
    ok: bool = True


def offset_given_poses(
    prob: OffsetProblem, poses: np.ndarray, camera: StereoCamera, iterations: int = 8, rounds: int = 2
) -> tuple[float, float, float]:
    """(delta px, its 1-sigma px, reduced chi2) the window's raw measurements need when its keyframe poses T_w_c
    (K, 4, 4) are held at `poses` (e.g. ground truth): points and delta estimated, every pose fixed, points started
    from their first stereo observation. A rig whose calibration agrees with the poses gives delta ~ 0."""
    st = np.flatnonzero(np.isfinite(prob.disparity))
    first = st[np.unique(prob.pt[st], return_index=True)[1]]
    Xc = camera.backproject(prob.uv[first], camera.bf / np.maximum(prob.disparity[first], 0.25))
    T = poses[prob.kf[first]]
    points = np.einsum("pij,pj->pi", T[:, :3, :3], Xc) + T[:, :3, 3]
    meas = np.column_stack([prob.uv, prob.uv[:, 0] - prob.disparity])
    res = solve_bundle(
        BundleProblem(prob.kf, prob.pt, meas, np.isfinite(prob.disparity), prob.sigma, prob.sigma_d,
                      np.asarray(poses, np.float64), points, np.ones(len(poses), bool), offset=0.0),
        camera, iterations=iterations, rounds=rounds, lam=1e-4, min_gain=1e-5,
    )
    sigma = res.offset_sigma * np.sqrt(max(1.0, res.reduced_chi2)) if np.isfinite(res.offset_sigma) else np.inf
    return float(res.offset), float(sigma), float(res.reduced_chi2)


def disparity_error_given_poses(
    prob: OffsetProblem, poses: np.ndarray, camera: StereoCamera, max_pred_sigma_px: float = 0.5, min_views: int = 3
) -> dict[str, np.ndarray]:
    """Measured minus true disparity (px) of a window's stereo observations, the truth being each point
    triangulated from its pixels alone (no disparity) with every keyframe T_w_c held at `poses` (e.g. ground
    truth): for points seen by >= min_views keyframes whose predicted disparity is known to max_pred_sigma_px.
    Returns per kept observation: the predicted (true) disparity px, measured minus predicted px, the prediction's
    1-sigma px, the left pixel (u, v), the point's number of views and the observation's pixel sigma px (its
    ORB level's)."""
    st = np.flatnonzero(np.isfinite(prob.disparity))
    first = st[np.unique(prob.pt[st], return_index=True)[1]]
    Xc = camera.backproject(prob.uv[first], camera.bf / np.maximum(prob.disparity[first], 0.25))
    T = poses[prob.kf[first]]
    start = np.einsum("pij,pj->pi", T[:, :3, :3], Xc) + T[:, :3, 3]
    points = np.array(prob.points, np.float64)
    points[prob.pt[first]] = start
    meas = np.column_stack([prob.uv, np.full(len(prob.uv), np.nan)])
    res = solve_bundle(BundleProblem(prob.kf, prob.pt, meas, np.zeros(len(prob.kf), bool), prob.sigma, prob.sigma_d,
                                     np.asarray(poses, np.float64), points, np.ones(len(poses), bool)),
                       camera, iterations=10, rounds=2, lam=1e-4, min_gain=1e-6)
    views = np.bincount(prob.pt[res.inliers], minlength=len(points))
    cov = inverse_sym_3x3(res.point_info)
    Tcw = np.linalg.inv(np.asarray(poses, np.float64))[prob.kf[st]]
    X = res.points[prob.pt[st]]
    z = np.einsum("oj,oj->o", Tcw[:, 2, :3], X) + Tcw[:, 2, 3]
    Rz = Tcw[:, 2, :3]
    var_z = np.einsum("oi,oij,oj->o", Rz, cov[prob.pt[st]], Rz)
    d_pred = camera.bf / np.maximum(z, 1e-9)
    sd_pred = camera.bf / np.maximum(z, 1e-9) ** 2 * np.sqrt(np.maximum(var_z, 0.0))
    keep = res.inliers[st] & (views[prob.pt[st]] >= min_views) & (z > 0) & (sd_pred < max_pred_sigma_px)
    return {"d_true": d_pred[keep], "error": prob.disparity[st][keep] - d_pred[keep], "sigma": sd_pred[keep],
            "uv": prob.uv[st][keep], "views": views[prob.pt[st]][keep], "pixel_sigma": prob.sigma[st][keep]}


def column_term(prob: OffsetProblem, poses: np.ndarray, camera: StereoCamera, sigma_d: float,
                min_observations: int = 200) -> tuple[float, float]:
    """The disparity error's term across the image (px per px of u - cx) and its 1-sigma in a window whose keyframe
    T_w_c are `poses` (its own solved ones: no ground truth): measured minus predicted disparity of its stereo
    observations (disparity_error_given_poses) fitted as a + b d + per_u (u - cx) + g (v - cy), weights 1 / (the
    prediction's variance + sigma_d^2), |error| < 2 px; the b d term takes a scale error of the poses, a the
    constant offset. (nan, inf) with fewer than min_observations."""
    r = disparity_error_given_poses(prob, poses, camera)
    e, d, s, uv = r["error"], r["d_true"], r["sigma"], r["uv"]
    ok = np.abs(e) < 2.0
    if ok.sum() < min_observations:
        return float("nan"), float("inf")
    e, d, uv = e[ok], d[ok], uv[ok]
    sw = 1.0 / np.sqrt(s[ok] ** 2 + sigma_d**2)
    A = np.column_stack([np.ones(len(e)), d, uv[:, 0] - camera.cx, uv[:, 1] - camera.cy]) * sw[:, None]
    coef, *_ = np.linalg.lstsq(A, e * sw, rcond=None)
    chi2 = float(np.sum((A @ coef - e * sw) ** 2) / max(len(e) - 4, 1))
    cov = np.linalg.pinv(A.T @ A) * max(chi2, 1.0)
    return float(coef[2]), float(np.sqrt(max(cov[2, 2], 0.0)))


def solve_offset_problem(
    prob: OffsetProblem, camera: StereoCamera, iterations: int = 8, rounds: int = 2
) -> OffsetSolution:
    """Levenberg-Marquardt on poses (slot 0 fixed), points and delta with a Huber kernel (the windowed bundle
    adjustment with one shared offset); after each round, observations above the chi-square 95 % quantile are
    dropped. Returns the solution and delta's marginal sigma, scaled up by the reduced chi2 when above 1."""
    fixed = np.zeros(len(prob.poses), bool)
    fixed[0] = True
    stereo = np.isfinite(prob.disparity)
    meas = np.column_stack([prob.uv, prob.uv[:, 0] - prob.disparity])  # u_r = u_l - d (nan: mono)
    res = solve_bundle(
        BundleProblem(prob.kf, prob.pt, meas, stereo, prob.sigma, prob.sigma_d, prob.poses, prob.points, fixed,
                      offset=float(prob.delta), offset_prior=prob.prior),
        camera, iterations=iterations, rounds=rounds, lam=1e-4, min_gain=1e-5,
    )
    ok = bool(np.isfinite(res.offset_sigma))
    sigma = res.offset_sigma * np.sqrt(max(1.0, res.reduced_chi2)) if ok else np.inf
    return OffsetSolution(res.poses, res.points, res.offset, float(sigma), res.inliers, res.reduced_chi2, ok)


class DisparityOffset:
    """Online estimate of the disparity offset: corrects stereo depths, collects keyframes into windows, solves each
    window's bundle adjustment with delta free (later windows with the fused earlier estimate as a prior) and adopts
    the estimate when observable; `rebase` then brings the map and the window's keyframe poses to the new delta."""

    def __init__(self, camera: StereoCamera, scales: np.ndarray, params: DisparityOffsetParams | None = None,
                 stereo: StereoParams | None = None, pixel_sigma: float = 1.0):
        """`scales` are the ORB pyramid scales (per octave); `stereo` the front-end's stereo parameters (validity,
        far limit, disparity noise) and `pixel_sigma` its level-0 keypoint noise (MotionParams.pixel_sigma)."""
        self.camera = camera
        self.scales = np.asarray(scales, dtype=np.float64)
        self.params = params or DisparityOffsetParams()
        self.stereo = stereo or StereoParams()
        self.pixel_sigma = float(pixel_sigma)
        p = self.params
        self.delta = float(p.initial_px) if p.enabled else 0.0  # applied to every disparity now (px)
        self.per_u = float(p.initial_per_u) if p.enabled else 0.0  # and per_u (u - cx) px on top (px per px)
        self._per_u_step = 0.0  # column term adopted at the last window, not yet rebased
        self.sigma = np.inf  # 1-sigma of the adopted estimate (inf: none yet)
        self.history: list[OffsetEstimate] = []  # every window solved, adopted or not
        self._window: list[_KeyframeCopy] = []
        self._solved_window: list[_KeyframeCopy] = []  # the last solved window's observations (for rebase)
        self._pending: OffsetEstimate | None = None  # adopted, not yet rebased
        self._rebase_delta = 0.0  # delta the stored data were corrected with before the adoption
        self._fused: tuple[float, float] | None = None  # (delta, sigma) of all windows so far: the next prior
        # A list to keep every solved window's (frame indices, problem) in, e.g. for offset_given_poses; None: off.
        self.recorded: list[tuple[list[int], OffsetProblem]] | None = None
        if p.enabled and p.initial_sigma_px > 0:
            self._fused = (float(p.initial_px), float(p.initial_sigma_px))

    @property
    def done(self) -> bool:
        """True once no more windows will be solved (estimation off, converged or the window budget spent)."""
        p = self.params
        return (not (p.enabled and p.estimate) or self.sigma < p.converged_sigma_px
                or len(self.history) >= p.max_windows)

    def correct(self, depth: StereoDepth) -> StereoDepth:
        """Stereo depths of a new frame with the current delta applied."""
        return correct_depth(depth, self.delta, self.camera, self.stereo, self.per_u)

    def observe(self, kf: Keyframe, tracked: bool = True) -> bool:
        """Add a new keyframe (its stereo corrected by the current delta); solve the window once it is long enough.
        A keyframe of a lost frame (`tracked` False: its pose is a guess) restarts the window. True when a new delta
        was adopted: call `rebase` before the next frame."""
        if self.done:
            return False
        p = self.params
        if not tracked:
            self._window = []
            return False
        has = kf.point_ids >= 0
        f = np.flatnonzero(has)
        raw = kf.stereo.disparity[f] - self.delta  # back to the measured disparity
        sigma = self.pixel_sigma * self.scales[kf.features.octave[f]]
        self._window.append(_KeyframeCopy(kf, kf.features.uv[f].copy(), raw, sigma, kf.point_ids[f].copy()))
        if len(self._window) > p.window_keyframes:
            self._window.pop(0)  # slide: a window that never moves enough (static, rotation) keeps its newest
        if len(self._window) < p.min_keyframes:
            return False
        centres = np.array([c.keyframe.pose[:3, 3] for c in self._window])
        travel = float(np.max(np.linalg.norm(centres - centres[0], axis=1)))
        if travel < p.min_translation_baselines * self.camera.baseline:
            return False
        est = self._solve_window(travel)
        # Windows do not overlap: their estimates are (nearly) independent.
        self._solved_window, self._window = self._window, []
        if est is None:
            return False
        self.history.append(est)
        # Every solved window feeds the next one's prior (its posterior is the fused estimate), adopted or not.
        self._fused = (est.delta, est.sigma) if np.isfinite(est.sigma) else self._fused
        if est.adopted or est.per_u_adopted:
            self._pending = est
            self._rebase_delta = self.delta
            if est.adopted:
                self.delta, self.sigma = est.delta, est.sigma
            if est.per_u_adopted:
                self._per_u_step = est.per_u
                self.per_u += est.per_u
            return True
        return False

    def remap_points(self, new_id: np.ndarray) -> None:
        """Follow a renumbering of the map points (MapPoints.compact's result: new id per old id, -1 removed)."""
        for c in self._window:
            c.point_ids = np.where(c.point_ids >= 0, new_id[np.maximum(c.point_ids, 0)], -1)

    def _gather(self) -> OffsetProblem | None:
        """The window's bundle problem: points seen with a disparity by >= 2 window keyframes, initialised from the
        first such observation triangulated with the current delta."""
        p = self.params
        slots = np.concatenate([np.full(len(c.point_ids), k) for k, c in enumerate(self._window)])
        pid = np.concatenate([c.point_ids for c in self._window])
        uv = np.concatenate([c.uv for c in self._window])
        disp = np.concatenate([c.disparity for c in self._window])
        sig = np.concatenate([c.sigma for c in self._window])
        usable = np.isfinite(disp) & (disp + self.delta >= p.min_disparity_px)
        disp = np.where(usable, disp, np.nan)
        keep = pid >= 0
        # Points with a disparity in at least two keyframes carry information on delta; others only on the poses.
        n_st = np.bincount(pid[keep & usable], minlength=pid.max(initial=0) + 1)
        n_all = np.bincount(pid[keep], minlength=len(n_st))
        good = keep & (n_st[np.maximum(pid, 0)] >= 2) & (n_all[np.maximum(pid, 0)] >= 2)
        if good.sum() < 3 * p.min_points:
            return None
        slots, pid, uv, disp, sig = slots[good], pid[good], uv[good], disp[good], sig[good]
        uniq, pt = unique_ints_inverse(pid)
        if len(uniq) < p.min_points:
            return None
        poses = np.array([c.keyframe.pose for c in self._window])
        # Initial position: the first stereo observation of each point (observations are in keyframe order).
        st = np.flatnonzero(np.isfinite(disp))
        first = st[np.unique(pt[st], return_index=True)[1]]
        delta0 = self._fused[0] if self._fused is not None else self.delta  # best guess so far
        d0 = np.maximum(disp[first] + delta0, self.stereo.min_disparity_px)
        Xc = self.camera.backproject(uv[first], self.camera.bf / d0)
        T = poses[slots[first]]
        points = np.einsum("pij,pj->pi", T[:, :3, :3], Xc) + T[:, :3, 3]
        # The prior in the solver's (un-inflated) units: the posterior, inflated again, is then the fused estimate.
        prior = None if self._fused is None else (self._fused[0], self._fused[1] / p.sigma_inflation)
        return OffsetProblem(slots, pt, uv, disp, sig, self.stereo.disparity_sigma_px, poses, points, delta0, prior,
                             uniq)

    def _solve_window(self, travel: float) -> OffsetEstimate | None:
        """Solve the current window; gate the estimate (sigma, depth spread, dead band, significance)."""
        p = self.params
        prob = self._gather()
        if prob is None:
            return None
        if self.recorded is not None:
            self.recorded.append(([c.keyframe.frame_index for c in self._window], prob))
        sol = solve_offset_problem(prob, self.camera, p.iterations, p.rounds)
        sol.sigma *= p.sigma_inflation
        # Depth spread of the points actually used: 90th / 10th percentile of their (corrected) disparities.
        dmean = np.bincount(prob.pt, weights=np.nan_to_num(prob.disparity), minlength=len(prob.points))
        cnt = np.bincount(prob.pt, weights=np.isfinite(prob.disparity).astype(float), minlength=len(prob.points))
        dpt = dmean / np.maximum(cnt, 1) + sol.delta
        lo, hi = np.percentile(dpt, [10, 90])
        ratio = float(hi / max(lo, 1e-6))
        est = OffsetEstimate(sol.delta, sol.sigma, [c.keyframe.id for c in self._window], sol.poses,
                             prob.point_ids, sol.points, len(prob.points), int(sol.inliers.sum()), travel, ratio,
                             sol.reduced_chi2)
        if not sol.ok or not np.isfinite(sol.sigma):
            est.reason = "singular"
        elif sol.sigma > p.max_sigma_px:
            est.reason = f"sigma {sol.sigma:.3f} > {p.max_sigma_px} px"
        elif ratio < p.min_disparity_ratio:
            est.reason = f"disparity ratio {ratio:.2f} < {p.min_disparity_ratio}"
        elif abs(sol.delta) < max(p.min_offset_px, p.min_significance * sol.sigma):
            est.reason = f"|delta| {abs(sol.delta):.3f} px below the dead band"
        else:
            est.adopted = True
        if p.estimate_per_u and sol.ok:
            # The column term from the window's own solution (poses as solved, delta as adopted or not: its
            # constant part goes to the fit's a), inflated as delta's sigma is; the dead band on its largest
            # correction, at the image's edges.
            c, c_sigma = column_term(prob, sol.poses, self.camera, self.stereo.disparity_sigma_px)
            # The correction is minus the error's slope (measured d = true d - correction, as for delta).
            est.per_u, est.per_u_sigma = (-c, c_sigma * p.sigma_inflation) if np.isfinite(c) else (0.0, np.inf)
            edge = 0.5 * self.camera.width
            est.per_u_adopted = bool(np.isfinite(est.per_u_sigma) and est.per_u_sigma * edge <= p.max_sigma_px
                                     and abs(est.per_u) * edge >= p.min_offset_px
                                     and abs(est.per_u) >= p.min_significance * est.per_u_sigma)
        return est

    def rebase(self, log: KeyframeLog, points: MapPoints) -> None:
        """After an adoption: the window keyframes take the solved poses (later keyframes follow rigidly), keyframes
        still holding stereo get their depths corrected, and every live map point with a disparity in the window is
        re-triangulated from its newest one with the new delta (points of the window solve take the solved
        positions)."""
        est = self._pending
        if est is None:
            return
        self._pending = None
        step, step_u = self.delta - self._rebase_delta, self._per_u_step
        self._per_u_step = 0.0
        if est.adopted:  # a column term alone keeps the poses (the window was solved without it)
            by_id = {kf.id: kf for kf in log.keyframes}
            last_win = by_id[est.keyframe_ids[-1]]
            old_last = last_win.pose.copy()
            for kid, T in zip(est.keyframe_ids, est.poses):
                by_id[kid].pose = T.copy()
            # Keyframes after the window (none when rebase follows observe directly) move with its newest one.
            corr = last_win.pose @ se3_inverse(old_last)
            for kf in log.keyframes:
                if kf.id > est.keyframe_ids[-1]:
                    kf.pose = corr @ kf.pose
        far_depth = self.stereo.far_baselines * self.camera.baseline
        for kf in log.keyframes:
            if len(kf.point_ids):
                kf.stereo = correct_depth(kf.stereo, step, self.camera, self.stereo, step_u)
            elif kf.kept is not None:
                kf.kept.add_disparity(step, self.camera.bf, far_depth, self.stereo.min_disparity_px, step_u,
                                      self.camera.cx)
        st, sig_d = self.stereo, self.stereo.disparity_sigma_px
        for c in self._solved_window:  # oldest first: newer observations overwrite older ones
            d = c.disparity + self.delta + step_u * (c.uv[:, 0] - self.camera.cx)
            f = np.flatnonzero((c.point_ids >= 0) & (d >= st.min_disparity_px))
            ids = c.point_ids[f]
            live = (ids < points.n) & points.alive[np.minimum(ids, max(points.n - 1, 0))]
            f, ids = f[live], ids[live]
            if len(f) == 0:
                continue
            Xc, Cc = stereo_point_covariance(self.camera, c.uv[f], d[f], c.sigma[f], np.full(len(f), sig_d))
            R, t = c.keyframe.pose[:3, :3], c.keyframe.pose[:3, 3]
            points.pos[ids] = Xc @ R.T + t
            points.info[ids] = inverse_sym_3x3(R @ Cc @ R.T)
            points.far[ids] = Xc[:, 2] > st.far_baselines * self.camera.baseline
        if est.adopted:
            ids = est.point_ids
            ok = ids < points.n
            ids, X = ids[ok], est.points[ok]
            live = points.alive[ids]
            points.pos[ids[live]] = X[live]
        self._solved_window = []

    def summary(self) -> dict:
        """JSON-ready state: the applied delta and sigma, and every solved window."""
        return {
            "delta_px": self.delta,
            "sigma_px": None if not np.isfinite(self.sigma) else self.sigma,
            "per_u": self.per_u,
            "windows": [
                {"keyframes": [e.keyframe_ids[0], e.keyframe_ids[-1]], "delta_px": e.delta,
                 "sigma_px": e.sigma if np.isfinite(e.sigma) else None, "points": e.n_points,
                 "observations": e.n_observations, "translation_m": e.translation,
                 "disparity_ratio": e.disparity_ratio, "reduced_chi2": e.reduced_chi2, "adopted": e.adopted,
                 "reason": e.reason, "per_u": e.per_u, "per_u_sigma": e.per_u_sigma if np.isfinite(e.per_u_sigma)
                 else None, "per_u_adopted": e.per_u_adopted}
                for e in self.history
            ],
        }
