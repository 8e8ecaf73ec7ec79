"""EKF-SLAM on SE(3): the camera pose T_w_c (error state d on its tangent space, [rotation, translation], right
perturbation T_true = T Exp(d)), optionally its body-frame velocity, and up to K world points, with the full joint
covariance. State order: pose (6) [, velocity (6)], landmark slots (3 each)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from vslam.errors import VslamError
from vslam.filter.joseph import joseph_update
from vslam.filter.params import FilterParams
from vslam.filter.stereo_model import StereoObservations, landmarks_from_stereo, predict_stereo
from vslam.geometry.camera import StereoCamera
from vslam.geometry.jacobians import se3_right_jacobian
from vslam.geometry.se3 import se3_adjoint, se3_exp, se3_inverse
from vslam.geometry.so3 import project_to_so3

MOTIONS = ("odometry", "constant_velocity")


@dataclass
class FrameUpdate:
    """What one frame's update did: observations of landmarks in the state, used, rejected by the gate; landmarks
    added and marginalised; the frame's NIS and its degrees of freedom; (state size, rows, ms) per Joseph update."""

    n_known: int = 0
    n_used: int = 0
    n_gated: int = 0
    n_new: int = 0
    n_removed: int = 0
    nis: float = 0.0
    nis_dof: int = 0
    updates: list[tuple[int, int, float]] = field(default_factory=list)
    ms: float = 0.0


def _blockdiag(blocks: np.ndarray) -> np.ndarray:
    """Block-diagonal (3m, 3m) matrix from blocks (m, 3, 3)."""
    m = len(blocks)
    out = np.zeros((m, 3, m, 3))
    out[np.arange(m), :, np.arange(m), :] = blocks
    return out.reshape(3 * m, 3 * m)


class EkfSlam:
    """The joint Gaussian over pose (and velocity) and landmarks; call `predict` then `update` once per frame."""

    def __init__(self, camera: StereoCamera, params: FilterParams | None = None, T0: np.ndarray | None = None):
        self.camera = camera
        self.params = params = params or FilterParams()
        if params.motion not in MOTIONS:
            raise VslamError(f"config filter.motion = {params.motion!r}: choose one of {', '.join(MOTIONS)}")
        self.cv = params.motion == "constant_velocity"
        self.pose_dim = 12 if self.cv else 6
        self.T = np.eye(4) if T0 is None else np.asarray(T0, dtype=np.float64).copy()
        self.velocity = np.zeros(6)  # body-frame twist [omega rad/s, v m/s] (constant-velocity model)
        self.P = np.zeros((self.pose_dim, self.pose_dim))  # the first pose defines the world: no uncertainty
        if self.cv:
            self.P[6:9, 6:9] = np.eye(3) * params.cv_initial_sigma_rate ** 2
            self.P[9:12, 9:12] = np.eye(3) * params.cv_initial_sigma_speed ** 2
        self.lm_pos = np.zeros((0, 3))  # world points (m)
        self.lm_id = np.zeros(0, np.int64)  # the front-end's map-point id of each slot
        self.lm_seen = np.zeros(0, np.int64)  # frame count at the last accepted observation
        self.lm_born = np.zeros(0, np.int64)  # frame count when it entered the state
        self._slot: dict[int, int] = {}
        self.frame = 0
        self.n_marginalised = 0

    # ------------------------------------------------------------------ state access
    @property
    def n_landmarks(self) -> int:
        """Landmarks in the state."""
        return len(self.lm_id)

    @property
    def pose_covariance(self) -> np.ndarray:
        """6x6 covariance of the pose's right perturbation, [rotation (rad), translation (m)], camera frame."""
        return self.P[:6, :6].copy()

    def position_covariance_world(self) -> np.ndarray:
        """3x3 covariance (m^2) of the camera position in the world frame (R Σ_tt R^T)."""
        R = self.T[:3, :3]
        return R @ self.P[3:6, 3:6] @ R.T

    def _landmark_cols(self, slots: np.ndarray) -> np.ndarray:
        """State columns (3m,) of landmark slots (m,)."""
        return (self.pose_dim + 3 * np.asarray(slots, np.int64)[:, None] + np.arange(3)).ravel()

    # ------------------------------------------------------------------ prediction
    def predict(self, control: np.ndarray | None = None, dt: float = 0.1) -> None:
        """Propagate the pose by the odometry step `control` = T_{k-1}^-1 T_k (odometry motion) or by the
        velocity over dt seconds (constant velocity); the landmarks stay, their cross-covariances follow."""
        p, pd = self.params, self.pose_dim
        if self.cv:
            xi = self.velocity * dt
            U = se3_exp(xi)
            F = np.eye(12)
            F[:6, :6] = se3_adjoint(se3_inverse(U))
            F[:6, 6:] = dt * se3_right_jacobian(xi)
            qc = np.r_[np.full(3, p.cv_sigma_angular_acc ** 2), np.full(3, p.cv_sigma_linear_acc ** 2)]
            Q = np.zeros((12, 12))
            Q[:6, :6] = np.diag(qc) * dt ** 3 / 3
            Q[:6, 6:] = Q[6:, :6] = np.diag(qc) * dt ** 2 / 2
            Q[6:, 6:] = np.diag(qc) * dt
        else:
            if control is None:
                raise ValueError("odometry motion needs the frame-to-frame step as control")
            U = np.asarray(control, dtype=np.float64)
            F = se3_adjoint(se3_inverse(U))
            s_t = p.odometry_sigma_trans_m + p.odometry_sigma_trans_share * float(np.linalg.norm(U[:3, 3]))
            Q = np.diag(np.r_[np.full(3, np.radians(p.odometry_sigma_rot_deg) ** 2), np.full(3, s_t ** 2)])
        P = self.P
        P[:pd, :] = F @ P[:pd, :]
        P[:, :pd] = P[:, :pd] @ F.T
        P[:pd, :pd] += Q
        self.T = self.T @ U
        self.T[:3, :3] = project_to_so3(self.T[:3, :3])

    # ------------------------------------------------------------------ update
    def _gate(self, obs: StereoObservations, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per known observation: accepted by the Mahalanobis gate (in front of the camera, innovation chi-square
        below the gate_probability quantile of 3 (stereo) or 2 dof), and the chi-square value."""
        z_hat, Hp, Hl, X_c = predict_stereo(self.camera, self.T, self.lm_pos[slots])
        cols = self.pose_dim + 3 * slots[:, None] + np.arange(3)
        Ppp = self.P[:6, :6]
        Ppl = self.P[:6][:, cols].transpose(1, 0, 2)  # (m, 6, 3)
        Pll = self.P[cols[:, :, None], cols[:, None, :]]  # (m, 3, 3)
        HpPpl_Hl = Hp @ Ppl @ np.swapaxes(Hl, 1, 2)
        S = Hp @ Ppp @ np.swapaxes(Hp, 1, 2) + HpPpl_Hl + np.swapaxes(HpPpl_Hl, 1, 2) + Hl @ Pll @ np.swapaxes(Hl, 1, 2)
        S = S + obs.covariance() * self.params.measurement_sigma_scale ** 2
        nu = obs.z - z_hat
        st = obs.stereo
        d2 = np.full(len(slots), np.inf)
        ok = X_c[:, 2] > 0.05
        s3 = ok & st
        if s3.any():
            d2[s3] = np.einsum("mi,mi->m", nu[s3], np.linalg.solve(S[s3], nu[s3][..., None])[..., 0])
        s2 = ok & ~st
        if s2.any():
            n2 = nu[s2, :2]
            d2[s2] = np.einsum("mi,mi->m", n2, np.linalg.solve(S[s2][:, :2, :2], n2[..., None])[..., 0])
        from scipy.stats import chi2  # here, not at import (start-up of every run)

        q = self.params.gate_probability
        limit = np.where(st, chi2.ppf(q, 3), chi2.ppf(q, 2))
        return ok & (d2 < limit), d2

    def _update_batch(self, obs: StereoObservations, slots: np.ndarray, out: FrameUpdate) -> None:
        """One Joseph update with the observations `obs` of landmark slots `slots`, linearised at the current
        estimate; applies the correction (pose on the right, velocity and points additively)."""
        z_hat, Hp, Hl, _ = predict_stereo(self.camera, self.T, self.lm_pos[slots])
        m, pd = len(slots), self.pose_dim
        cols = np.r_[np.arange(6), self._landmark_cols(slots)]
        H = np.zeros((m, 3, 6 + 3 * m))
        H[:, :, :6] = Hp
        for j in range(3):
            H[np.arange(m), :, 6 + 3 * np.arange(m) + j] = Hl[:, :, j]
        rows = np.ones((m, 3), bool)
        rows[:, 2] = obs.stereo
        rows = rows.ravel()
        Hs = H.reshape(3 * m, -1)[rows]
        R = _blockdiag(obs.covariance() * self.params.measurement_sigma_scale ** 2)[np.ix_(rows, rows)]
        nu = (np.nan_to_num(obs.z - z_hat)).ravel()[rows]
        t0 = time.perf_counter()
        self.P, dx, nis = joseph_update(self.P, cols, Hs, R, nu)
        out.updates.append((len(self.P), int(rows.sum()), (time.perf_counter() - t0) * 1e3))
        out.nis += nis
        out.nis_dof += int(rows.sum())
        self.T = self.T @ se3_exp(dx[:6])
        self.T[:3, :3] = project_to_so3(self.T[:3, :3])
        if self.cv:
            self.velocity = self.velocity + dx[6:12]
        self.lm_pos = self.lm_pos + dx[pd:].reshape(-1, 3)

    def update(self, obs: StereoObservations) -> FrameUpdate:
        """One frame's measurements: gate and use those of landmarks in the state (sequential Joseph updates of
        batch_landmarks each, the longest-held landmarks first, at most max_updates_per_frame), marginalise
        landmarks unseen for forget_after_frames, and initialise new landmarks from stereo measurements."""
        t0 = time.perf_counter()
        p = self.params
        self.frame += 1
        out = FrameUpdate()
        slots = np.array([self._slot.get(int(i), -1) for i in obs.ids], np.int64)
        known = np.flatnonzero(slots >= 0)
        out.n_known = len(known)
        if len(known):
            ok, _ = self._gate(obs.subset(known), slots[known])
            out.n_gated = int((~ok).sum())
            use = known[ok]
            self.lm_seen[slots[use]] = self.frame
            use = use[np.argsort(self.lm_born[slots[use]], kind="stable")]
            if p.max_updates_per_frame > 0:
                use = use[: p.max_updates_per_frame]
            out.n_used = len(use)
            b = max(1, p.batch_landmarks)
            for k in range(0, len(use), b):
                sel = use[k : k + b]
                self._update_batch(obs.subset(sel), slots[sel], out)
        stale = self.frame - self.lm_seen > p.forget_after_frames
        out.n_removed = int(stale.sum())
        if out.n_removed:
            self.marginalise(~stale)
        out.n_new = self._add_landmarks(obs.subset(np.flatnonzero(slots < 0)))
        out.ms = (time.perf_counter() - t0) * 1e3
        return out

    # ------------------------------------------------------------------ landmark management
    def marginalise(self, keep: np.ndarray) -> None:
        """Marginalise the landmarks where `keep` (L,) is False out of the state (drop their rows and columns)."""
        keep = np.asarray(keep, bool)
        idx = np.r_[np.arange(self.pose_dim), self._landmark_cols(np.flatnonzero(keep))]
        self.P = self.P[np.ix_(idx, idx)]
        self.n_marginalised += int((~keep).sum())
        self.lm_pos, self.lm_id = self.lm_pos[keep], self.lm_id[keep]
        self.lm_seen, self.lm_born = self.lm_seen[keep], self.lm_born[keep]
        self._slot = {int(i): s for s, i in enumerate(self.lm_id)}

    def remap_ids(self, new_id: np.ndarray) -> None:
        """Follow a renumbering of the front-end's map points (new id per old id, -1: dropped; those landmarks are
        marginalised, as they will not be observed again)."""
        new = np.where(self.lm_id < len(new_id), new_id[np.minimum(self.lm_id, len(new_id) - 1)], -1)
        self.lm_id = np.asarray(new, np.int64)
        if (new < 0).any():
            self.marginalise(new >= 0)
        self._slot = {int(i): s for s, i in enumerate(self.lm_id)}

    def _add_landmarks(self, obs: StereoObservations) -> int:
        """Initialise landmarks from the stereo observations of unknown ids (disparity >= min_init_disparity_px),
        closest first; when the state is full, landmarks not seen this frame that were never observed again after
        their first frame, then those unseen for 3 frames or more (longest unseen first), are marginalised to make
        room; returns how many were added."""
        p = self.params
        disparity = obs.uv[:, 0] - obs.u_right
        cand = np.flatnonzero(obs.stereo & (np.nan_to_num(disparity) >= p.min_init_disparity_px))
        if not len(cand):
            return 0
        if p.init_order == "central":
            key = np.hypot(obs.uv[cand, 0] - self.camera.cx, obs.uv[cand, 1] - self.camera.cy)
        else:
            key = -disparity[cand]  # nearest (largest disparity) first
        cand = cand[np.argsort(key, kind="stable")]
        free = p.max_landmarks - self.n_landmarks
        if len(cand) > free:
            unseen = self.frame - self.lm_seen
            evictable = np.flatnonzero((unseen > 0) & ((self.lm_seen == self.lm_born) | (unseen >= 3)))
            order = np.lexsort((self.lm_seen[evictable], self.lm_seen[evictable] != self.lm_born[evictable]))
            evict = evictable[order][: len(cand) - free]
            if len(evict):
                keep = np.ones(self.n_landmarks, bool)
                keep[evict] = False
                self.marginalise(keep)
            free = p.max_landmarks - self.n_landmarks
        cand = cand[:max(0, free)]
        if not len(cand):
            return 0
        new = obs.subset(cand)
        X_w, J_pose, J_z = landmarks_from_stereo(self.camera, self.T, new.z)
        m, n = len(cand), len(self.P)
        Jp = J_pose.reshape(3 * m, 6)
        cross = Jp @ self.P[:6, :]  # (3m, n)
        Sz = new.covariance() * p.measurement_sigma_scale ** 2
        P_new = Jp @ self.P[:6, :6] @ Jp.T + _blockdiag(J_z @ Sz @ np.swapaxes(J_z, 1, 2))
        P = np.empty((n + 3 * m, n + 3 * m))
        P[:n, :n] = self.P
        P[n:, :n] = cross
        P[:n, n:] = cross.T
        P[n:, n:] = 0.5 * (P_new + P_new.T)
        self.P = P
        start = self.n_landmarks
        self.lm_pos = np.vstack([self.lm_pos, X_w])
        self.lm_id = np.r_[self.lm_id, new.ids.astype(np.int64)]
        self.lm_seen = np.r_[self.lm_seen, np.full(m, self.frame, np.int64)]
        self.lm_born = np.r_[self.lm_born, np.full(m, self.frame, np.int64)]
        for s, i in enumerate(new.ids):
            self._slot[int(i)] = start + s
        return m

