"""The EKF-SLAM settings (config section `filter`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class FilterParams:
    """EKF-SLAM: state bound, motion model, measurement noise, gating, landmark management."""

    max_landmarks: int = 300  # K: landmarks in the state at most (state size 6 (+6) + 3K)
    motion: str = "odometry"  # 'odometry': the front-end's frame-to-frame step as the control; 'constant_velocity'
    # Odometry control noise per frame (1-sigma, the step's own frame): a floor plus a share of the step.
    odometry_sigma_rot_deg: float = 0.05
    odometry_sigma_trans_m: float = 0.005
    odometry_sigma_trans_share: float = 0.02  # times the step's length (m/m)
    # Constant-velocity model: white angular / linear acceleration noise (random walk of the velocity).
    cv_sigma_angular_acc: float = 0.5  # rad/s^2 per sqrt(Hz)
    cv_sigma_linear_acc: float = 2.0  # m/s^2 per sqrt(Hz)
    cv_initial_sigma_speed: float = 20.0  # m/s, 1-sigma of the unknown initial velocity (per axis)
    cv_initial_sigma_rate: float = 1.0  # rad/s
    measurement_sigma_scale: float = 1.0  # times the front-end's pixel and disparity sigmas
    gate_probability: float = 0.999  # Mahalanobis gate: chi-square quantile of the innovation (2 or 3 dof)
    max_updates_per_frame: int = 100  # landmarks used per frame (the longest in the state first); 0 = all
    batch_landmarks: int = 25  # landmarks per sequential Joseph update (each relinearised)
    forget_after_frames: int = 15  # a landmark unseen this many frames is marginalised out of the state
    min_init_disparity_px: float = 1.0  # new landmarks only from stereo observations with this disparity at least
    far_disparity_factor: float = 0.0  # far points' (frontend.stereo.far_baselines) disparity sigma times this, as
    # the windowed BA's map.ba_far_disparity_factor (4 there); 0: far points give (u_l, v) only (as in tracking) and
    # never become landmarks. 4 on raw 0001: APE 0.215 -> 0.46 m (one stereo measurement puts a far point's depth
    # in a Gaussian it does not have: the scale drifts)
    init_order: str = "nearest"  # which candidates enter first: 'nearest' (largest disparity) or 'central' (closest
    # to the principal point: in forward motion they stay in view longest)
